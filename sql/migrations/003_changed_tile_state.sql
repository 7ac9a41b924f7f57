-- 003_changed_tile_state: the tile_state rows of the tiles in state 'changed' or 'patched', with their
-- bounds in the region frame and in WGS84, kept in one small table (issue 9, "Scale").
-- At 1,000,000 decided tiles the changed-tiles query over tile_state + tile_wgs84 took 50-100 ms (a full
-- scan of tile_state filtered on state and a hash join that probes all of tile_wgs84; docs/scaling.md);
-- this table holds ~0.1 % of the tiles, so `changed_tiles` and `tile_overview WHERE state = 'changed'`
-- read it alone (sql/views/01_tile_overview.sql, 02_changed_tiles.sql).
-- DuckDB has no triggers: every writer of tile_state rewrites the region's rows here inside its own
-- transaction (`changedet.decide.sync_changed_tiles`, called by decide_tiles and reset_tiles, the only
-- writers of tile_state), so the two never disagree after a commit. WGS84 bounds are NULL only where
-- tile_wgs84 had none at backfill; the next sync fills them with pyproj.
CREATE TABLE changed_tile_state (
    region     VARCHAR   NOT NULL,
    tile_id    BIGINT    NOT NULL,
    tx         BIGINT    NOT NULL,   -- tile column / row (mapstore.tiles packing, as tile_overview)
    ty         BIGINT    NOT NULL,
    state      VARCHAR   NOT NULL CHECK (state IN ('changed', 'patched')),
    posterior  DOUBLE,
    support    INTEGER   NOT NULL,
    last_seen  TIMESTAMP,
    updated_at TIMESTAMP NOT NULL,
    xmin       DOUBLE    NOT NULL,   -- region-frame metres
    ymin       DOUBLE    NOT NULL,
    xmax       DOUBLE    NOT NULL,
    ymax       DOUBLE    NOT NULL,
    lon_min    DOUBLE,               -- WGS84 (from tile_wgs84)
    lat_min    DOUBLE,
    lon_max    DOUBLE,
    lat_max    DOUBLE,
    PRIMARY KEY (region, tile_id)
);

-- Backfill of an existing store: the same statement as sql/queries/changed_tiles_insert.sql, for every
-- region at once (a migration runs before any view or named query of the new code is installed).
INSERT INTO changed_tile_state
WITH t AS (
    SELECT s.*, ((s.tile_id % 4294967296) + 4294967296) % 4294967296 AS low_word
    FROM tile_state s
    WHERE s.state IN ('changed', 'patched')
), k AS (
    SELECT t.*, (t.tile_id - t.low_word) // 4294967296 AS tx, t.low_word - 2147483648 AS ty FROM t
)
SELECT k.region, k.tile_id, k.tx, k.ty, k.state, k.posterior, k.support, k.last_seen, k.updated_at,
       CAST(k.tx AS DOUBLE) * 50, CAST(k.ty AS DOUBLE) * 50, CAST(k.tx + 1 AS DOUBLE) * 50,
       CAST(k.ty + 1 AS DOUBLE) * 50, g.lon_min, g.lat_min, g.lon_max, g.lat_max
FROM k LEFT JOIN tile_wgs84 g ON g.region = k.region AND g.tile_id = k.tile_id;
