-- The sensor a resumable upload's scan is (issue 33: `?sensor=` or tus metadata `sensor`),
-- stored with the upload until it completes and becomes the scan's info_json.sensor.
ALTER TABLE uploads ADD COLUMN sensor TEXT;
