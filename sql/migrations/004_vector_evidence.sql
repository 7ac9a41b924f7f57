-- 004_vector_evidence: per (tile, traversal) vector evidence beside the PACE masses (changedet.vector_evidence).
-- vec_prior_m: prior length in the cells the traversal saw well; vec_missing_m: the part of it no vector of the
-- traversal's local map came near; vec_new_m: the local map's length no prior element came near (metres).
-- Rows written before this migration hold 0: no vector evidence, which votes nothing (changedet.decide).
ALTER TABLE tile_traversals ADD COLUMN vec_prior_m DOUBLE DEFAULT 0;
ALTER TABLE tile_traversals ADD COLUMN vec_missing_m DOUBLE DEFAULT 0;
ALTER TABLE tile_traversals ADD COLUMN vec_new_m DOUBLE DEFAULT 0;

-- The same per (tile, prior element, traversal): how much of the element the drive saw well and how much of that
-- it found no vector for. `changedet.patches` retires an element several drives looked at and did not see.
-- Cleared with the tile's other evidence when a patch resets the tile (queries/evidence_reset_element_traversals.sql).
CREATE TABLE element_traversals (
    region     VARCHAR NOT NULL,
    tile_id    BIGINT  NOT NULL,
    element_id VARCHAR NOT NULL,
    log_id     VARCHAR NOT NULL,
    seen_m     DOUBLE  NOT NULL,
    missing_m  DOUBLE  NOT NULL,
    PRIMARY KEY (region, tile_id, element_id, log_id)
);
