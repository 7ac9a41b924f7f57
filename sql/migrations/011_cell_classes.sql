-- 011_cell_classes: the "what is there" layer of the tile store (issue 30): per cell, beside the PACE sums
-- (is the prior right here?), the sums of the per-traversal mean class probabilities (what is painted here:
-- divider, ped_crossing, boundary; background is none of them), `FrameOutputs.class_probs` pooled by
-- changedet.evidence.traversal and summed over traversals and nights as sum_rel / sum_err / sum_empty are.
-- class_traversals counts the traversals that gave class probabilities (a source without them, e.g. the ONNX
-- backends, adds to traversals only), so sum_div / class_traversals is the mean over those. Rows written before
-- this migration hold 0: no class evidence. Reset with the row (evidence_reset_cells), kept with it
-- (patch_cell_evidence, changedet.patches.kept_evidence).
ALTER TABLE cell_evidence ADD COLUMN class_traversals INTEGER DEFAULT 0;
ALTER TABLE cell_evidence ADD COLUMN sum_div DOUBLE DEFAULT 0;
ALTER TABLE cell_evidence ADD COLUMN sum_xw DOUBLE DEFAULT 0;
ALTER TABLE cell_evidence ADD COLUMN sum_bnd DOUBLE DEFAULT 0;
ALTER TABLE patch_cell_evidence ADD COLUMN class_traversals INTEGER DEFAULT 0;
ALTER TABLE patch_cell_evidence ADD COLUMN sum_div DOUBLE DEFAULT 0;
ALTER TABLE patch_cell_evidence ADD COLUMN sum_xw DOUBLE DEFAULT 0;
ALTER TABLE patch_cell_evidence ADD COLUMN sum_bnd DOUBLE DEFAULT 0;
