-- The crowns a run delineated from above (issue 35): the run's crown list as one JSON array
-- (pipeline::crowns::Crown), with its length; no row for a run without crowns.
CREATE TABLE crowns (
    job_id TEXT PRIMARY KEY REFERENCES runs (job_id),
    count  INTEGER NOT NULL,
    json   TEXT NOT NULL
);
