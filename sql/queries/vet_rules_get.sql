-- The stored vet rule set of a region (changedet.patches.vet_rules.stored_rule_set). Parameter: region.
SELECT rules, source, name, digest, set_at FROM vet_rule_sets WHERE region = ?
