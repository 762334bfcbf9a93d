//! Many workers at once, on SQLite and PostgreSQL: no job claimed twice, no lost update, no
//! blob collected from under a registration.

use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use ofvl_registry::{Error, JobState, NewJob, NewScene, Registry};
use serde_json::json;

use crate::catalogue_test;
use crate::common::{Env, blob, evaluation};

const WORKERS: usize = 6;

catalogue_test!(workers_never_claim_a_job_twice, |env: Arc<Env>| async move {
    const JOBS: usize = 60;
    for i in 0..JOBS {
        let new = NewJob { kind: "fine_tune".into(), payload: json!({ "i": i }), max_attempts: 1 };
        env.catalogue().enqueue_job(&new).await.unwrap();
    }
    // Each worker has its own pool, as separate processes would.
    let mut tasks = Vec::new();
    for w in 0..WORKERS {
        let queue = env.reconnect().await;
        tasks.push(tokio::spawn(async move {
            let worker = format!("worker-{w}");
            let mut claimed = Vec::new();
            while let Some(job) = queue.claim_job(&worker, None).await.unwrap() {
                queue.update_progress(&job.id, &worker, &json!({ "by": worker })).await.unwrap();
                queue.complete_job(&job.id, &worker, &json!({ "by": worker })).await.unwrap();
                claimed.push(job.id);
            }
            queue.close().await;
            claimed
        }));
    }
    let mut all = Vec::new();
    for task in tasks {
        all.extend(task.await.unwrap());
    }
    let unique: HashSet<_> = all.iter().collect();
    assert_eq!((all.len(), unique.len()), (JOBS, JOBS), "a job was claimed twice or lost");
    let jobs = env.catalogue().jobs(None, 1000).await.unwrap();
    for job in jobs {
        assert_eq!((job.state, job.attempts), (JobState::Succeeded, 1));
        assert_eq!(job.progress, job.result, "progress and result by the same worker");
    }
});

catalogue_test!(concurrent_registrations_lose_no_update, |env: Arc<Env>| async move {
    const RETRAINS: usize = 3;
    let base = env
        .registry
        .register_base_model("base", json!({}), json!([]), 1000, blob(1000, 4000))
        .await
        .unwrap();
    let shared = NewScene { id: None, name: "shared".into(), base_model_id: base.id.clone() };
    let scene = env.registry.register_scene(&shared, blob(0, 100), 10, &evaluation(0.1)).await;
    let scene_id = scene.unwrap().scene_id;

    let mut tasks = Vec::new();
    for w in 0..WORKERS {
        let registry = Registry::new(env.reconnect().await, env.registry.blobs().clone());
        let (base_id, scene_id) = (base.id.clone(), scene_id.clone());
        tasks.push(tokio::spawn(async move {
            let mut versions = Vec::new();
            for r in 0..RETRAINS {
                let seed = (w * 100 + r + 1) as u64;
                let new = registry
                    .register_scene_version(&scene_id, blob(seed, 100 + r), 10, &evaluation(0.1))
                    .await
                    .unwrap();
                versions.push(new.version);
            }
            // Everyone also races for one new name: exactly one may win it.
            let contested =
                NewScene { id: None, name: "contested".into(), base_model_id: base_id.clone() };
            let won = match registry
                .register_scene(&contested, blob(5000 + w as u64, 50), 5, &evaluation(0.1))
                .await
            {
                Ok(_) => true,
                Err(Error::Conflict(_)) => false,
                Err(e) => panic!("{e}"),
            };
            let own = NewScene { id: None, name: format!("own-{w}"), base_model_id: base_id };
            registry
                .register_scene(&own, blob(6000 + w as u64, 60), 6, &evaluation(0.1))
                .await
                .unwrap();
            registry.catalogue().close().await;
            (versions, won)
        }));
    }
    let mut versions = vec![1];
    let mut winners = 0;
    for task in tasks {
        let (mine, won) = task.await.unwrap();
        versions.extend(mine);
        winners += usize::from(won);
    }
    versions.sort();
    let expected: Vec<i64> = (1..=(1 + WORKERS * RETRAINS) as i64).collect();
    assert_eq!(versions, expected, "every re-training got its own version");
    assert_eq!(winners, 1);

    let catalogue = env.catalogue();
    let scene = catalogue.scene(&scene_id).await.unwrap();
    assert_eq!(scene.latest_version, expected.len() as i64);
    assert_eq!(catalogue.scene_versions(&scene_id).await.unwrap().len(), expected.len());
    assert_eq!(catalogue.scenes().await.unwrap().len(), 2 + WORKERS);
    let report = catalogue.storage_report().await.unwrap();
    let scene_bytes: i64 = 100 + (WORKERS * (100 + 101 + 102)) as i64 + 50 + 60 * WORKERS as i64;
    assert_eq!(report.stored_bytes, 4000 + scene_bytes);
    let last = report.growth.last().unwrap();
    assert_eq!(
        (last.stored_bytes, last.separate_bytes),
        (report.stored_bytes, report.separate_bytes)
    );
    let mut stored = 0;
    for entry in &report.growth {
        stored += entry.stored_delta;
        assert_eq!(entry.stored_bytes, stored, "a cumulative total was computed from a stale one");
    }
});

/// Retries a registration that lost its blob to the collector: with pins that expire at once
/// nothing guarantees progress, but nothing dangling may ever be committed either.
macro_rules! until_not_collected {
    ($registration:expr) => {
        loop {
            match $registration.await {
                Err(Error::BlobCollected(_)) => continue,
                other => break other.unwrap(),
            }
        }
    };
}

catalogue_test!(garbage_collection_races_registrations_safely, |env: Arc<Env>| async move {
    // Pins expire at once, so the collector may take a blob between its put and its
    // registration: the registration must notice, never reference a deleted blob.
    let registry = env.registry.clone().with_pin_lease(Duration::ZERO);
    let base = until_not_collected!(registry.register_base_model(
        "base",
        json!({}),
        json!([]),
        1000,
        blob(1000, 2000)
    ));
    let stop = Arc::new(AtomicBool::new(false));
    // Collector passes completed so far: a worker waits for a pass that began after its
    // delete, so the collector surely runs between registrations however the threads are
    // scheduled (left to chance, a fast machine finished the workers before any pass).
    let passes = Arc::new(AtomicUsize::new(0));
    let collector = {
        let registry = Registry::new(env.reconnect().await, registry.blobs().clone());
        let (stop, passes) = (stop.clone(), passes.clone());
        tokio::spawn(async move {
            let mut deleted = 0;
            while !stop.load(Ordering::Relaxed) {
                deleted += registry.collect_garbage(Duration::ZERO).await.unwrap().deleted.len();
                passes.fetch_add(1, Ordering::SeqCst);
                tokio::task::yield_now().await;
            }
            registry.catalogue().close().await;
            deleted
        })
    };
    let mut tasks = Vec::new();
    for w in 0..3u64 {
        let registry = registry.clone();
        let base_id = base.id.clone();
        let passes = passes.clone();
        tasks.push(tokio::spawn(async move {
            let scene = NewScene { id: None, name: format!("scene-{w}"), base_model_id: base_id };
            let eval = evaluation(0.1);
            let first =
                until_not_collected!(registry.register_scene(&scene, blob(w * 100, 300), 1, &eval));
            for r in 1..8 {
                // Each re-training replaces its scene's blob and drops the old version, so
                // the collector always has garbage to chew on.
                let data = blob(w * 100 + r, 300);
                let v = until_not_collected!(registry.register_scene_version(
                    &first.scene_id,
                    data.clone(),
                    1,
                    &eval
                ));
                registry
                    .catalogue()
                    .delete_scene_version(&first.scene_id, v.version - 1)
                    .await
                    .unwrap();
                let seen = passes.load(Ordering::SeqCst);
                let next_pass = async {
                    while passes.load(Ordering::SeqCst) < seen + 2 {
                        tokio::time::sleep(Duration::from_millis(1)).await;
                    }
                };
                tokio::time::timeout(Duration::from_secs(30), next_pass)
                    .await
                    .expect("the collector keeps running");
            }
            first.scene_id
        }));
    }
    let mut scenes = Vec::new();
    for task in tasks {
        scenes.push(task.await.unwrap());
    }
    stop.store(true, Ordering::Relaxed);
    let deleted = collector.await.unwrap();
    assert!(deleted > 0, "the collector deleted the versions dropped between registrations");
    for scene_id in scenes {
        let (version, data) = registry.scene_blob(&scene_id, None).await.unwrap();
        assert_eq!(data.len(), 300);
        assert_eq!(registry.catalogue().scene_versions(&scene_id).await.unwrap(), [version]);
    }
    assert_eq!(registry.base_model_blob(&base.id).await.unwrap().1, blob(1000, 2000));
    // The last versions dropped may have outlived the collector's last pass.
    registry.collect_garbage(Duration::ZERO).await.unwrap();
    assert_eq!(registry.blobs().list().await.unwrap().len(), 4, "only the live blobs are left");
});
