-- tlscarbon schema for PostgreSQL: the same tables, columns and keys as the SQLite migrations
-- in ../ (up to 20261222100000_job_worker.sql), in PostgreSQL's types. Integers are BIGINT
-- and reals DOUBLE PRECISION (what the store decodes, i64 and f64); timestamps are ISO 8601
-- text in UTC, as in SQLite, written by the `strftime` below, so both backends store, compare
-- and return the same strings.

-- SQLite's strftime for the one format the store uses ('%Y-%m-%dT%H:%M:%fZ', milliseconds,
-- UTC) of 'now' or an ISO time, with an optional modifier such as '-600 seconds'.
CREATE FUNCTION strftime(fmt TEXT, at TEXT, modifier TEXT DEFAULT '0 seconds') RETURNS TEXT
LANGUAGE plpgsql STABLE AS $$
BEGIN
    IF fmt <> '%Y-%m-%dT%H:%M:%fZ' THEN
        RAISE EXCEPTION 'strftime: only the format %%Y-%%m-%%dT%%H:%%M:%%fZ is provided, not %', fmt;
    END IF;
    RETURN to_char(
        ((CASE WHEN at = 'now' THEN clock_timestamp() ELSE at::timestamptz END) + modifier::interval)
            AT TIME ZONE 'UTC',
        'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"');
END
$$;

CREATE TABLE tokens (
    id           TEXT PRIMARY KEY,
    hash         TEXT NOT NULL UNIQUE,
    role         TEXT NOT NULL CHECK (role IN ('read', 'submit', 'admin')),
    label        TEXT,
    created_at   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    expires_at   TEXT,
    revoked_at   TEXT,
    last_used_at TEXT
);

CREATE TABLE plots (
    id           TEXT PRIMARY KEY,
    name         TEXT NOT NULL,
    crs          TEXT NOT NULL,
    sensor       TEXT NOT NULL,
    kind         TEXT NOT NULL,
    forest_type  TEXT,
    area_ha      DOUBLE PRECISION,
    meta_json    TEXT NOT NULL,
    created_at   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX plots_created ON plots (created_at);
CREATE INDEX plots_forest ON plots (forest_type);

CREATE TABLE scans (
    id          TEXT PRIMARY KEY,
    plot_id     TEXT NOT NULL REFERENCES plots (id),
    sha256      TEXT NOT NULL,
    path        TEXT NOT NULL,
    bytes       BIGINT NOT NULL,
    point_count BIGINT NOT NULL,
    info_json   JSONB NOT NULL,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    UNIQUE (plot_id, sha256)
);

CREATE TABLE inventories (
    plot_id     TEXT PRIMARY KEY REFERENCES plots (id),
    csv         TEXT NOT NULL,
    trees       BIGINT NOT NULL,
    uploaded_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE plot_wood_density (
    plot_id     TEXT PRIMARY KEY REFERENCES plots (id),
    csv         TEXT NOT NULL,
    sha256      TEXT NOT NULL,
    taxa        BIGINT NOT NULL,
    uploaded_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    plot_id          TEXT NOT NULL REFERENCES plots (id),
    state            TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    overrides_json   TEXT,
    stage            TEXT,
    progress         DOUBLE PRECISION NOT NULL DEFAULT 0,
    error            TEXT,
    attempts         BIGINT NOT NULL DEFAULT 0,
    cancel_requested BIGINT NOT NULL DEFAULT 0,
    created_at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    started_at       TEXT,
    finished_at      TEXT,
    heartbeat_at     TEXT,
    submitted_by     TEXT,
    worker           TEXT
);
CREATE INDEX jobs_state ON jobs (state, created_at);
CREATE INDEX jobs_plot ON jobs (plot_id, created_at);

CREATE TABLE runs (
    job_id        TEXT PRIMARY KEY REFERENCES jobs (id),
    plot_id       TEXT NOT NULL REFERENCES plots (id),
    version       TEXT NOT NULL,
    params_sha256 TEXT NOT NULL,
    summary_json  TEXT NOT NULL,
    trees         BIGINT NOT NULL,
    carbon_mg_ha  DOUBLE PRECISION,
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    status        TEXT NOT NULL DEFAULT 'ok',
    reason        TEXT
);
CREATE INDEX runs_plot ON runs (plot_id, created_at);

CREATE TABLE trees (
    job_id    TEXT NOT NULL REFERENCES runs (job_id),
    tree_id   BIGINT NOT NULL,
    x         DOUBLE PRECISION NOT NULL,
    y         DOUBLE PRECISION NOT NULL,
    dbh_cm    DOUBLE PRECISION,
    height_m  DOUBLE PRECISION,
    carbon_kg DOUBLE PRECISION,
    flags     TEXT NOT NULL,
    row_json  TEXT NOT NULL,
    PRIMARY KEY (job_id, tree_id)
);

CREATE TABLE stem_curves (
    job_id      TEXT NOT NULL REFERENCES runs (job_id),
    tree_id     BIGINT NOT NULL,
    height_m    DOUBLE PRECISION NOT NULL,
    diameter_cm DOUBLE PRECISION NOT NULL,
    fit_rmse_cm DOUBLE PRECISION NOT NULL,
    arc_deg     DOUBLE PRECISION NOT NULL,
    n_points    BIGINT NOT NULL DEFAULT 0,
    taper_cm    DOUBLE PRECISION,
    flags       TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (job_id, tree_id, height_m)
);

-- `rowid` keeps the stages in the order a run wrote them, as SQLite's implicit rowid does.
CREATE TABLE stages (
    rowid        BIGINT GENERATED ALWAYS AS IDENTITY,
    job_id       TEXT NOT NULL REFERENCES jobs (id),
    name         TEXT NOT NULL,
    seconds      DOUBLE PRECISION NOT NULL,
    points_in    BIGINT NOT NULL,
    points_out   BIGINT NOT NULL,
    metrics_json TEXT NOT NULL,
    PRIMARY KEY (job_id, name)
);

CREATE TABLE qsm (
    job_id         TEXT NOT NULL REFERENCES runs (job_id),
    tree_id        BIGINT NOT NULL,
    cylinders      BIGINT NOT NULL,
    cylinders_json TEXT NOT NULL,
    PRIMARY KEY (job_id, tree_id)
);

CREATE TABLE audit (
    id       BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY,
    at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    token_id TEXT,
    action   TEXT NOT NULL,
    target   TEXT NOT NULL,
    detail   TEXT
);
CREATE INDEX audit_at ON audit (at);

CREATE TABLE uploads (
    id          TEXT PRIMARY KEY,
    plot_id     TEXT NOT NULL REFERENCES plots (id),
    length      BIGINT NOT NULL,
    received    BIGINT NOT NULL DEFAULT 0,
    path        TEXT NOT NULL,
    filename    TEXT,
    token_id    TEXT,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    expires_at  TEXT NOT NULL,
    scan_id     TEXT
);
CREATE INDEX uploads_expires ON uploads (expires_at);

CREATE TABLE figures (
    job_id TEXT PRIMARY KEY REFERENCES runs (job_id),
    json   TEXT NOT NULL
);
