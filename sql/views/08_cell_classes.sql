-- cell_classes: the "what is there" layer (migration 011), one row per 0.5 m cell that a traversal with class
-- probabilities observed. observed = class_traversals; p_divider / p_crossing / p_boundary = the class sums over
-- it (the mean over traversals of each traversal's mean probability, changedet.evidence.traversal); *_mass = the
-- sums themselves: many weak traversals make a strong cell (5 at 0.6: mass 3.0), one strong one stays one
-- (observed 1). cls / class_name: the class of the largest mean, ties to the first in MapTR order
-- (0 divider, 1 ped_crossing, 2 boundary), or NULL / 'background' when no class reaches 0.25: a 0.3 m line
-- crossing a 0.5 m cell covers ~0.6 of its BEV samples, a corner ~0.25, so a cell on a line the network is sure of
-- reads ~0.25-0.6 (the floor of EvidenceConfig.occupied_min_mass; changedet.patches.review_classes draws the same).
-- x, y: the cell centre in region metres (tile ids pack tx * 2^32 + (ty + 2^31), cells row * 100 + column,
-- 100 cells of 0.5 m to a 50 m tile: mapstore/tiles.py; tests/test_cell_classes.py checks them).
CREATE OR REPLACE VIEW cell_classes AS
WITH c AS (
    SELECT region, tile_id, cell, traversals, class_traversals AS observed, last_seen,
           sum_div AS div_mass, sum_xw AS xw_mass, sum_bnd AS bnd_mass,
           sum_div / class_traversals AS p_divider, sum_xw / class_traversals AS p_crossing,
           sum_bnd / class_traversals AS p_boundary,
           ((tile_id % 4294967296) + 4294967296) % 4294967296 AS low_word
    FROM cell_evidence
    WHERE class_traversals > 0
), m AS (
    SELECT c.*, greatest(p_divider, p_crossing, p_boundary) AS p_max,
           CASE WHEN greatest(p_divider, p_crossing, p_boundary) < 0.25 THEN NULL
                WHEN p_divider >= p_crossing AND p_divider >= p_boundary THEN 0
                WHEN p_crossing >= p_boundary THEN 1 ELSE 2 END AS cls
    FROM c
)
SELECT region, tile_id, cell,
       (CAST((tile_id - low_word) // 4294967296 * 100 + cell % 100 AS DOUBLE) + 0.5) * 0.5 AS x,
       (CAST((low_word - 2147483648) * 100 + cell // 100 AS DOUBLE) + 0.5) * 0.5 AS y,
       observed, traversals, p_divider, p_crossing, p_boundary, p_max, cls,
       CASE cls WHEN 0 THEN 'divider' WHEN 1 THEN 'ped_crossing' WHEN 2 THEN 'boundary' ELSE 'background' END
           AS class_name,
       div_mass, xw_mass, bnd_mass, last_seen
FROM m;
