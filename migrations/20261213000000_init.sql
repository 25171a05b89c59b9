-- tlscarbon schema: plots, scans, inventories, durable jobs, and versioned results.
CREATE TABLE tokens (
    id         TEXT PRIMARY KEY,
    hash       TEXT NOT NULL UNIQUE,          -- SHA-256 of the bearer token
    role       TEXT NOT NULL CHECK (role IN ('read', 'submit', 'admin')),
    label      TEXT,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE plots (
    id           TEXT PRIMARY KEY,
    name         TEXT NOT NULL,
    crs          TEXT NOT NULL,
    sensor       TEXT NOT NULL,
    kind         TEXT NOT NULL,
    forest_type  TEXT,
    area_ha      REAL,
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
    bytes       INTEGER NOT NULL,
    point_count INTEGER NOT NULL,
    info_json   TEXT NOT NULL,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    UNIQUE (plot_id, sha256)
);

CREATE TABLE inventories (
    plot_id     TEXT PRIMARY KEY REFERENCES plots (id),
    csv         TEXT NOT NULL,
    trees       INTEGER NOT NULL,
    uploaded_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    plot_id          TEXT NOT NULL REFERENCES plots (id),
    state            TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    overrides_json   TEXT,
    stage            TEXT,
    progress         REAL NOT NULL DEFAULT 0,
    error            TEXT,
    attempts         INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    created_at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    started_at       TEXT,
    finished_at      TEXT
);
CREATE INDEX jobs_state ON jobs (state, created_at);
CREATE INDEX jobs_plot ON jobs (plot_id, created_at);

-- One row per finished run; earlier runs of a plot stay queryable.
CREATE TABLE runs (
    job_id        TEXT PRIMARY KEY REFERENCES jobs (id),
    plot_id       TEXT NOT NULL REFERENCES plots (id),
    version       TEXT NOT NULL,
    params_sha256 TEXT NOT NULL,
    summary_json  TEXT NOT NULL,
    trees         INTEGER NOT NULL,
    carbon_mg_ha  REAL,
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX runs_plot ON runs (plot_id, created_at);

CREATE TABLE trees (
    job_id    TEXT NOT NULL REFERENCES runs (job_id),
    tree_id   INTEGER NOT NULL,
    x         REAL NOT NULL,
    y         REAL NOT NULL,
    dbh_cm    REAL,
    height_m  REAL,
    carbon_kg REAL,
    flags     TEXT NOT NULL,
    row_json  TEXT NOT NULL,
    PRIMARY KEY (job_id, tree_id)
);

CREATE TABLE stem_curves (
    job_id      TEXT NOT NULL REFERENCES runs (job_id),
    tree_id     INTEGER NOT NULL,
    height_m    REAL NOT NULL,
    diameter_cm REAL NOT NULL,
    fit_rmse_cm REAL NOT NULL,
    arc_deg     REAL NOT NULL,
    PRIMARY KEY (job_id, tree_id, height_m)
);

CREATE TABLE stages (
    job_id       TEXT NOT NULL REFERENCES jobs (id),
    name         TEXT NOT NULL,
    seconds      REAL NOT NULL,
    points_in    INTEGER NOT NULL,
    points_out   INTEGER NOT NULL,
    metrics_json TEXT NOT NULL,
    PRIMARY KEY (job_id, name)
);
