-- Catalogue schema for SQLite. Kept column-for-column identical to
-- migrations/postgres/0001_catalogue.sql so that one set of queries runs on both.
-- Timestamps are Unix epoch milliseconds; ids are UUID v7 text; JSON is stored as text.

-- Every blob the catalogue knows about. A row is written (pinned) before the blob is put,
-- so garbage collection can see blobs that a registration is about to reference.
CREATE TABLE blobs (
    id           TEXT    PRIMARY KEY,               -- SHA-256, lowercase hex
    bytes        BIGINT  NOT NULL,
    state        TEXT    NOT NULL CHECK (state IN ('live', 'deleting')),
    incarnation  TEXT    NOT NULL,                  -- new for each row, so a pin names its row
    pinned_until BIGINT  NOT NULL,                  -- GC keeps the blob at least until then
    claimed_at   BIGINT,                            -- when a collector marked it deleting
    created_at   BIGINT  NOT NULL
);

CREATE TABLE base_models (
    id            TEXT    PRIMARY KEY,
    name          TEXT    NOT NULL UNIQUE,
    blob_id       TEXT    NOT NULL REFERENCES blobs (id),
    config        TEXT    NOT NULL,                 -- architecture config, JSON
    scores        TEXT    NOT NULL,                 -- per-layer sharing scores, JSON
    shared_params BIGINT  NOT NULL,
    bytes         BIGINT  NOT NULL,
    created_at    BIGINT  NOT NULL
);

CREATE TABLE scenes (
    id              TEXT    PRIMARY KEY,
    name            TEXT    NOT NULL UNIQUE,
    base_model_id   TEXT    NOT NULL REFERENCES base_models (id),
    current_version BIGINT  NOT NULL,
    latest_version  BIGINT  NOT NULL,               -- never reused, even after a version is removed
    status          TEXT    NOT NULL CHECK (status IN ('ready', 'retraining')),
    created_at      BIGINT  NOT NULL,
    updated_at      BIGINT  NOT NULL
);

CREATE TABLE scene_versions (
    scene_id   TEXT    NOT NULL REFERENCES scenes (id) ON DELETE CASCADE,
    version    BIGINT  NOT NULL,
    blob_id    TEXT    NOT NULL REFERENCES blobs (id),
    params     BIGINT  NOT NULL,
    bytes      BIGINT  NOT NULL,
    created_at BIGINT  NOT NULL,
    PRIMARY KEY (scene_id, version)
);
CREATE INDEX scene_versions_blob ON scene_versions (blob_id);

CREATE TABLE evaluations (
    scene_id             TEXT    NOT NULL,
    version              BIGINT  NOT NULL,
    median_translation_m DOUBLE PRECISION NOT NULL,
    median_rotation_deg  DOUBLE PRECISION NOT NULL,
    within_5cm_5deg      DOUBLE PRECISION NOT NULL,  -- share of frames, 0..1
    frames               BIGINT  NOT NULL,
    extra                TEXT    NOT NULL,           -- JSON
    created_at           BIGINT  NOT NULL,
    PRIMARY KEY (scene_id, version),
    FOREIGN KEY (scene_id, version) REFERENCES scene_versions (scene_id, version) ON DELETE CASCADE
);

CREATE TABLE jobs (
    id           TEXT    PRIMARY KEY,
    kind         TEXT    NOT NULL,
    payload      TEXT    NOT NULL,                  -- JSON
    state        TEXT    NOT NULL
                 CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    progress     TEXT,                              -- JSON
    result       TEXT,                              -- JSON
    error        TEXT,
    attempts     BIGINT  NOT NULL,
    max_attempts BIGINT  NOT NULL,
    worker_id    TEXT,
    heartbeat_at BIGINT,
    created_at   BIGINT  NOT NULL,
    started_at   BIGINT,
    finished_at  BIGINT,
    updated_at   BIGINT  NOT NULL
);
CREATE INDEX jobs_state_created ON jobs (state, created_at);

-- One row per storage event; cumulative columns are the totals after the event.
CREATE TABLE storage_ledger (
    seq                 INTEGER PRIMARY KEY AUTOINCREMENT,
    event               TEXT    NOT NULL CHECK (event IN
                        ('shared_blob_added', 'shared_blob_removed',
                         'scene_version_added', 'scene_version_removed')),
    base_model_id       TEXT,
    scene_id            TEXT,
    scene_name          TEXT,
    version             BIGINT,
    blob_id             TEXT    NOT NULL,
    bytes               BIGINT  NOT NULL,           -- size of the blob the event is about
    stored_delta        BIGINT  NOT NULL,           -- 0 when the blob was already stored
    stored_bytes        BIGINT  NOT NULL,           -- cumulative, each distinct blob once
    separate_bytes      BIGINT  NOT NULL,           -- cumulative, one full model per scene version
    created_at          BIGINT  NOT NULL
);

-- Single row of running totals: updating it serializes ledger writers on PostgreSQL.
CREATE TABLE storage_totals (
    id             BIGINT PRIMARY KEY CHECK (id = 1),
    stored_bytes   BIGINT NOT NULL,
    separate_bytes BIGINT NOT NULL
);
INSERT INTO storage_totals (id, stored_bytes, separate_bytes) VALUES (1, 0, 0);
