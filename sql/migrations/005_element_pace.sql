-- 005_element_pace: per (tile, prior element, log) what PACE said on the element's own cells (changedet.evidence
-- .vectors): err_m / rel_m, the erroneous / reliable mass on the element's well-seen length farther than
-- EvidenceConfig.own_margin_m from any other prior element (metres x mean probability), and the element's class,
-- so a decision can read a crossing's share without the elements table. changedet.decide votes a traversal
-- "changed" when a crossing's err_m / (err_m + rel_m) reaches DecisionConfig.elem_vote_share: a deleted crossing
-- is a small part of its tile's occupied mass and most of its own.
-- Rows written before this migration hold cls NULL and 0: no element evidence, which votes nothing.
ALTER TABLE element_traversals ADD COLUMN cls TINYINT;
ALTER TABLE element_traversals ADD COLUMN err_m DOUBLE DEFAULT 0;
ALTER TABLE element_traversals ADD COLUMN rel_m DOUBLE DEFAULT 0;
