-- Drop a region's vet rule set: the shipped one applies again (changedet.patches.vet_rules.reset_region_rule_set).
-- Parameter: region.
DELETE FROM vet_rule_sets WHERE region = ?
