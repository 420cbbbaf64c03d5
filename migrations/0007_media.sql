-- Episode videos: an MP4 file per uploaded evaluation episode, kept beside the database; the
-- row names it (`path`, relative to the data directory) and says what episode it shows. A
-- worker that re-sends a video must not store it twice: the key below is unique.
CREATE TABLE media (
    id             INTEGER PRIMARY KEY,
    run_id         INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    worker_id      TEXT    NOT NULL CHECK (length(worker_id) > 0),
    -- The run's environment step count when the evaluation round started.
    round_env_step INTEGER NOT NULL CHECK (round_env_step >= 0),
    -- The policy version the episode's actions came from.
    model_version  INTEGER NOT NULL CHECK (model_version >= 0),
    -- The episode's index in its round.
    episode        INTEGER NOT NULL CHECK (episode >= 0),
    content_type   TEXT    NOT NULL CHECK (length(content_type) > 0),
    steps          INTEGER NOT NULL CHECK (steps >= 0),
    -- The episode's reward return and (first component's) cost return.
    reward         REAL    NOT NULL,
    cost           REAL    NOT NULL,
    path           TEXT    NOT NULL CHECK (length(path) > 0),
    bytes          INTEGER NOT NULL CHECK (bytes >= 0),
    created_ms     INTEGER NOT NULL
);

CREATE UNIQUE INDEX media_key ON media (run_id, worker_id, round_env_step, episode);

-- A run's videos are listed and pruned by round.
CREATE INDEX media_run_round ON media (run_id, round_env_step);
