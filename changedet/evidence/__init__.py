"""Evidence: one traversal's frames -> cells and vectors in the region's global tile grid, and their
ingestion into the tile store."""
