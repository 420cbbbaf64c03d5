-- Episode replays: a few episodes of each evaluation round kept with their trajectories (the
-- costliest and the median by cost return; with a shield comparison also the shielded run of
-- the unshielded round's costliest). The trajectory is a JSON file beside the database; the
-- row names it (`path`, relative to the data directory) and says what it holds. A worker that
-- re-sends a replay must not store it twice: the key below is unique.
CREATE TABLE replays (
    id             INTEGER PRIMARY KEY,
    run_id         INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    worker_id      TEXT    NOT NULL CHECK (length(worker_id) > 0),
    -- The run's environment step count when the evaluation round started.
    round_env_step INTEGER NOT NULL CHECK (round_env_step >= 0),
    -- The policy version the round's actions came from.
    model_version  INTEGER NOT NULL CHECK (model_version >= 0),
    -- The episode's index in its round (same index, same environment seed).
    episode        INTEGER NOT NULL CHECK (episode >= 0),
    pick           TEXT    NOT NULL CHECK (pick IN ('costliest', 'median')),
    shielded       INTEGER NOT NULL CHECK (shielded IN (0, 1)),
    steps          INTEGER NOT NULL CHECK (steps >= 0),
    -- The episode's reward return and (first component's) cost return.
    reward         REAL    NOT NULL,
    cost           REAL    NOT NULL,
    path           TEXT    NOT NULL CHECK (length(path) > 0),
    bytes          INTEGER NOT NULL CHECK (bytes >= 0),
    created_ms     INTEGER NOT NULL
);

CREATE UNIQUE INDEX replays_key
    ON replays (run_id, worker_id, round_env_step, episode, pick, shielded);

-- A run's replays are listed and pruned by round.
CREATE INDEX replays_run_round ON replays (run_id, round_env_step);
