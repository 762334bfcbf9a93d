//! Base models, scenes, versions, storage accounting, crash safety and garbage collection,
//! on SQLite and PostgreSQL.

use std::sync::Arc;
use std::time::Duration;

use ofvl_registry::{
    BaseModel, Error, LedgerEvent, NewScene, NewSceneVersion, RegisterStep, Registry, SceneStatus,
    StorageReport,
};
use serde_json::json;

use crate::catalogue_test;
use crate::common::{Env, blob, evaluation};

const BASE_BYTES: usize = 5000;

async fn base_model(registry: &Registry) -> BaseModel {
    registry
        .register_base_model(
            "base",
            json!({ "preset": "tiny", "scenes": 3 }),
            json!([0.1, 0.7, 0.9]),
            1234,
            blob(100, BASE_BYTES),
        )
        .await
        .unwrap()
}

fn new_scene(name: &str, base: &BaseModel) -> NewScene {
    NewScene { id: None, name: name.into(), base_model_id: base.id.clone() }
}

/// The ledger's running totals agree with its deltas and with the report's totals.
fn assert_ledger_consistent(report: &StorageReport) {
    let (mut stored, mut separate) = (0, 0);
    for entry in &report.growth {
        stored += entry.stored_delta;
        assert_eq!(entry.stored_bytes, stored, "entry {}", entry.seq);
        separate = entry.separate_bytes;
    }
    assert_eq!(report.stored_bytes, stored);
    assert_eq!(report.separate_bytes, separate);
}

catalogue_test!(scene_lifecycle_versions_and_rollback, |env: Arc<Env>| async move {
    let registry = &env.registry;
    let base = base_model(registry).await;
    assert_eq!(base.bytes, BASE_BYTES as i64);
    assert_eq!(registry.catalogue().base_model(&base.id).await.unwrap(), base);

    let v1 = registry
        .register_scene(&new_scene("kitchen", &base), blob(1, 300), 40, &evaluation(0.05))
        .await
        .unwrap();
    assert_eq!(v1.version, 1);
    let scene = registry.catalogue().scene_by_name("kitchen").await.unwrap();
    assert_eq!((scene.current_version, scene.status), (1, SceneStatus::Ready));

    // Re-training makes version 2 current; the first is kept.
    registry.catalogue().set_scene_status(&scene.id, SceneStatus::Retraining).await.unwrap();
    let v2 = registry
        .register_scene_version(&scene.id, blob(2, 320), 40, &evaluation(0.03))
        .await
        .unwrap();
    assert_eq!(v2.version, 2);
    let scene = registry.catalogue().scene(&scene.id).await.unwrap();
    assert_eq!((scene.current_version, scene.status), (2, SceneStatus::Ready));
    let (current, data) = registry.scene_blob(&scene.id, None).await.unwrap();
    assert_eq!((current.version, data), (2, blob(2, 320)));
    assert_eq!(current.evaluation, evaluation(0.03));

    // Rolling back is one call, and only to a kept version.
    let scene = registry.catalogue().rollback_scene(&scene.id, 1).await.unwrap();
    assert_eq!(scene.current_version, 1);
    assert_eq!(registry.scene_blob(&scene.id, None).await.unwrap().1, blob(1, 300));
    assert!(matches!(
        registry.catalogue().rollback_scene(&scene.id, 7).await,
        Err(Error::NotFound { .. })
    ));
    let versions = registry.catalogue().scene_versions(&scene.id).await.unwrap();
    assert_eq!(versions.iter().map(|v| v.version).collect::<Vec<_>>(), [1, 2]);

    // The current version cannot be removed; another one can, and its number is not reused.
    assert!(matches!(
        registry.catalogue().delete_scene_version(&scene.id, 1).await,
        Err(Error::Conflict(_))
    ));
    registry.catalogue().delete_scene_version(&scene.id, 2).await.unwrap();
    let v3 = registry
        .register_scene_version(&scene.id, blob(3, 310), 40, &evaluation(0.04))
        .await
        .unwrap();
    assert_eq!(v3.version, 3);

    // A base model with scenes cannot go; a scene can, with its versions.
    assert!(matches!(
        registry.catalogue().delete_base_model(&base.id).await,
        Err(Error::Conflict(_))
    ));
    registry.catalogue().delete_scene(&scene.id).await.unwrap();
    assert!(matches!(registry.catalogue().scene(&scene.id).await, Err(Error::NotFound { .. })));
    assert!(matches!(
        registry.catalogue().scene_version(&scene.id, Some(1)).await,
        Err(Error::NotFound { .. })
    ));
    assert!(registry.catalogue().scenes().await.unwrap().is_empty());
    registry.catalogue().delete_base_model(&base.id).await.unwrap();

    let report = registry.catalogue().storage_report().await.unwrap();
    assert_eq!((report.stored_bytes, report.separate_bytes), (0, 0));
    assert_ledger_consistent(&report);
    let events: Vec<_> = report.growth.iter().map(|e| e.event).collect();
    use LedgerEvent::*;
    assert_eq!(
        events,
        [
            SharedBlobAdded,
            SceneVersionAdded,
            SceneVersionAdded,
            SceneVersionRemoved,
            SceneVersionAdded,
            SceneVersionRemoved,
            SceneVersionRemoved,
            SharedBlobRemoved
        ]
    );
});

catalogue_test!(names_are_unique_and_references_checked, |env: Arc<Env>| async move {
    // Pins that run out at once, so the refused registrations' blobs are garbage right away.
    let registry = &env.registry.clone().with_pin_lease(Duration::ZERO);
    let base = base_model(registry).await;
    let again = registry.register_base_model("base", json!({}), json!([]), 1, blob(101, 10)).await;
    assert!(matches!(again, Err(Error::Conflict(_))), "{again:?}");
    registry
        .register_scene(&new_scene("office", &base), blob(1, 100), 10, &evaluation(0.1))
        .await
        .unwrap();
    let again = registry
        .register_scene(&new_scene("office", &base), blob(2, 100), 10, &evaluation(0.1))
        .await;
    assert!(matches!(again, Err(Error::Conflict(_))), "{again:?}");
    let orphan = NewScene { id: None, name: "lost".into(), base_model_id: "no-such-model".into() };
    let result = registry.register_scene(&orphan, blob(3, 100), 10, &evaluation(0.1)).await;
    assert!(matches!(result, Err(Error::NotFound { .. })), "{result:?}");
    let result =
        registry.register_scene_version("no-such-scene", blob(3, 100), 10, &evaluation(0.1)).await;
    assert!(matches!(result, Err(Error::NotFound { .. })), "{result:?}");
    assert_eq!(registry.catalogue().scenes().await.unwrap().len(), 1);
    // Refused registrations leave only unreferenced blobs, which the collector takes.
    let collected = registry.collect_garbage(Duration::from_secs(3600)).await.unwrap();
    assert_eq!(collected.deleted.len(), 3, "{collected:?}");
});

catalogue_test!(storage_counts_shared_blob_once, |env: Arc<Env>| async move {
    let registry = &env.registry;
    let base = base_model(registry).await;
    let sizes = [300usize, 250, 400];
    for (i, size) in sizes.iter().enumerate() {
        registry
            .register_scene(
                &new_scene(&format!("scene-{i}"), &base),
                blob(i as u64, *size),
                10 * (i as i64 + 1),
                &evaluation(0.05),
            )
            .await
            .unwrap();
    }
    // Identical content registered as a re-training is stored once more: not at all.
    let first = registry.catalogue().scene_by_name("scene-0").await.unwrap();
    registry.register_scene_version(&first.id, blob(0, 300), 10, &evaluation(0.05)).await.unwrap();

    let report = registry.catalogue().storage_report().await.unwrap();
    let base_bytes = BASE_BYTES as i64;
    let scene_bytes: i64 = sizes.iter().map(|&s| s as i64).sum();
    assert_eq!(report.stored_bytes, base_bytes + scene_bytes);
    assert_eq!(report.separate_bytes, 4 * base_bytes + scene_bytes + 300);
    assert_eq!(report.stored_params, 1234 + 10 + 20 + 30 + 10);
    assert_eq!(report.separate_params, 4 * 1234 + 10 + 20 + 30 + 10);
    assert_eq!(report.base_models.len(), 1);
    assert_eq!(report.base_models[0].scenes, 3);
    let s0 = &report.scenes[0];
    assert_eq!((s0.current_version, s0.versions, s0.versions_bytes), (2, 2, 600));
    assert_eq!(s0.separate_bytes, base_bytes + 300);
    assert_ledger_consistent(&report);
    // Growth after each added scene: the shared blob first, then one scene blob per step.
    let stored: Vec<_> = report.growth.iter().map(|e| e.stored_bytes).collect();
    assert_eq!(
        stored,
        [base_bytes, base_bytes + 300, base_bytes + 550, base_bytes + 950, base_bytes + 950]
    );
    let separate: Vec<_> = report.growth.iter().map(|e| e.separate_bytes).collect();
    assert_eq!(
        separate[1..],
        [base_bytes + 300, 2 * base_bytes + 550, 3 * base_bytes + 950, 4 * base_bytes + 1250]
    );
    assert_eq!(report.growth[4].stored_delta, 0);
});

catalogue_test!(crash_at_any_step_leaves_no_half_registered_scene, |env: Arc<Env>| async move {
    let base = base_model(&env.registry).await;
    let existing = env
        .registry
        .register_scene(&new_scene("existing", &base), blob(1, 200), 10, &evaluation(0.05))
        .await
        .unwrap();
    let before = env.catalogue().storage_report().await.unwrap();

    for (i, step) in RegisterStep::ALL.into_iter().enumerate() {
        let crashing = env.registry.clone().with_pin_lease(Duration::ZERO).with_fault_hook(
            Arc::new(move |at| if at == step { Err(Error::Injected(at)) } else { Ok(()) }),
        );
        let seed = 10 + i as u64;
        let fresh = crashing
            .register_scene(&new_scene("crashy", &base), blob(seed, 222), 10, &evaluation(0.1))
            .await;
        assert!(matches!(fresh, Err(Error::Injected(s)) if s == step), "{step:?}: {fresh:?}");
        let retrain = crashing
            .register_scene_version(&existing.scene_id, blob(seed + 100, 222), 10, &evaluation(0.1))
            .await;
        assert!(matches!(retrain, Err(Error::Injected(s)) if s == step), "{step:?}: {retrain:?}");

        // Nothing of either registration is visible, seen from a fresh connection too.
        let other = env.reconnect().await;
        for catalogue in [env.catalogue(), &other] {
            assert!(matches!(catalogue.scene_by_name("crashy").await, Err(Error::NotFound { .. })));
            let scene = catalogue.scene(&existing.scene_id).await.unwrap();
            assert_eq!((scene.current_version, scene.latest_version), (1, 1), "{step:?}");
            assert_eq!(catalogue.scene_versions(&scene.id).await.unwrap().len(), 1);
            assert_eq!(catalogue.storage_report().await.unwrap(), before, "{step:?}");
        }
        other.close().await;
    }

    // The crashes left blobs behind (the ones past the put) but no references to them.
    let collected = env.registry.collect_garbage(Duration::from_secs(3600)).await.unwrap();
    assert_eq!(collected.deleted.len(), 2 * RegisterStep::ALL.len(), "{collected:?}");
    assert_eq!(env.registry.blobs().list().await.unwrap().len(), 2);

    // And the same registration goes through once nothing crashes.
    let version = env
        .registry
        .register_scene(&new_scene("crashy", &base), blob(10, 222), 10, &evaluation(0.1))
        .await
        .unwrap();
    assert_eq!(env.registry.scene_blob(&version.scene_id, None).await.unwrap().1, blob(10, 222));
    assert_ledger_consistent(&env.catalogue().storage_report().await.unwrap());
});

catalogue_test!(corrupt_scene_blob_is_refused, |env: Arc<Env>| async move {
    let base = base_model(&env.registry).await;
    let version = env
        .registry
        .register_scene(&new_scene("lobby", &base), blob(1, 2000), 10, &evaluation(0.05))
        .await
        .unwrap();
    let path = env.blob_dir.join(env.registry.blobs().location(&version.blob_id).as_ref());
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[1000] ^= 0x80;
    std::fs::write(&path, bytes).unwrap();
    let loaded = env.registry.scene_blob(&version.scene_id, None).await;
    assert!(matches!(loaded, Err(Error::CorruptBlob { .. })), "{loaded:?}");
    assert_eq!(env.registry.base_model_blob(&base.id).await.unwrap().1, blob(100, BASE_BYTES));
});

catalogue_test!(garbage_collection_keeps_what_is_used, |env: Arc<Env>| async move {
    let registry = &env.registry;
    let short_lease = registry.clone().with_pin_lease(Duration::ZERO);
    let base = base_model(registry).await;
    let kept = registry
        .register_scene(&new_scene("kept", &base), blob(1, 100), 10, &evaluation(0.05))
        .await
        .unwrap();
    let gone = registry
        .register_scene(&new_scene("gone", &base), blob(2, 100), 10, &evaluation(0.05))
        .await
        .unwrap();
    registry.catalogue().delete_scene(&gone.scene_id).await.unwrap();
    // Stored but not (yet) registered: one still pinned, one whose pin ran out.
    let pinned = registry.store_blob(blob(3, 100)).await.unwrap();
    let abandoned = short_lease.store_blob(blob(4, 100)).await.unwrap();
    // And an object that no registry wrote.
    let stray = registry.blobs().put(blob(5, 100)).await.unwrap();

    let report = registry.collect_garbage(Duration::from_secs(3600)).await.unwrap();
    let mut expected = vec![gone.blob_id.clone(), abandoned.id.clone()];
    expected.sort();
    assert_eq!(report.deleted, expected, "a young stray object is left alone");
    assert_eq!(report.freed_bytes, 200);
    let report = registry.collect_garbage(Duration::ZERO).await.unwrap();
    assert_eq!(report.deleted, [stray.id]);

    let mut left: Vec<_> =
        registry.blobs().list().await.unwrap().into_iter().map(|b| b.id).collect();
    left.sort();
    let mut used = vec![base.blob_id.clone(), kept.blob_id.clone(), pinned.id.clone()];
    used.sort();
    assert_eq!(left, used);
    assert!(registry.collect_garbage(Duration::ZERO).await.unwrap().deleted.is_empty());
    assert_eq!(registry.scene_blob(&kept.scene_id, None).await.unwrap().1, blob(1, 100));
});

catalogue_test!(collector_finishes_what_a_dead_collector_left, |env: Arc<Env>| async move {
    let registry = &env.registry;
    let stored = registry.store_blob(blob(1, 100)).await.unwrap();
    // A collector died after claiming the blob: the row says `deleting`, the object is there.
    sqlx::query("UPDATE blobs SET state = 'deleting', claimed_at = 0 WHERE id = $1")
        .bind(stored.id.as_str())
        .execute(registry.catalogue().pool())
        .await
        .unwrap();
    let pin = registry.store_blob(blob(1, 100)).await;
    assert!(matches!(pin, Err(Error::BlobCollected(_))), "{pin:?}");
    let report = registry.collect_garbage(Duration::from_secs(3600)).await.unwrap();
    assert_eq!(report.deleted, std::slice::from_ref(&stored.id));
    assert!(!registry.blobs().exists(&stored.id).await.unwrap());
    // Once it is gone, the blob can be stored again.
    registry.store_blob(blob(1, 100)).await.unwrap();
    assert!(registry.blobs().exists(&stored.id).await.unwrap());
});

catalogue_test!(registration_refuses_a_pin_the_collector_undid, |env: Arc<Env>| async move {
    let base = base_model(&env.registry).await;
    let slow = env.registry.clone().with_pin_lease(Duration::ZERO);
    // A slow registration pins and stores its blob, then stalls past its pin lease ...
    let stale_pin = slow.store_blob(blob(1, 100)).await.unwrap();
    let report = env.registry.collect_garbage(Duration::ZERO).await.unwrap();
    assert_eq!(report.deleted, std::slice::from_ref(&stale_pin.id));
    // ... and another registration pins the same content anew (but has not put it yet).
    let fresh_pin = env.catalogue().pin_blob(&stale_pin.id, 100, i64::MAX).await.unwrap();
    assert_ne!(fresh_pin.incarnation, stale_pin.incarnation);
    // The slow one must not reference a blob whose object is gone.
    let version =
        NewSceneVersion { blob: stale_pin.clone(), params: 1, evaluation: evaluation(0.1) };
    let result = env.catalogue().register_scene(&new_scene("late", &base), &version).await;
    assert!(matches!(result, Err(Error::BlobCollected(_))), "{result:?}");
    assert!(matches!(env.catalogue().scene_by_name("late").await, Err(Error::NotFound { .. })));
    // Through the registry the same registration stores the blob again and succeeds.
    let version = slow
        .register_scene(&new_scene("late", &base), blob(1, 100), 1, &evaluation(0.1))
        .await
        .unwrap();
    assert_eq!(env.registry.scene_blob(&version.scene_id, None).await.unwrap().1, blob(1, 100));
});
