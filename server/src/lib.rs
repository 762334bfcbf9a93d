//! The localization service: HTTP API, job runner and dashboards. The `ofvl` binary
//! (`src/main.rs`) is its command line; end-to-end tests drive this library in-process.

pub mod archive;
pub mod http;
pub mod import;
pub mod jobs;
pub mod models;
