-- Experiments: a named grid of runs (envs x algorithms x variants x seeds) that
-- `uspc experiment` runs and `uspc report` summarises. Each grid cell links one run.

CREATE TABLE experiments (
    id         INTEGER PRIMARY KEY,
    name       TEXT    NOT NULL UNIQUE CHECK (length(name) > 0),
    -- The experiment file as JSON, as last run.
    spec       TEXT    NOT NULL CHECK (json_valid(spec)),
    created_ms INTEGER NOT NULL,
    updated_ms INTEGER NOT NULL
);

CREATE TABLE experiment_runs (
    experiment_id INTEGER NOT NULL REFERENCES experiments (id) ON DELETE CASCADE,
    run_id        INTEGER NOT NULL UNIQUE REFERENCES runs (id) ON DELETE CASCADE,
    env           TEXT    NOT NULL,
    algorithm     TEXT    NOT NULL,
    -- The override set's name; '' for the base settings.
    variant       TEXT    NOT NULL,
    seed          INTEGER NOT NULL,
    PRIMARY KEY (experiment_id, env, algorithm, variant, seed)
);
