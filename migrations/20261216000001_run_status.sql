-- A run says whether its plot could be measured; carbon_mg_ha is NULL unless status = 'ok'.
ALTER TABLE runs ADD COLUMN status TEXT NOT NULL DEFAULT 'ok';
ALTER TABLE runs ADD COLUMN reason TEXT;
