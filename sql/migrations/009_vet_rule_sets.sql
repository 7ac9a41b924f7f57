-- 009_vet_rule_sets: a region's vet rule set (changedet.patches.vet_rules; `changedet vet-rules set`). One row per
-- region that has its own; a region without a row is vetted by the rule set shipped with the package. The rules are
-- the file's content as validated (JSON), the digest names them in patch provenance (`name@digest`).
CREATE TABLE IF NOT EXISTS vet_rule_sets (
    region VARCHAR   PRIMARY KEY,
    name   VARCHAR   NOT NULL,
    source VARCHAR   NOT NULL,  -- the file it was read from
    rules  JSON      NOT NULL,
    digest VARCHAR   NOT NULL,
    set_at TIMESTAMP NOT NULL DEFAULT current_timestamp
);
