-- Cylinder models (QSM) of each tree of a run, as the JSON array of cylinders.
CREATE TABLE qsm (
    job_id         TEXT NOT NULL REFERENCES runs (job_id),
    tree_id        INTEGER NOT NULL,
    cylinders      INTEGER NOT NULL,
    cylinders_json TEXT NOT NULL,
    PRIMARY KEY (job_id, tree_id)
);
