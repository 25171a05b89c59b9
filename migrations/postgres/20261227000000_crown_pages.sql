-- A run's crowns in pages of up to 1 000 (id order; `first_crown` is the index of a page's
-- first crown), so a page of an area's hundreds of thousands of crowns is read without the
-- rest. A run stored before keeps its crowns as one page.
CREATE TABLE crown_pages (
    job_id      TEXT NOT NULL REFERENCES runs (job_id),
    first_crown BIGINT NOT NULL,
    count       BIGINT NOT NULL,
    json        TEXT NOT NULL,
    PRIMARY KEY (job_id, first_crown)
);
INSERT INTO crown_pages (job_id, first_crown, count, json)
    SELECT job_id, 0, count, json FROM crowns;
DROP TABLE crowns;
