-- What is there (view cell_classes) in the region-frame box [$1, $3] x [$2, $4] (xmin, ymin, xmax, ymax in
-- metres): the cells that at least $5 traversals with class probabilities observed and whose strongest class is
-- not background, strongest first.
-- Parameters: xmin, ymin, xmax, ymax, min_traversals.
SELECT region, tile_id, cell, x, y, class_name, p_max, observed, p_divider, p_crossing, p_boundary,
       div_mass, xw_mass, bnd_mass
FROM cell_classes
WHERE x >= $1 AND y >= $2 AND x <= $3 AND y <= $4 AND observed >= $5 AND cls IS NOT NULL
ORDER BY p_max * observed DESC, region, tile_id, cell;
