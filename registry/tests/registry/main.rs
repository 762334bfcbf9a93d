//! Integration tests of the registry, over every backend (see `common`).

mod common;

mod blobs;
mod concurrency;
mod jobs;
mod scenes;
