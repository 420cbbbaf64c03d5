-- Why a run failed (a damaged or missing file found at start-up, a transition log that could
-- not be written), so a failed run says so after a restart as well as before it.
ALTER TABLE runs ADD COLUMN error TEXT;

-- Facts about the database as a whole. `data_dir`: the absolute data directory its checkpoint
-- files and transition logs live in (their paths are stored relative to it), recorded by the
-- first server that opens it; a server started with another one is refused.
CREATE TABLE settings (
    key   TEXT PRIMARY KEY NOT NULL,
    value TEXT NOT NULL
);

-- The CRC-32 of the checkpoint's replay file as written, so start-up and `uspc fsck` can tell
-- a damaged file from a whole one. NULL for checkpoints from before it was kept.
ALTER TABLE checkpoints ADD COLUMN replay_crc32 INTEGER;
