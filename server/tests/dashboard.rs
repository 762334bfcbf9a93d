//! The dashboard in a real browser: each test starts the service in-process on an ephemeral
//! port over a temporary SQLite catalogue and blob folder, opens `/` in headless Chromium
//! (see `browser`), waits until the page shows what it should and checks its DOM.
//!
//! Chromium comes from `.ci/browser.sh` (or `$CHROMIUM`). To look at the page, set
//! `OFVL_DASHBOARD_SCREENSHOTS` to a folder: each test saves what it saw there as PNG.

mod browser;

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use ofvl_registry::{Evaluation, NewJob, NewScene, Registry};
use ofvl_server::http::{AccessPolicy, AppState, Limits, Metrics, SceneIntake, router};
use ofvl_server::models::ModelCache;
use serde_json::json;
use tempfile::TempDir;

const MIB: usize = 1 << 20;
const KIB: usize = 1 << 10;
/// Well under the page's 10 s refresh: an update seen sooner came over the event stream.
const BY_EVENT: Duration = Duration::from_secs(5);

/// A running service and the temporary folder its catalogue and blobs live in.
struct Service {
    url: String,
    registry: Registry,
    _dir: TempDir,
}

async fn start(access: AccessPolicy) -> Service {
    let dir = tempfile::tempdir().unwrap();
    let registry = Registry::open(
        &format!("sqlite://{}", dir.path().join("c.db").display()),
        &dir.path().join("blobs").display().to_string(),
    )
    .await
    .unwrap();
    let state = Arc::new(AppState {
        access,
        limits: Limits::default(),
        metrics: Metrics::default(),
        models: ModelCache::new(registry.clone(), 64 << 20),
        intake: SceneIntake {
            roots: Vec::new(),
            uploads: dir.path().join("uploads"),
            max_steps: 1,
            max_minutes: None,
            eval_frames: None,
        },
        localize_permits: Arc::new(tokio::sync::Semaphore::new(1)),
        registry: registry.clone(),
    });
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, router(state)).await.unwrap() });
    Service { url: format!("http://{addr}/"), registry, _dir: dir }
}

/// An evaluation as the worker records it: per-frame errors spread around the given medians
/// (unsorted), the last `failed` frames without a pose (error null).
fn evaluation(
    median_m: f64,
    median_deg: f64,
    within: f64,
    frames: usize,
    failed: usize,
) -> Evaluation {
    let errors = |median: f64| -> Vec<Option<f64>> {
        (0..frames)
            .map(|i| {
                let spread = 0.2 + 1.6 * ((i * 37) % frames) as f64 / frames as f64;
                (i < frames - failed).then_some(median * spread)
            })
            .collect()
    };
    Evaluation {
        median_translation_m: median_m,
        median_rotation_deg: median_deg,
        within_5cm_5deg: within,
        frames: frames as i64,
        extra: json!({
            "localized": frames - failed,
            "translation_errors_m": errors(median_m),
            "rotation_errors_deg": errors(median_deg),
        }),
    }
}

/// The markup of the element with `id`, through its matching closing tag.
fn element<'a>(dom: &'a str, tag: &str, id: &str) -> &'a str {
    let start =
        dom.find(&format!("<{tag} id=\"{id}\"")).unwrap_or_else(|| panic!("no #{id} in {dom}"));
    let close = format!("</{tag}>");
    // Tags of the same name opened inside it, so the right closing tag ends it.
    let opens = |from: usize| {
        dom[from..]
            .match_indices(&format!("<{tag}"))
            .map(move |(i, _)| from + i)
            .find(|&i| matches!(dom.as_bytes().get(i + 1 + tag.len()), Some(b' ' | b'>')))
    };
    let (mut depth, mut at) = (0, start);
    loop {
        let closing = at + dom[at..].find(&close).unwrap_or_else(|| panic!("#{id} not closed"));
        match opens(at).filter(|&open| open < closing) {
            Some(open) => (depth, at) = (depth + 1, open + 1),
            None if depth == 1 => return &dom[start..closing + close.len()],
            None => (depth, at) = (depth - 1, closing + close.len()),
        }
    }
}

fn count(haystack: &str, needle: &str) -> usize {
    haystack.matches(needle).count()
}

/// Drives a worker's job through the page: progress, then success with a new scene.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_shows_storage_accuracy_and_live_jobs() {
    let service = start(AccessPolicy::default()).await;
    let registry = &service.registry;
    let base = registry
        .register_base_model(
            "ofvl-ms-7scenes",
            json!({}),
            json!({}),
            750_000,
            Bytes::from(vec![1u8; 3 * MIB]),
        )
        .await
        .unwrap();
    let add_scene = |name: &str, fill: u8, bytes: usize, eval: Evaluation| {
        let scene = NewScene { id: None, name: name.into(), base_model_id: base.id.clone() };
        async move {
            registry
                .register_scene(&scene, Bytes::from(vec![fill; bytes]), 65_536, &eval)
                .await
                .unwrap()
        }
    };
    add_scene("chess", 2, 256 * KIB, evaluation(0.021, 0.83, 0.85, 40, 0)).await;
    add_scene("heads", 3, 512 * KIB, evaluation(0.034, 1.9, 0.6, 25, 1)).await;
    let catalogue = registry.catalogue();
    let new_job = |scene: &str| NewJob {
        kind: "fine_tune".into(),
        payload: json!({ "scene": scene }),
        max_attempts: 3,
    };
    let running = catalogue.enqueue_job(&new_job("office")).await.unwrap();
    let queued = catalogue.enqueue_job(&new_job("pumpkin")).await.unwrap();
    catalogue.claim_job("worker-1", None).await.unwrap().expect("a job to claim");
    // What the worker reports while training (see server/src/jobs.rs).
    let progress = |step: i64| {
        json!({
            "phase": "training", "step": step, "max_steps": 400, "loss": 0.0312,
            "cell_error_m": 0.12, "heldout_error_m": 0.047, "elapsed_s": 40.5, "eta_s": 95.2,
        })
    };
    catalogue.update_progress(&running.id, "worker-1", &progress(120)).await.unwrap();

    // Unfinished jobs are followed over their event streams: their rows are marked live.
    let mut page = browser::Browser::open(&service.url).await;
    let running_row = format!("document.getElementById('job-{}')", running.id);
    let dom = page.wait_for(&format!("{running_row}?.dataset.live === 'true'")).await;
    assert!(dom.contains(r#"<body data-state="ready">"#), "{dom}");

    // Storage: 3 MiB shared once plus 256 and 512 KiB of scene blobs, against two full models.
    assert!(element(&dom, "div", "stored-total").contains("3.75 MiB"), "{dom}");
    assert!(element(&dom, "div", "separate-total").contains("6.75 MiB"), "{dom}");
    assert!(element(&dom, "div", "scene-count").contains(">2<"), "{dom}");
    let chart = element(&dom, "svg", "storage-chart");
    assert_eq!(count(chart, r#"data-series="shared""#), 3, "a bar per event: {chart}");
    assert_eq!(count(chart, r#"data-series="scene""#), 3, "{chart}");
    assert_eq!(count(chart, r#"data-series="separate""#), 1, "{chart}");

    // Accuracy: a row per scene, and a curve per scene in each plot; a frame without a pose
    // counts in the curve's frames but never reaches it.
    for (name, share, median, frames, localized) in [
        ("chess", "85.0%", "2.1 cm", "40", 40),
        ("heads", "60.0%", "3.4 cm", "25 (24 localized)", 24),
    ] {
        let row = scene_row(&dom, name);
        assert!(row.contains(share) && row.contains(median), "{name}: {row}");
        assert!(row.contains(&format!(">{frames}<")), "{name}: {row}");
        for plot in ["translation-curve", "rotation-curve"] {
            let svg = element(&dom, "svg", plot);
            let curve = format!(
                r#"data-scene="{name}" data-frames="{}" data-localized="{localized}""#,
                frames.split(' ').next().unwrap()
            );
            assert_eq!(count(svg, &curve), 1, "{plot}: {svg}");
        }
    }

    // Jobs: the running one with its progress bar and details, the queued one waiting.
    let row = element(&dom, "tr", &format!("job-{}", running.id));
    assert!(row.contains(r#"data-state="running""#), "{row}");
    assert!(row.contains(r#"data-progress="0.3""#) && row.contains("120 / 400 steps"), "{row}");
    assert!(row.contains("training · loss 0.0312 · cell error 12.0 cm"), "{row}");
    assert!(row.contains("held-out error 4.7 cm · elapsed 41 s · ETA 1 min 35 s"), "{row}");
    let row = element(&dom, "tr", &format!("job-{}", queued.id));
    assert!(row.contains("waiting for a worker"), "{row}");

    screenshot(&mut page, "live-jobs").await;

    // Progress moves the bar: over the event stream, far sooner than the page's periodic
    // refresh (every 10 s) would.
    let sent = Instant::now();
    catalogue.update_progress(&running.id, "worker-1", &progress(300)).await.unwrap();
    page.wait_for(&format!("{running_row}.querySelector('[data-progress=\"0.75\"]')")).await;
    assert!(sent.elapsed() < BY_EVENT, "progress took {:?}: not by event", sent.elapsed());

    // The job ends with a new scene: its `done` event makes the page redraw everything.
    let sent = Instant::now();
    add_scene("office", 4, 256 * KIB, evaluation(0.05, 1.2, 0.4, 10, 0)).await;
    catalogue.complete_job(&running.id, "worker-1", &json!({ "scene": "office" })).await.unwrap();
    let dom = page.wait_for("document.querySelector('tr[data-scene=\"office\"]')").await;
    assert!(
        element(&dom, "tr", &format!("job-{}", running.id)).contains(r#"data-state="succeeded""#)
    );
    assert!(element(&dom, "div", "scene-count").contains(">3<"), "{dom}");
    assert!(scene_row(&dom, "office").contains("40.0%"), "{dom}");
    assert!(sent.elapsed() < BY_EVENT, "the new scene took {:?}: not by event", sent.elapsed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_explains_an_empty_service() {
    let service = start(AccessPolicy::default()).await;
    let mut page = browser::Browser::open(&service.url).await;
    let dom = page.wait_for("document.body.dataset.state !== 'loading'").await;
    assert!(dom.contains(r#"<body data-state="ready">"#), "{dom}");
    assert!(dom.contains("No models stored yet."), "{dom}");
    assert!(dom.contains("No scenes yet:") && dom.contains("POST /v1/scenes"), "{dom}");
    assert!(dom.contains("No jobs yet."), "{dom}");
    screenshot(&mut page, "empty").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_asks_for_the_token_when_reads_are_guarded() {
    let access = AccessPolicy { token: Some("s3cret".into()), guard_reads: true };
    let service = start(access).await;
    let mut page = browser::Browser::open(&service.url).await;
    let dom = page.wait_for("document.body.dataset.state !== 'loading'").await;
    assert!(dom.contains(r#"<body data-state="error">"#), "{dom}");
    let alert = element(&dom, "div", "alert");
    assert!(alert.contains("401 Unauthorized") && alert.contains("bearer token"), "{alert}");
    assert!(
        dom.contains(r#"<form id="token-form" autocomplete="off" class="needs-token">"#),
        "{dom}"
    );
    screenshot(&mut page, "unauthorized").await;

    // With the token saved, the page reads the catalogue.
    page.run(
        "document.getElementById('token').value = 's3cret'; \
         document.getElementById('token-form').requestSubmit();",
    )
    .await;
    let dom = page.wait_for("document.body.dataset.state === 'ready'").await;
    assert!(element(&dom, "div", "alert").contains("hidden"), "{dom}");
}

/// Saves what the page shows as `NAME.png` in `$OFVL_DASHBOARD_SCREENSHOTS`, if that is set.
async fn screenshot(page: &mut browser::Browser, name: &str) {
    if let Some(folder) = std::env::var_os("OFVL_DASHBOARD_SCREENSHOTS") {
        page.screenshot(&Path::new(&folder).join(format!("{name}.png"))).await;
    }
}

/// The accuracy table's row of a scene.
fn scene_row<'a>(dom: &'a str, name: &str) -> &'a str {
    let table = element(dom, "table", "accuracy-table");
    let row = &table[table
        .find(&format!(r#"<tr data-scene="{name}""#))
        .unwrap_or_else(|| panic!("no {name} in {table}"))..];
    &row[..row.find("</tr>").unwrap()]
}
