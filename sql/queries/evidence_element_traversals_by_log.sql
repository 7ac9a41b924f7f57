-- Per drive log, how much of one prior element it saw well and found no vector for, inside a group of tiles
-- (changedet.patches.element_unseen; element_traversals, migration 004).
SELECT log_id, sum(seen_m) AS seen_m, sum(missing_m) AS missing_m
FROM element_traversals
WHERE region = $region AND element_id = $element AND list_contains($tiles, tile_id)
GROUP BY log_id
ORDER BY log_id;
