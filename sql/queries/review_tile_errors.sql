-- The review map's evidence choropleth (changedet.patches.review_map): per tile of a list that has cell evidence,
-- its observed cells, how many read erroneous (a traversal's mean P(erroneous) above the floor), the mean
-- P(erroneous), and the tile's decision. Parameters: erroneous floor, region, tile ids (BIGINT list).
SELECT c.tile_id, count(*) AS observed,
       count(*) FILTER (WHERE c.sum_err / c.traversals > $1) AS erroneous,
       avg(c.sum_err / c.traversals) AS err_mean,
       any_value(s.state) AS state, any_value(s.posterior) AS posterior
FROM cell_evidence c
LEFT JOIN tile_state s ON s.region = c.region AND s.tile_id = c.tile_id
WHERE c.region = $2 AND c.traversals > 0 AND list_contains($3::BIGINT[], c.tile_id)
GROUP BY c.tile_id
ORDER BY c.tile_id
