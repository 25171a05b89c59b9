-- What a run's report draws beyond the stored tables: cross-sections, rasters as PNG, the
-- plot outline and the input scans' hashes (io::report::Figures as JSON).
CREATE TABLE figures (
    job_id TEXT PRIMARY KEY REFERENCES runs (job_id),
    json   TEXT NOT NULL
);
