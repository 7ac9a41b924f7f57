-- Store (or replace) a region's vet rule set (changedet.patches.vet_rules.set_region_rule_set).
-- Parameters: region, name, source, rules (JSON), digest.
INSERT INTO vet_rule_sets (region, name, source, rules, digest) VALUES (?, ?, ?, ?, ?)
ON CONFLICT (region) DO UPDATE SET name = excluded.name, source = excluded.source, rules = excluded.rules,
    digest = excluded.digest, set_at = now()
