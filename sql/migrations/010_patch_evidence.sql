-- 010_patch_evidence: the evidence an applied patch was built from (changedet.patches.kept_evidence). Applying a
-- patch resets its tiles' evidence (changedet.decide.reset_tiles: the cells and observations describe the map before
-- the patch); what those tiles held is copied here first, once per patch, so the review of an applied patch still
-- shows its heat map and its drives (issue 29). Later nights' evidence on the patched map is not mixed in.
CREATE TABLE IF NOT EXISTS patch_cell_evidence (
    patch_id   VARCHAR NOT NULL,
    region     VARCHAR NOT NULL,
    tile_id    BIGINT  NOT NULL,
    cell       INTEGER NOT NULL CHECK (cell >= 0 AND cell < 10000),
    traversals INTEGER NOT NULL,
    sum_err    DOUBLE  NOT NULL,
    PRIMARY KEY (patch_id, tile_id, cell)
);

CREATE TABLE IF NOT EXISTS patch_observations (
    patch_id VARCHAR NOT NULL,
    region   VARCHAR NOT NULL,
    obs_id   VARCHAR NOT NULL,
    log_id   VARCHAR NOT NULL,
    cls      TINYINT NOT NULL CHECK (cls IN (0, 1, 2)),
    wkb      BLOB    NOT NULL,
    xmin     DOUBLE  NOT NULL,
    ymin     DOUBLE  NOT NULL,
    xmax     DOUBLE  NOT NULL,
    ymax     DOUBLE  NOT NULL,
    score    DOUBLE,
    tile_id  BIGINT,
    PRIMARY KEY (patch_id, obs_id)
);
