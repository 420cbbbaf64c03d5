-- A shield's interventions per episode (FilterAction chose the executed actions): steps that
-- went through it, how many of them it changed, and the summed L2 distance it moved them.
-- All zero for episodes without a shield, including every episode recorded before this.

ALTER TABLE episodes ADD COLUMN shield_steps INTEGER NOT NULL DEFAULT 0 CHECK (shield_steps >= 0);
ALTER TABLE episodes ADD COLUMN shield_modified INTEGER NOT NULL DEFAULT 0
    CHECK (shield_modified >= 0 AND shield_modified <= shield_steps);
ALTER TABLE episodes ADD COLUMN shield_distance REAL NOT NULL DEFAULT 0 CHECK (shield_distance >= 0);
