-- Areas (issue 35): a project's area, its request (CRS, boundary, calibration plots, params)
-- and the plot its airborne or UAV tiles are uploaded to and run as (tiles as sub-jobs).
CREATE TABLE areas (
    id         TEXT PRIMARY KEY,
    name       TEXT NOT NULL,
    crs        TEXT NOT NULL,
    plot_id    TEXT NOT NULL UNIQUE REFERENCES plots (id),
    request    TEXT NOT NULL,
    created_by TEXT,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX areas_created ON areas (created_at);
-- The jobs that run an area: the calibration plots as read when the job was queued (their
-- outlines, carbon and trees), so the run's model is fitted on what was chosen then. Written
-- before the job row, in the same transaction.
CREATE TABLE area_jobs (
    job_id      TEXT PRIMARY KEY,
    area_id     TEXT NOT NULL REFERENCES areas (id),
    calibration TEXT NOT NULL
);
-- An area run's figures: the total and its interval, the model and its diagnostics (JSON),
-- the predicted cells (the maps are drawn from them) and each crown's AGB.
CREATE TABLE area_results (
    job_id     TEXT PRIMARY KEY REFERENCES runs (job_id),
    area_id    TEXT NOT NULL REFERENCES areas (id),
    carbon_mg  DOUBLE PRECISION,
    result     TEXT NOT NULL,
    cells      TEXT NOT NULL,
    crown_agb  TEXT NOT NULL
);
CREATE INDEX area_results_area ON area_results (area_id);
