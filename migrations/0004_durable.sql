-- The ingest state a checkpoint was taken at (open episodes, each worker's last applied batch,
-- the transition log position) as JSON, so a restart restores it and replays the log after it.
-- NULL for checkpoints from before the transition log, or taken with --durability checkpoint.
ALTER TABLE checkpoints ADD COLUMN ingest TEXT CHECK (ingest IS NULL OR json_valid(ingest));
