-- Campaigns (issue 32): a permanent plot is scanned again; each scan, job and run belongs to
-- one campaign (a label and a date), and one campaign is the plot's reference frame. A plot
-- that existed before becomes one campaign, `default`, holding every scan, job and run it had:
-- nothing is moved or lost.
CREATE TABLE campaigns (
    plot_id        TEXT NOT NULL REFERENCES plots (id),
    label          TEXT NOT NULL,
    date           TEXT,
    reference      INTEGER NOT NULL DEFAULT 0 CHECK (reference IN (0, 1)),
    -- The monuments the crew measured in this campaign, JSON [{"id", "xyz"}], its frame.
    monuments_json TEXT NOT NULL DEFAULT '[]',
    created_at     TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    PRIMARY KEY (plot_id, label)
);
-- One reference campaign per plot.
CREATE UNIQUE INDEX campaigns_reference ON campaigns (plot_id) WHERE reference = 1;

ALTER TABLE scans ADD COLUMN campaign TEXT NOT NULL DEFAULT 'default';
ALTER TABLE jobs ADD COLUMN campaign TEXT NOT NULL DEFAULT 'default';
ALTER TABLE runs ADD COLUMN campaign TEXT NOT NULL DEFAULT 'default';
CREATE INDEX scans_campaign ON scans (plot_id, campaign);
CREATE INDEX runs_campaign ON runs (plot_id, campaign, created_at);

INSERT INTO campaigns (plot_id, label, reference) SELECT id, 'default', 1 FROM plots;
-- A resumable upload knows its campaign from its creation on.
ALTER TABLE uploads ADD COLUMN campaign TEXT NOT NULL DEFAULT 'default';
