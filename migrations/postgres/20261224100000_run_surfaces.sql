-- What a run keeps for a later campaign's change (issue 32): the locations, in the scan
-- store, of its ground and lower stems (stable.laz) and its surface and terrain models
-- (dsm.asc, dtm.asc), JSON {"stable", "dsm", "dtm"}; NULL for runs from before.
ALTER TABLE runs ADD COLUMN surfaces_json TEXT;
