//! Test harness: fresh, isolated backends for every test.
//!
//! Catalogue tests run one body over SQLite (a temporary file) and PostgreSQL (a fresh schema
//! in the server at `OFVL_TEST_POSTGRES_URL`); blob tests run one body over a temporary folder
//! and the S3-compatible server at `OFVL_TEST_S3_ENDPOINT` (a fresh bucket; start it with
//! `.ci/s3-server.sh`). An unreachable server fails the test: nothing is skipped silently.

use std::future::Future;
use std::sync::Arc;

use object_store::ObjectStore;
use object_store::aws::AmazonS3Builder;
use object_store::local::LocalFileSystem;
use ofvl_registry::{BlobStore, Catalogue, Evaluation, Registry};
use sqlx::Connection;
use tempfile::TempDir;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

pub fn postgres_url() -> String {
    std::env::var("OFVL_TEST_POSTGRES_URL")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into())
}

pub fn s3_endpoint() -> String {
    std::env::var("OFVL_TEST_S3_ENDPOINT").unwrap_or_else(|_| "http://127.0.0.1:9000".into())
}

/// A catalogue backend under test.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Db {
    Sqlite,
    Postgres,
}

/// A registry over a fresh catalogue and a fresh local blob folder; dropped with the test.
pub struct Env {
    pub registry: Registry,
    pub blob_dir: std::path::PathBuf,
    url: String,
    schema: Option<String>,
    _dir: TempDir,
}

impl Env {
    pub async fn new(db: Db) -> Self {
        sqlx::any::install_default_drivers();
        let dir = tempfile::tempdir().unwrap();
        let (url, schema) = match db {
            Db::Sqlite => (format!("sqlite://{}", dir.path().join("catalogue.db").display()), None),
            Db::Postgres => {
                let schema = format!("t_{}", uuid::Uuid::now_v7().simple());
                let base = postgres_url();
                let mut conn = sqlx::AnyConnection::connect(&base).await.unwrap_or_else(|e| {
                    panic!(
                        "PostgreSQL is not reachable at {base} ({e}); start it with \
                         `pg_ctlcluster --skip-systemctl-redirect $(ls /etc/postgresql) main \
                         start` or set OFVL_TEST_POSTGRES_URL"
                    )
                });
                sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
                    .execute(&mut conn)
                    .await
                    .unwrap();
                conn.close().await.unwrap();
                let sep = if base.contains('?') { '&' } else { '?' };
                (format!("{base}{sep}options=-c%20search_path%3D{schema}"), Some(schema))
            }
        };
        let blob_dir = dir.path().join("blobs");
        let registry = Registry::new(
            Catalogue::connect(&url).await.unwrap(),
            BlobStore::open(blob_dir.to_str().unwrap()).unwrap(),
        );
        Self { registry, blob_dir, url, schema, _dir: dir }
    }

    /// A second, independent connection pool on the same catalogue (another process).
    pub async fn reconnect(&self) -> Catalogue {
        Catalogue::connect(&self.url).await.unwrap()
    }

    pub fn catalogue(&self) -> &Catalogue {
        self.registry.catalogue()
    }

    /// Drops the PostgreSQL schema; the SQLite file goes with the temporary folder.
    pub async fn finish(self) {
        self.registry.catalogue().close().await;
        if let Some(schema) = &self.schema {
            let mut conn = sqlx::AnyConnection::connect(&postgres_url()).await.unwrap();
            sqlx::raw_sql(sqlx::AssertSqlSafe(format!("DROP SCHEMA {schema} CASCADE")))
                .execute(&mut conn)
                .await
                .unwrap();
        }
    }
}

/// Runs `body` on a fresh catalogue of each backend, as `sqlite` and `postgres` tests.
#[macro_export]
macro_rules! catalogue_test {
    ($name:ident, $body:expr) => {
        mod $name {
            use super::*;

            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn sqlite() {
                $crate::common::run_catalogue($crate::common::Db::Sqlite, $body).await;
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn postgres() {
                $crate::common::run_catalogue($crate::common::Db::Postgres, $body).await;
            }
        }
    };
}

pub async fn run_catalogue<F, Fut>(db: Db, body: F)
where
    F: FnOnce(Arc<Env>) -> Fut,
    Fut: Future<Output = ()>,
{
    let env = Arc::new(Env::new(db).await);
    body(env.clone()).await;
    Arc::into_inner(env).expect("the test body keeps no Env handle").finish().await;
}

/// A blob backend under test.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Store {
    Local,
    S3,
}

/// A fresh blob store, and the raw object store beneath it (to tamper with).
pub struct BlobEnv {
    pub blobs: BlobStore,
    pub raw: Arc<dyn ObjectStore>,
    pub kind: Store,
    pub dir: TempDir,
}

impl BlobEnv {
    pub async fn new(kind: Store) -> Self {
        let dir = tempfile::tempdir().unwrap();
        match kind {
            Store::Local => {
                let path = dir.path().join("blobs");
                let blobs = BlobStore::open(&format!("file://{}", path.display())).unwrap();
                let raw = Arc::new(LocalFileSystem::new_with_prefix(&path).unwrap());
                Self { blobs, raw, kind, dir }
            }
            Store::S3 => {
                let endpoint = s3_endpoint();
                let bucket = format!("ofvl-{}", uuid::Uuid::now_v7().simple());
                create_bucket(&endpoint, &bucket).await;
                let options = [
                    ("endpoint", endpoint.as_str()),
                    ("allow_http", "true"),
                    ("region", "us-east-1"),
                    ("access_key_id", "test"),
                    ("secret_access_key", "test"),
                ];
                let blobs = BlobStore::open_with_options(&format!("s3://{bucket}/models"), options)
                    .unwrap();
                let mut builder = AmazonS3Builder::new().with_bucket_name(&bucket);
                for (key, value) in options {
                    builder = builder.with_config(key.parse().unwrap(), value);
                }
                Self { blobs, raw: Arc::new(builder.build().unwrap()), kind, dir }
            }
        }
    }

    /// The blob's path in the raw store.
    pub fn raw_location(&self, id: &ofvl_registry::BlobId) -> object_store::path::Path {
        self.blobs.location(id)
    }
}

/// Creates a bucket with a plain HTTP PUT (the test server takes unsigned requests).
async fn create_bucket(endpoint: &str, bucket: &str) {
    let authority = endpoint.trim_start_matches("http://").trim_end_matches('/');
    let mut stream = tokio::net::TcpStream::connect(authority).await.unwrap_or_else(|e| {
        panic!("S3 server is not reachable at {endpoint} ({e}): run `.ci/s3-server.sh` first")
    });
    let request = format!(
        "PUT /{bucket} HTTP/1.1\r\nHost: {authority}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    );
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).await.unwrap();
    assert!(response.starts_with("HTTP/1.1 200"), "creating bucket {bucket} failed: {response}");
}

/// Runs `body` on each blob backend, as `local` and `s3` tests.
#[macro_export]
macro_rules! blob_test {
    ($name:ident, $body:expr) => {
        mod $name {
            use super::*;

            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn local() {
                ($body)($crate::common::BlobEnv::new($crate::common::Store::Local).await).await;
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn s3() {
                ($body)($crate::common::BlobEnv::new($crate::common::Store::S3).await).await;
            }
        }
    };
}

/// A deterministic fake model blob of `len` bytes, different for each `seed`.
pub fn blob(seed: u64, len: usize) -> bytes::Bytes {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state as u8
        })
        .collect::<Vec<u8>>()
        .into()
}

pub fn evaluation(median_translation_m: f64) -> Evaluation {
    Evaluation {
        median_translation_m,
        median_rotation_deg: 1.5,
        within_5cm_5deg: 0.8,
        frames: 100,
        extra: serde_json::json!({ "note": "test" }),
    }
}
