-- Stem-curve sections carry their support and the stem's taper at their height (issue 12).
ALTER TABLE stem_curves ADD COLUMN n_points INTEGER NOT NULL DEFAULT 0;
ALTER TABLE stem_curves ADD COLUMN taper_cm REAL;
ALTER TABLE stem_curves ADD COLUMN flags TEXT NOT NULL DEFAULT '';
