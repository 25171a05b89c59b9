-- The tiles of a big plot's job (issue 18): each a sub-job that any worker claims, leases
-- and runs; the job's own worker merges their parts once every tile is done.
CREATE TABLE job_tiles (
    job_id       TEXT NOT NULL REFERENCES jobs (id),
    tile         BIGINT NOT NULL,
    state        TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed')),
    worker       TEXT,
    attempts     BIGINT NOT NULL DEFAULT 0,
    heartbeat_at TEXT,
    started_at   TEXT,
    finished_at  TEXT,
    -- Where the tile's part (trees, rasters, QC) is stored until the merge.
    part         TEXT,
    points       BIGINT,
    seconds      DOUBLE PRECISION,
    -- Peak resident memory of the tile's worker process (MiB).
    peak_mib     DOUBLE PRECISION,
    error        TEXT,
    PRIMARY KEY (job_id, tile)
);
CREATE INDEX job_tiles_state ON job_tiles (state, job_id);
