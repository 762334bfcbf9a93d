//! The whole service over HTTP: add a scene, follow its job, localize its test frames; and
//! every endpoint's bad inputs get the documented 4xx with the JSON error shape.

use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;

use ofvl_e2e::{Catalogue, Service, TOKEN, tiny_base_model, tiny_scenes};
use ofvl_server::jobs::Worker;
use reqwest::StatusCode;
use serde_json::{Value, json};

/// Scenes and a base model, made once for all tests of this binary.
struct Fixture {
    _dir: tempfile::TempDir,
    scenes: Vec<PathBuf>,
    model: PathBuf,
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let scenes = tiny_scenes(&dir.path().join("scenes"), 2, 10);
        let model = dir.path().join("model");
        tiny_base_model(&scenes[0], &model);
        Fixture { scenes, model, _dir: dir }
    })
}

async fn start(catalogue: Catalogue) -> Service {
    let fixture = fixture();
    Service::start(catalogue, &fixture.model, fixture.scenes[0].parent().unwrap()).await
}

async fn error_code(response: reqwest::Response) -> (StatusCode, String) {
    let status = response.status();
    let body: Value = response.json().await.expect("errors are JSON");
    (status, body["error"]["code"].as_str().expect("error.code").to_owned())
}

/// Add a scene from a server folder, follow the job, then localize every test frame.
async fn add_scene_and_localize(catalogue: Catalogue) {
    let service = start(catalogue).await;
    let scene = &fixture().scenes[1];
    let accepted =
        service.post_json("/v1/scenes", &json!({ "name": "new-room", "path": scene })).await;
    let job_id = accepted["job_id"].as_str().expect("job_id");
    let scene_id = accepted["scene_id"].as_str().expect("scene_id");
    let job = service.wait_for_job(job_id).await;
    assert_eq!(job["state"], "succeeded", "job: {job}");
    assert_eq!(job["result"]["scene_id"], scene_id);

    let detail: Value = service.get_json("/v1/scenes/new-room").await;
    assert_eq!(detail["id"], scene_id);
    assert_eq!(detail["versions"][0]["evaluation"]["frames"], 4);

    let frames = ofvl_model::new_scene::test_frames(scene, None).unwrap();
    assert!(!frames.is_empty());
    for frame in &frames {
        let png = std::fs::read(&frame.color_path).unwrap();
        let k = frame.intrinsics;
        let url = service.at(&format!(
            "/v1/scenes/{scene_id}/localize?fx={}&fy={}&cx={}&cy={}",
            k.fx, k.fy, k.cx, k.cy
        ));
        let response = service
            .client
            .post(url)
            .header("content-type", "image/png")
            .body(png)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), StatusCode::OK);
        let answer: Value = response.json().await.unwrap();
        match answer["status"].as_str() {
            // A tiny network trained for seconds rarely localizes; when it claims to, the
            // pose must be a rigid transform close to the truth.
            Some("localized") => {
                let t = answer["translation"].as_array().unwrap();
                let truth = frame.pose.translation.vector;
                let error = ((t[0].as_f64().unwrap() - truth.x).powi(2)
                    + (t[1].as_f64().unwrap() - truth.y).powi(2)
                    + (t[2].as_f64().unwrap() - truth.z).powi(2))
                .sqrt();
                assert!(error < 1.0, "a localized frame is {error} m off");
            }
            Some("not_localized") => {
                assert!(answer.get("camera_to_world").is_none(), "no pose without a verdict");
                assert!(answer["reason"]["kind"].is_string());
            }
            other => panic!("unexpected status {other:?}: {answer}"),
        }
        assert!(answer["timings_ms"]["total"].as_f64().unwrap() > 0.0);
    }

    let storage: Value = service.get_json("/v1/storage").await;
    assert_eq!(storage["scenes"].as_array().unwrap().len(), 2);
    assert!(storage["separate_bytes"].as_i64() > storage["stored_bytes"].as_i64());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn add_scene_and_localize_on_sqlite() {
    add_scene_and_localize(Catalogue::Sqlite).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn add_scene_and_localize_on_postgres() {
    add_scene_and_localize(Catalogue::Postgres).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_documented_errors() {
    let service = start(Catalogue::Sqlite).await;
    let client = &service.client;
    let png = std::fs::read(
        ofvl_model::new_scene::test_frames(&fixture().scenes[0], Some(1)).unwrap()[0]
            .color_path
            .clone(),
    )
    .unwrap();
    let localize = service.at("/v1/scenes/base-room/localize");
    let post_image = |url: String, content_type: &'static str, body: Vec<u8>| {
        client.post(url).header("content-type", content_type).body(body).send()
    };

    let cases: Vec<(&str, reqwest::Response, StatusCode, &str)> = vec![
        (
            "not an image",
            post_image(localize.clone(), "image/png", b"hello".to_vec()).await.unwrap(),
            StatusCode::BAD_REQUEST,
            "invalid_image",
        ),
        (
            "truncated image",
            post_image(localize.clone(), "image/png", png[..png.len() / 2].to_vec()).await.unwrap(),
            StatusCode::BAD_REQUEST,
            "invalid_image",
        ),
        (
            "wrong content type",
            post_image(localize.clone(), "text/plain", png.clone()).await.unwrap(),
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
        ),
        (
            "unknown scene",
            post_image(service.at("/v1/scenes/nowhere/localize"), "image/png", png.clone())
                .await
                .unwrap(),
            StatusCode::NOT_FOUND,
            "not_found",
        ),
        (
            "bad intrinsics",
            post_image(format!("{localize}?fx=-1"), "image/png", png.clone()).await.unwrap(),
            StatusCode::BAD_REQUEST,
            "invalid_intrinsics",
        ),
        (
            "intrinsics that are not numbers",
            post_image(format!("{localize}?fx=wide"), "image/png", png.clone()).await.unwrap(),
            StatusCode::BAD_REQUEST,
            "bad_request",
        ),
        (
            "a time budget of nothing",
            post_image(format!("{localize}?budget_ms=0"), "image/png", png.clone()).await.unwrap(),
            StatusCode::BAD_REQUEST,
            "bad_request",
        ),
        (
            "no token",
            client
                .post(service.at("/v1/scenes"))
                .json(&json!({"name": "x", "path": "/"}))
                .send()
                .await
                .unwrap(),
            StatusCode::UNAUTHORIZED,
            "unauthorized",
        ),
        (
            "path outside the scene roots",
            client
                .post(service.at("/v1/scenes"))
                .bearer_auth(TOKEN)
                .json(&json!({"name": "x", "path": "/etc"}))
                .send()
                .await
                .unwrap(),
            StatusCode::BAD_REQUEST,
            "bad_request",
        ),
        (
            "malicious archive",
            client
                .post(service.at("/v1/scenes?name=evil"))
                .bearer_auth(TOKEN)
                .header("content-type", "application/x-tar")
                .body(escaping_tar())
                .send()
                .await
                .unwrap(),
            StatusCode::BAD_REQUEST,
            "invalid_archive",
        ),
        (
            "unknown job",
            client.get(service.at("/v1/jobs/nothing")).send().await.unwrap(),
            StatusCode::NOT_FOUND,
            "not_found",
        ),
    ];
    for (what, response, status, code) in cases {
        assert_eq!(error_code(response).await, (status, code.to_owned()), "{what}");
    }
    let (status, body) = announce_oversize_body(&service, "/v1/scenes/base-room/localize").await;
    assert_eq!(status, 413, "oversize body: {body}");
    assert!(body.contains("\"payload_too_large\""), "oversize body: {body}");
}

/// Announces a body over the service's limit and reads the answer without sending it: the
/// service refuses on the `Content-Length` alone (a real client would get a broken pipe
/// while still writing).
async fn announce_oversize_body(service: &Service, path: &str) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let address = service.url.trim_start_matches("http://");
    let mut stream = tokio::net::TcpStream::connect(address).await.unwrap();
    let request = format!(
        "POST {path} HTTP/1.1\r\nHost: {address}\r\nContent-Type: image/png\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n",
        65u64 << 20
    );
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut answer = String::new();
    stream.read_to_string(&mut answer).await.unwrap();
    let status = answer.split(' ').nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    (status, answer)
}

/// A tar whose one entry is named `../escape.txt`, written header byte by header byte since
/// tar writers refuse such names.
fn escaping_tar() -> Vec<u8> {
    let mut header = [0u8; 512];
    let name = b"../escape.txt";
    header[..name.len()].copy_from_slice(name);
    header[100..107].copy_from_slice(b"0000644");
    header[108..115].copy_from_slice(b"0000000");
    header[116..123].copy_from_slice(b"0000000");
    header[124..135].copy_from_slice(b"00000000005");
    header[136..147].copy_from_slice(b"00000000000");
    header[156] = b'0';
    header[257..263].copy_from_slice(b"ustar\0");
    header[263..265].copy_from_slice(b"00");
    header[148..156].copy_from_slice(b"        ");
    let sum: u32 = header.iter().map(|&b| u32::from(b)).sum();
    header[148..155].copy_from_slice(format!("{sum:06o}\0").as_bytes());
    let mut tar = header.to_vec();
    let mut data = b"hello".to_vec();
    data.resize(512, 0);
    tar.extend(data);
    tar.extend([0u8; 1024]);
    tar
}

/// Every path and method the OpenAPI document names is served (an unknown route answers
/// "no route ..."), and an unknown route gets the JSON error shape.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openapi_document_matches_the_routes() {
    let service = start(Catalogue::Sqlite).await;
    let spec: Value = service.get_json("/openapi.json").await;
    let paths = spec["paths"].as_object().expect("paths");
    assert!(paths.len() >= 14, "only {} paths documented", paths.len());
    for (path, methods) in paths {
        let concrete = path.replace("{id}", "no-such-id");
        for method in methods.as_object().unwrap().keys() {
            let method = reqwest::Method::from_bytes(method.to_uppercase().as_bytes()).unwrap();
            let response = service
                .client
                .request(method.clone(), service.at(&concrete))
                .bearer_auth(TOKEN)
                .header("content-type", "application/json")
                .body("{}")
                .send()
                .await
                .unwrap();
            assert_ne!(response.status(), StatusCode::METHOD_NOT_ALLOWED, "{method} {path}");
            let body = response.text().await.unwrap();
            assert!(!body.contains("no route"), "{method} {path} is documented but not served");
        }
    }
    let (status, code) =
        error_code(service.client.get(service.at("/v1/nothing-here")).send().await.unwrap()).await;
    assert_eq!((status, code.as_str()), (StatusCode::NOT_FOUND, "not_found"));
}

/// A cancelled job (of an uploaded archive) stops, registers nothing and leaves no uploaded
/// files behind.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelled_job_leaves_nothing_behind() {
    let service = start(Catalogue::Sqlite).await;
    let scene = &fixture().scenes[1];
    let mut archive = tar::Builder::new(Vec::new());
    archive.append_dir_all("room", scene).unwrap();
    let archive = archive.into_inner().unwrap();
    let accepted: Value = service
        .client
        .post(service.at("/v1/scenes?name=never&max_steps=100000"))
        .bearer_auth(TOKEN)
        .header("content-type", "application/x-tar")
        .body(archive)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let job_id = accepted["job_id"].as_str().expect("job_id");
    let uploads = service.data_dir().join("uploads");
    assert_eq!(std::fs::read_dir(&uploads).unwrap().count(), 1, "the upload is unpacked");
    // Let the worker start training, then cancel.
    for _ in 0..100 {
        let job: Value = service.get_json(&format!("/v1/jobs/{job_id}")).await;
        if job["progress"]["step"].as_u64().is_some_and(|s| s > 0) {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let cancelled = service
        .client
        .delete(service.at(&format!("/v1/jobs/{job_id}")))
        .bearer_auth(TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(cancelled.status(), StatusCode::OK);
    let job = service.wait_for_job(job_id).await;
    assert_eq!(job["state"], "cancelled");
    // Give the worker time to notice at its next heartbeat and stop.
    tokio::time::sleep(std::time::Duration::from_secs(2)).await;
    let missing = service.client.get(service.at("/v1/scenes/never")).send().await.unwrap();
    assert_eq!(missing.status(), StatusCode::NOT_FOUND);
    let scenes: Value = service.get_json("/v1/scenes").await;
    assert_eq!(scenes.as_array().unwrap().len(), 1, "only the base scene: {scenes}");
    let left = std::fs::read_dir(&uploads).map(|d| d.count()).unwrap_or(0);
    assert_eq!(left, 0, "uploads left behind");
}

/// A worker that dies mid-job leaves a checkpoint; once the job is requeued, the next worker
/// resumes from it with the rest of the budget, and the checkpoint goes with the job.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn interrupted_job_resumes_from_its_checkpoint() {
    let fixture = fixture();
    let root = fixture.scenes[0].parent().unwrap();
    let service = Service::start_with(Catalogue::Sqlite, &fixture.model, root, None).await;
    let path = fixture.scenes[1].display().to_string();
    let body = json!({ "name": "resumed", "path": path, "max_steps": 3000 });
    let accepted = service.post_json("/v1/scenes", &body).await;
    let job_id = accepted["job_id"].as_str().expect("job_id").to_owned();
    let catalogue = service.registry.catalogue().clone();

    // The first worker trains until it has saved a checkpoint, then dies.
    let (_stop, stopped) = tokio::sync::watch::channel(false);
    let first = Worker::new(service.registry.clone(), "dies", Service::worker_settings());
    let first = tokio::spawn(async move { first.run(stopped).await });
    let mut checkpoint = None;
    for _ in 0..600 {
        checkpoint = catalogue.job(&job_id).await.unwrap().checkpoint;
        if checkpoint.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    first.abort();
    let checkpoint = checkpoint.expect("a checkpoint within 60 s");
    let saved_steps = checkpoint.meta["steps"].as_u64().expect("checkpoint steps");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let reaped = catalogue.reap_stale_jobs(Duration::from_millis(250)).await.unwrap();
    assert_eq!(reaped.requeued, std::slice::from_ref(&job_id));

    let (_stop, stopped) = tokio::sync::watch::channel(false);
    let second = Worker::new(service.registry.clone(), "resumes", Service::worker_settings());
    tokio::spawn(async move { second.run(stopped).await });
    let job = service.wait_for_job(&job_id).await;
    assert_eq!((job["state"].as_str(), job["attempts"].as_i64()), (Some("succeeded"), Some(2)));
    let resumed = job["result"]["resumed_from_step"].as_u64().expect("resumed_from_step");
    assert!(resumed >= saved_steps, "resumed from step {resumed}, saved {saved_steps}");
    // The job is over: its checkpoints are garbage (the scene's own blob stays).
    let collected = service.registry.collect_garbage(Duration::ZERO).await.unwrap();
    assert!(!collected.deleted.is_empty(), "{collected:?}");
    let scene: Value = service.get_json("/v1/scenes/resumed").await;
    assert_eq!(scene["name"], "resumed", "{scene}");
}
