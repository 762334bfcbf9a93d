//! The blob store on a local folder and on the S3 server.

use std::sync::Arc;

use object_store::{ObjectStoreExt, PutPayload};
use ofvl_registry::{BlobId, BlobStore, Error};

use crate::blob_test;
use crate::common::{BlobEnv, Store, blob};

blob_test!(put_get_roundtrip_stores_content_once, |env: BlobEnv| async move {
    let data = blob(1, 10_000);
    let first = env.blobs.put(data.clone()).await.unwrap();
    assert_eq!(first.id, BlobId::of(&data));
    assert_eq!(first.bytes, 10_000);
    assert!(first.created);
    let again = env.blobs.put(data.clone()).await.unwrap();
    assert_eq!(again.id, first.id);
    assert!(!again.created, "the same content is not written twice");
    let other = env.blobs.put(blob(2, 500)).await.unwrap();

    assert_eq!(env.blobs.get(&first.id).await.unwrap(), data);
    assert!(env.blobs.exists(&first.id).await.unwrap());
    let listed: Vec<_> =
        env.blobs.list().await.unwrap().into_iter().map(|b| (b.id, b.bytes)).collect();
    let mut expected = vec![(first.id.clone(), 10_000), (other.id.clone(), 500)];
    expected.sort();
    assert_eq!(listed, expected);
});

blob_test!(corrupt_blob_is_refused, |env: BlobEnv| async move {
    let stored = env.blobs.put(blob(3, 4096)).await.unwrap();
    // Same name, other bytes: what bit rot or a tampering hand leaves behind.
    let location = env.raw_location(&stored.id);
    env.raw.put(&location, PutPayload::from(blob(4, 4096))).await.unwrap();
    match env.blobs.get(&stored.id).await {
        Err(Error::CorruptBlob { id, actual }) => {
            assert_eq!(id, stored.id);
            assert_eq!(actual, BlobId::of(&blob(4, 4096)).to_string());
        }
        other => panic!("a corrupt blob was not refused: {other:?}"),
    }
});

blob_test!(missing_blob_and_delete, |env: BlobEnv| async move {
    let id = BlobId::of(b"never stored");
    assert!(matches!(env.blobs.get(&id).await, Err(Error::NotFound { .. })));
    assert!(!env.blobs.exists(&id).await.unwrap());
    let stored = env.blobs.put(blob(5, 100)).await.unwrap();
    env.blobs.delete(&stored.id).await.unwrap();
    env.blobs.delete(&stored.id).await.unwrap(); // deleting twice is fine
    assert!(!env.blobs.exists(&stored.id).await.unwrap());
    assert!(env.blobs.list().await.unwrap().is_empty());
});

blob_test!(concurrent_puts_of_one_blob_store_it_once, |env: BlobEnv| async move {
    let data = blob(6, 200_000);
    let blobs = Arc::new(env.blobs.clone());
    let tasks: Vec<_> = (0..8)
        .map(|_| {
            let (blobs, data) = (blobs.clone(), data.clone());
            tokio::spawn(async move { blobs.put(data).await.unwrap() })
        })
        .collect();
    let mut created = 0;
    for task in tasks {
        created += usize::from(task.await.unwrap().created);
    }
    assert!(created >= 1);
    if env.kind == Store::Local {
        assert_eq!(created, 1, "a local create is exclusive");
    }
    assert_eq!(env.blobs.list().await.unwrap().len(), 1);
    assert_eq!(env.blobs.get(&BlobId::of(&data)).await.unwrap(), data);
});

#[tokio::test]
async fn local_blob_flipped_on_disk_is_refused() {
    let env = BlobEnv::new(Store::Local).await;
    let stored = env.blobs.put(blob(7, 1000)).await.unwrap();
    let file = env.dir.path().join("blobs").join(env.raw_location(&stored.id).as_ref());
    let mut bytes = std::fs::read(&file).unwrap();
    bytes[500] ^= 0x01;
    std::fs::write(&file, bytes).unwrap();
    assert!(matches!(env.blobs.get(&stored.id).await, Err(Error::CorruptBlob { .. })));
}

#[tokio::test]
async fn local_half_written_files_are_invisible() {
    let env = BlobEnv::new(Store::Local).await;
    let id = BlobId::of(&blob(8, 1000));
    // An interrupted put leaves only a staging file beside the final name.
    let file = env.dir.path().join("blobs").join(env.raw_location(&id).as_ref());
    std::fs::create_dir_all(file.parent().unwrap()).unwrap();
    std::fs::write(format!("{}#1", file.display()), &blob(8, 1000)[..300]).unwrap();
    assert!(env.blobs.list().await.unwrap().is_empty());
    assert!(matches!(env.blobs.get(&id).await, Err(Error::NotFound { .. })));
    assert!(env.blobs.put(blob(8, 1000)).await.unwrap().created);
    assert_eq!(env.blobs.get(&id).await.unwrap(), blob(8, 1000));
}

#[tokio::test]
async fn open_understands_paths_and_urls() {
    let dir = tempfile::tempdir().unwrap();
    let plain = BlobStore::open(dir.path().join("a").to_str().unwrap()).unwrap();
    let url = BlobStore::open(&format!("file://{}", dir.path().join("a").display())).unwrap();
    let stored = plain.put(blob(9, 10)).await.unwrap();
    assert_eq!(url.get(&stored.id).await.unwrap(), blob(9, 10));

    let memory = BlobStore::open("memory://").unwrap();
    assert!(memory.put(blob(9, 10)).await.unwrap().created);

    assert!(matches!(BlobStore::open("ftp://host/x"), Err(Error::Invalid(_))));
    assert!(matches!(
        BlobStore::open_with_options("memory://", [("region", "x")]),
        Err(Error::Invalid(_))
    ));
    assert!(matches!(
        BlobStore::open_with_options("s3://bucket", [("no_such_option", "x")]),
        Err(Error::Invalid(_))
    ));
}

#[test]
fn blob_ids_are_lowercase_sha256_hex() {
    let id = BlobId::of(b"abc");
    assert_eq!(id.as_str(), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    assert_eq!(id.as_str().parse::<BlobId>().unwrap(), id);
    assert!("BA7816BF".parse::<BlobId>().is_err());
    assert!(id.as_str().to_uppercase().parse::<BlobId>().is_err());
    let json = serde_json::to_string(&id).unwrap();
    assert_eq!(serde_json::from_str::<BlobId>(&json).unwrap(), id);
    assert!(serde_json::from_str::<BlobId>("\"zz\"").is_err());
}
