-- Per (tile, log) of a region: the highest erroneous share PACE gave the own cells of one prior element of the
-- classes $classes whose own mass (err_m + rel_m) is at least $min_m (changedet.decide, element votes;
-- sql/migrations/005_element_pace.sql).
SELECT tile_id, log_id, max(err_m / (err_m + rel_m)) AS elem_share
FROM element_traversals
WHERE region = $region AND list_contains($classes, cls) AND err_m + rel_m >= $min_m AND err_m + rel_m > 0
GROUP BY tile_id, log_id;
