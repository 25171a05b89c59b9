-- Token lifecycle, an audit trail, job heartbeats, and resumable (tus) uploads.
ALTER TABLE tokens ADD COLUMN expires_at TEXT;
ALTER TABLE tokens ADD COLUMN revoked_at TEXT;
ALTER TABLE tokens ADD COLUMN last_used_at TEXT;

-- Who did what: every accepted write names the token that made it.
CREATE TABLE audit (
    id       INTEGER PRIMARY KEY AUTOINCREMENT,
    at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    token_id TEXT,
    action   TEXT NOT NULL,
    target   TEXT NOT NULL,
    detail   TEXT
);
CREATE INDEX audit_at ON audit (at);

-- A running job's worker touches this while it lives; a stale one has lost its worker.
ALTER TABLE jobs ADD COLUMN heartbeat_at TEXT;
ALTER TABLE jobs ADD COLUMN submitted_by TEXT;

-- Unfinished resumable uploads (tus 1.0.0). `received` only counts bytes on disk and synced.
CREATE TABLE uploads (
    id          TEXT PRIMARY KEY,
    plot_id     TEXT NOT NULL REFERENCES plots (id),
    length      INTEGER NOT NULL,
    received    INTEGER NOT NULL DEFAULT 0,
    path        TEXT NOT NULL,
    filename    TEXT,
    token_id    TEXT,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    expires_at  TEXT NOT NULL,
    scan_id     TEXT
);
CREATE INDEX uploads_expires ON uploads (expires_at);
