//! The job queue on SQLite and PostgreSQL.

use std::sync::Arc;
use std::time::Duration;

use ofvl_registry::{Error, JobState, NewJob};
use serde_json::json;

use crate::catalogue_test;
use crate::common::Env;

fn job(kind: &str, max_attempts: i64) -> NewJob {
    NewJob { kind: kind.into(), payload: json!({ "scene": "kitchen" }), max_attempts }
}

catalogue_test!(job_lifecycle, |env: Arc<Env>| async move {
    let queue = env.catalogue();
    assert!(queue.claim_job("w1", None).await.unwrap().is_none());
    let tune = queue.enqueue_job(&job("fine_tune", 3)).await.unwrap();
    let eval = queue.enqueue_job(&job("evaluate", 3)).await.unwrap();
    assert_eq!((tune.state, tune.attempts), (JobState::Queued, 0));

    // Kinds filter what a worker takes; the oldest matching job comes first.
    let claimed = queue.claim_job("w1", Some("evaluate")).await.unwrap().unwrap();
    assert_eq!(claimed.id, eval.id);
    assert_eq!(
        (claimed.state, claimed.attempts, claimed.worker_id.as_deref()),
        (JobState::Running, 1, Some("w1"))
    );
    assert!(queue.claim_job("w2", Some("evaluate")).await.unwrap().is_none());
    let claimed = queue.claim_job("w2", None).await.unwrap().unwrap();
    assert_eq!(claimed.id, tune.id);

    queue.heartbeat(&tune.id, "w2").await.unwrap();
    queue.update_progress(&tune.id, "w2", &json!({ "step": 10, "of": 100 })).await.unwrap();
    // Only the holder may report on a job.
    assert!(matches!(queue.heartbeat(&tune.id, "w1").await, Err(Error::Conflict(_))));
    assert!(matches!(
        queue.complete_job(&tune.id, "w1", &json!(null)).await,
        Err(Error::Conflict(_))
    ));
    let done = queue.complete_job(&tune.id, "w2", &json!({ "version": 1 })).await.unwrap();
    assert_eq!(done.state, JobState::Succeeded);
    assert_eq!(done.progress, Some(json!({ "step": 10, "of": 100 })));
    assert_eq!(done.result, Some(json!({ "version": 1 })));
    assert!(done.finished_at.is_some() && done.worker_id.is_none());

    let failed = queue.fail_job(&eval.id, "w1", "out of memory").await.unwrap();
    assert_eq!((failed.state, failed.error.as_deref()), (JobState::Failed, Some("out of memory")));
    assert!(matches!(queue.cancel_job(&eval.id).await, Err(Error::Conflict(_))));
    assert!(matches!(queue.job("nope").await, Err(Error::NotFound { .. })));
    assert!(matches!(queue.heartbeat("nope", "w1").await, Err(Error::NotFound { .. })));

    let all = queue.jobs(None, 10).await.unwrap();
    assert_eq!(all.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(), [&eval.id, &tune.id]);
    let succeeded = queue.jobs(Some(JobState::Succeeded), 10).await.unwrap();
    assert_eq!(succeeded.len(), 1);
    assert!(matches!(queue.enqueue_job(&job("x", 0)).await, Err(Error::Invalid(_))));
});

catalogue_test!(cancelled_job_stops_its_worker, |env: Arc<Env>| async move {
    let queue = env.catalogue();
    let queued = queue.enqueue_job(&job("fine_tune", 1)).await.unwrap();
    assert_eq!(queue.cancel_job(&queued.id).await.unwrap().state, JobState::Cancelled);
    assert!(queue.claim_job("w1", None).await.unwrap().is_none());

    let running = queue.enqueue_job(&job("fine_tune", 1)).await.unwrap();
    queue.claim_job("w1", None).await.unwrap().unwrap();
    queue.cancel_job(&running.id).await.unwrap();
    // The worker learns at its next heartbeat and cannot overwrite the cancellation.
    assert!(matches!(queue.heartbeat(&running.id, "w1").await, Err(Error::Conflict(_))));
    assert!(matches!(
        queue.complete_job(&running.id, "w1", &json!(null)).await,
        Err(Error::Conflict(_))
    ));
    assert_eq!(queue.job(&running.id).await.unwrap().state, JobState::Cancelled);
});

catalogue_test!(dead_worker_job_is_retried_then_failed, |env: Arc<Env>| async move {
    let queue = env.catalogue();
    // Long enough that the live worker's heartbeat, sent just before each reaping, is not
    // stale by then on a loaded machine (50 ms failed there).
    let stale = Duration::from_millis(400);
    let id = queue.enqueue_job(&job("fine_tune", 2)).await.unwrap().id;
    let live = queue.enqueue_job(&job("fine_tune", 2)).await.unwrap().id;
    queue.claim_job("dies", None).await.unwrap().unwrap();
    queue.claim_job("lives", None).await.unwrap().unwrap();
    tokio::time::sleep(stale * 3).await;
    queue.heartbeat(&live, "lives").await.unwrap();

    // First death: back in the queue, the attempt counted.
    let reaped = queue.reap_stale_jobs(stale).await.unwrap();
    assert_eq!((reaped.requeued, reaped.failed), (vec![id.clone()], vec![]));
    let requeued = queue.job(&id).await.unwrap();
    assert_eq!((requeued.state, requeued.attempts), (JobState::Queued, 1));
    assert!(requeued.error.is_some() && requeued.worker_id.is_none());
    // The dead worker, should it wake up, no longer owns the job.
    assert!(matches!(queue.heartbeat(&id, "dies").await, Err(Error::Conflict(_))));

    // Second death uses up the attempts: failed for good.
    let again = queue.claim_job("dies-too", None).await.unwrap().unwrap();
    assert_eq!((again.id.as_str(), again.attempts), (id.as_str(), 2));
    tokio::time::sleep(stale * 3).await;
    queue.heartbeat(&live, "lives").await.unwrap();
    let reaped = queue.reap_stale_jobs(stale).await.unwrap();
    assert_eq!((reaped.requeued, reaped.failed), (vec![], vec![id.clone()]));
    let failed = queue.job(&id).await.unwrap();
    assert_eq!((failed.state, failed.attempts), (JobState::Failed, 2));
    assert_eq!(queue.job(&live).await.unwrap().state, JobState::Running);
});

catalogue_test!(checkpoints_live_as_long_as_their_job, |env: Arc<Env>| async move {
    let registry = &env.registry;
    let queue = env.catalogue();
    let tune = queue.enqueue_job(&job("fine_tune", 3)).await.unwrap();
    queue.claim_job("w1", None).await.unwrap().unwrap();
    let first = registry.store_blob(bytes::Bytes::from_static(b"checkpoint one")).await.unwrap();
    queue.save_checkpoint(&tune.id, "w1", &first, &json!({ "steps": 10 })).await.unwrap();
    let saved = queue.job(&tune.id).await.unwrap().checkpoint.unwrap();
    assert_eq!((saved.blob_id, saved.meta), (first.id.clone(), json!({ "steps": 10 })));
    // Only the job's holder may save one.
    let other = registry.store_blob(bytes::Bytes::from_static(b"not mine")).await.unwrap();
    let refused = queue.save_checkpoint(&tune.id, "w2", &other, &json!({})).await;
    assert!(matches!(refused, Err(Error::Conflict(_))), "{refused:?}");

    // The job's reference keeps its checkpoint from the collector, while requeued too.
    let collected = registry.collect_garbage(Duration::ZERO).await.unwrap();
    assert!(!collected.deleted.contains(&first.id), "{collected:?}");
    registry.blobs().get(&first.id).await.unwrap();
    tokio::time::sleep(Duration::from_millis(5)).await;
    queue.reap_stale_jobs(Duration::from_millis(1)).await.unwrap();
    assert_eq!(queue.job(&tune.id).await.unwrap().state, JobState::Queued);
    assert!(registry.collect_garbage(Duration::ZERO).await.unwrap().deleted.is_empty());

    // A newer checkpoint replaces it; the older one is garbage, and so is the last one
    // once the job is over.
    queue.claim_job("w2", None).await.unwrap().unwrap();
    let second = registry.store_blob(bytes::Bytes::from_static(b"checkpoint two")).await.unwrap();
    queue.save_checkpoint(&tune.id, "w2", &second, &json!({ "steps": 20 })).await.unwrap();
    let collected = registry.collect_garbage(Duration::ZERO).await.unwrap();
    assert_eq!(collected.deleted, std::slice::from_ref(&first.id));
    queue.complete_job(&tune.id, "w2", &json!(null)).await.unwrap();
    let collected = registry.collect_garbage(Duration::ZERO).await.unwrap();
    assert_eq!(collected.deleted, std::slice::from_ref(&second.id));
});
