-- The service's record: runs, their finished episodes, periodic training metrics and
-- checkpoints. Times are unix-epoch milliseconds; JSON columns hold serde_json text.
-- Applied migrations are never edited, only added to.

CREATE TABLE runs (
    id                 INTEGER PRIMARY KEY,
    name               TEXT    NOT NULL UNIQUE CHECK (length(name) > 0),
    algorithm          TEXT    NOT NULL,
    env_spec           TEXT    NOT NULL CHECK (json_valid(env_spec)),
    config             TEXT    NOT NULL CHECK (json_valid(config)),
    seed               INTEGER NOT NULL,
    status             TEXT    NOT NULL DEFAULT 'running'
                       CHECK (status IN ('running', 'paused', 'stopped', 'failed')),
    created_ms         INTEGER NOT NULL,
    updated_ms         INTEGER NOT NULL,
    env_steps          INTEGER NOT NULL DEFAULT 0 CHECK (env_steps >= 0),
    updates            INTEGER NOT NULL DEFAULT 0 CHECK (updates >= 0),
    episodes           INTEGER NOT NULL DEFAULT 0 CHECK (episodes >= 0),
    eval_episodes      INTEGER NOT NULL DEFAULT 0 CHECK (eval_episodes >= 0),
    last_checkpoint_ms INTEGER
);

CREATE TABLE episodes (
    id         INTEGER PRIMARY KEY,
    run_id     INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    worker_id  TEXT    NOT NULL,
    episode_id TEXT    NOT NULL,
    eval       INTEGER NOT NULL CHECK (eval IN (0, 1)),
    reward     REAL    NOT NULL,
    costs      TEXT    NOT NULL CHECK (json_valid(costs)),
    length     INTEGER NOT NULL CHECK (length >= 0),
    violated   INTEGER NOT NULL CHECK (violated IN (0, 1)),
    env_step   INTEGER NOT NULL CHECK (env_step >= 0),
    ended_ms   INTEGER NOT NULL,
    -- A worker that re-sends an episode after a crash must not count it twice.
    UNIQUE (run_id, worker_id, episode_id, eval)
);

-- Recent-episode queries (history, last-N summaries) filter on run and eval and read newest first.
CREATE INDEX episodes_run_eval ON episodes (run_id, eval, id);

CREATE TABLE metrics (
    id          INTEGER PRIMARY KEY,
    run_id      INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    update_step INTEGER NOT NULL,
    env_step    INTEGER NOT NULL,
    ts_ms       INTEGER NOT NULL,
    "values"    TEXT    NOT NULL CHECK (json_valid("values"))
);

CREATE INDEX metrics_run_update ON metrics (run_id, update_step);

CREATE TABLE checkpoints (
    id          INTEGER PRIMARY KEY,
    run_id      INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    update_step INTEGER NOT NULL,
    env_step    INTEGER NOT NULL,
    created_ms  INTEGER NOT NULL,
    learner     BLOB    NOT NULL,
    -- The replay buffer is a file beside the database; the row only names it.
    replay_path TEXT,
    bytes       INTEGER NOT NULL
);

CREATE INDEX checkpoints_run ON checkpoints (run_id, id);
