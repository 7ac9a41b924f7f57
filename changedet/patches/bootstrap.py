"""A region's first HD map, made from the drives: the bootstrap of a region that has only an SD road layer.

A bootstrap region (`MapStore.is_bootstrap`: an SD road layer and no imported HD element, as
`changedet import osm` alone makes it) has no prior to find changes against. Its map is the fleet's:

* **which tiles**: `bootstrap_tiles` - every tile that at least `min_logs` drive logs observed (the
  evidence's tile traversals; a tile where they saw nothing gives no operation). The patch builder
  (`changedet.patches.build.build_patches` with these tiles) diffs them exactly as it diffs changed
  tiles: the fused observations of all drives so far against the current map. On the first night
  every fused element is an add, and the applied patches are the region's first map version; on later
  nights the same diff replaces elements the growing evidence moved by more than `replace_tol_m`, adds
  what new drives saw (the map grows where the fleet goes) and retires by cells, as anywhere. Crossings are
  not added from PACE cells there (`PatchConfig.cell_crossings` is off: with no prior, erroneous cells are
  no sign of paint a map lacks).
* **what the network sees**: PGMapNet's memory is the region's current map (the fused, vetted result of
  the earlier nights; `changedet.frames.pg_source.RegionContext`), on the first night none: SD anchors only.
  With the dense network's vectors (`--model dense[:PATH]`, changedet.frames.dense_source) the sensor alone.
* **how it is vetted** (`bootstrap_vet`): the op rules stay (support from >= `min_support` drives, valid
  geometry, minimum length). Of the review rules, two guard an existing map against a bad edit and
  would hold every first map for a person: *continuity* (a new line end that meets no map geometry is
  the edge of a map that does not exist yet, not a break in it) and *size* (one connected area of a
  first map holds hundreds of elements). They are off. The traversals' spread may reach
  `max_spread_m` (the evaluator's middle threshold): a first map is built to that accuracy and refined
  by the nights after it.

The tile states (`changedet.decide`) are still decided every night from PriorMaskMap's PACE on the
current map, so a bootstrapped region is watched for change like any other once it has a map.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import sql as sql_files
from changedet.patches.vet import VetConfig
from mapstore.store import MapStore


@dataclass(frozen=True)
class BootstrapConfig:
    """Which tiles of a bootstrap region get a patch, and how a first map is vetted (ours; module doc)."""

    min_logs: int = 3  # = VetConfig.min_support: a tile seen by fewer drives cannot pass the support rule
    max_spread_m: float = 1.0  # the evaluator's middle chamfer threshold (0.5 / 1.0 / 1.5 m)
    max_ops: int = 100_000  # no size rule: a first map's connected area holds hundreds of elements

    def __post_init__(self) -> None:
        if self.min_logs < 1:
            raise ValueError(f"BootstrapConfig.min_logs must be >= 1, got {self.min_logs}")
        if self.max_spread_m <= 0:
            raise ValueError(f"BootstrapConfig.max_spread_m must be > 0, got {self.max_spread_m}")


def bootstrap_tiles(store: MapStore, region: str, cfg: BootstrapConfig = BootstrapConfig()) -> list[int]:
    """Tile ids (ascending) with observed cells from >= cfg.min_logs distinct drive logs."""
    rows = store.con.execute(sql_files.query("bootstrap_tiles"), {"region": region, "min_logs": cfg.min_logs})
    return [int(r[0]) for r in rows.fetchall()]


def bootstrap_vet(vet: VetConfig, cfg: BootstrapConfig = BootstrapConfig()) -> VetConfig:
    """The vetting of a first map: `vet`'s op rules, no continuity or size rule, spread up to cfg.max_spread_m."""
    return replace(vet, check_continuity=False, max_ops=cfg.max_ops, max_spread_m=max(vet.max_spread_m, cfg.max_spread_m))


__all__ = ["BootstrapConfig", "bootstrap_tiles", "bootstrap_vet"]
