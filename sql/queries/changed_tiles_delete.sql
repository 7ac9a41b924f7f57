-- First half of rewriting a region's rows of changed_tile_state (changedet.decide.sync_changed_tiles),
-- inside the transaction that wrote tile_state.
DELETE FROM changed_tile_state WHERE region = $region;
