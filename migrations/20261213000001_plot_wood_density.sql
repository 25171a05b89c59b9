-- A plot's own wood density table (GWDD-style CSV), used instead of the server's.
CREATE TABLE plot_wood_density (
    plot_id     TEXT PRIMARY KEY REFERENCES plots (id),
    csv         TEXT NOT NULL,
    sha256      TEXT NOT NULL,
    taxa        INTEGER NOT NULL,
    uploaded_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
