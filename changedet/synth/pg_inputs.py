"""PGMapNet's extra batch inputs: the SD-map raster, the global-map-memory raster and the query anchors,
made at batch time.

PGMapNet reads two rasters beside the sensor frame (models/pgmapnet.py), and the anchored one its anchors:

* ``sd_raster (1, H, W)``: SD road centrelines in the ego frame. For the OSM-generated worlds these
  are the OSM ways the world was generated from (``OSMWorld.sd_roads``); for the worlds with only a
  lane graph (the real AV2 / Lanelet2 validation maps, the procedural junctions) an SD map derived
  from it (``changedet.synth.sdmap``: road centrelines, coarsened, offset by a seeded GPS-like
  error). In training every sample's raster is shifted by a random offset of up to
  ``sd_jitter_m`` (``models.sd_fusion.jitter_sd_raster``) so the fusion learns the misalignment, except
  a share ``sd_p_exact`` left in place (a well-aligned OSM layer, where the SD anchors are right).
* ``memory_raster (3, H, W)``: what the fleet predicted here before. In the running system these
  are the tile store's observations; for training and benchmarking it is *simulated* from the
  frame's ground truth, degraded the way earlier predictions are: with probability
  ``mem_p_empty`` there is no memory at all (zeros: the first traversal); otherwise each true
  vector is missing with probability ``mem_p_drop`` (not predicted before, or a change since),
  the whole memory is displaced by one rigid transform (localisation error between traversals:
  a shift of up to ``mem_shift_m`` and a turn of up to ``mem_rot_deg``) and each vector by its own
  small offset (``mem_vector_sigma_m``, prediction noise). The store's memory is made of the fleet's
  fused predictions, so it also has their two other errors: a vector seen only in part (with
  probability ``mem_p_cut`` only a random stretch of ``mem_cut_keep`` to all of its length survives:
  the drive turned off, the line was hidden) and a line drawn where there is none (with probability
  ``mem_p_spurious`` a kept vector gets a copy ``mem_spurious_m`` sideways: a lane line drawn one lane
  off, a kerb at the wrong edge). Evaluation uses the same simulation, seeded per frame
  (``eval_memory="simulated"``: always a memory, "SD map + one earlier night"), or none at all
  (``"none"``: the first night); ``mem_p_empty`` applies to training samples only.

* ``anchor_pts (A, P, 2)``, ``anchor_cls (A,)``, ``anchor_valid (A,)``: candidate vectors the anchored
  PGMapNet (``PGMapNetConfig.use_anchors``) starts its first queries at (changedet.synth.sd_anchors):
  the memory's vectors first (the same degraded vectors the memory raster is drawn from), then the SD
  roads offset into candidate boundaries and dividers. In training the SD anchors move with the
  raster's jitter, so both show the same SD error.

All are computed per sample from the cached base frames (poses, world names, true vectors) and
never stored in the cache, so the cached shards of the running PriorMaskMap training stay valid.
`PGFrameSet` is a FrameSet whose samples carry these keys; ``changedet.synth.dataset.collate`` stacks them
(its OPTIONAL_KEYS).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from changedet.synth.dataset import (
    TRAIN_WORLDS,
    DatasetConfig,
    FrameSet,
    build_split,
    load_world,
    procedural_worlds,
    validation_maps,
)
from changedet.synth.sd_anchors import (
    AnchorConfig,
    anchor_arrays,
    sd_anchor_elements,
    window_vectors,
)
from changedet.synth.sdmap import SDMapConfig, map_sd_roads
from changedet.synth.world import World
from mapstore.elements import DIVIDER, MapElement
from mapstore.window import WindowIndex
from models.bev import DEFAULT_GRID, BEVGrid, rasterize
from models.sd_fusion import jitter_sd_raster

MEMORY_MODES = ("simulated", "none")
_SD_STREAM, _MEM_STREAM, _SD_EXACT_STREAM = 1001, 1002, 1003  # rng stream tags (the prior's stream: 0..99)


@dataclass(frozen=True)
class PGInputConfig:
    """How the SD and memory rasters are made (ours unless said; see the module doc)."""

    sd_line_px: int = 2  # ours: SD centrelines drawn 2 cells wide (0.6 m at 0.3 m cells)
    sd_jitter_m: float = 3.0  # ours: training SD offsets up to 3 m (= SDMapConfig.gps_max_m, GPS bias)
    sd_p_exact: float = 0.0  # ours: share of training samples whose SD layer is not shifted (a well-aligned OSM layer)
    sd_seed: int = 0  # seed of the derived SD maps' GPS error (fixed per map, like a real OSM map)
    mem_p_empty: float = 0.2  # ours: share of samples with no memory yet (first traversal)
    mem_p_drop: float = 0.3  # ours: each true vector missing from the memory with this probability
    mem_shift_m: float = 1.0  # ours: localisation error between traversals, metres (disc radius)
    mem_rot_deg: float = 1.0  # ours: heading error between traversals, degrees
    mem_vector_sigma_m: float = 0.15  # ours: per-vector prediction error, metres (std per axis)
    mem_p_cut: float = 0.0  # ours: each kept vector only seen in part with this probability
    mem_cut_keep: float = 0.4  # ours: a part-seen vector keeps a random stretch of this share to all of it
    mem_p_spurious: float = 0.0  # ours: each kept vector gets a spurious sideways copy with this probability
    mem_spurious_m: tuple[float, float] = (1.0, 3.5)  # ours: how far sideways a spurious copy lies (m)
    eval_memory: str = "simulated"  # memory at evaluation: "simulated" (as above, seeded) or "none"
    anchors: AnchorConfig = field(default_factory=AnchorConfig)  # SD / memory anchors of the anchored PGMapNet (sd_anchors)

    def __post_init__(self) -> None:
        if self.eval_memory not in MEMORY_MODES:
            raise ValueError(f"PGInputConfig.eval_memory must be one of {MEMORY_MODES}, got {self.eval_memory!r}")
        for name in ("mem_p_empty", "mem_p_drop", "mem_p_cut", "mem_p_spurious", "mem_cut_keep", "sd_p_exact"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PGInputConfig.{name} must be in [0, 1], got {getattr(self, name)}")


class SDLayer:
    """SD road centrelines of several worlds (by world name), queried as ego-frame rasters."""

    def __init__(self, roads: dict[str, list], grid: BEVGrid = DEFAULT_GRID) -> None:
        self.grid = grid
        self.roads = roads  # world name -> list[SDRoad] (region frame)
        self._index = {
            name: WindowIndex([MapElement(id=r.id, cls=DIVIDER, geom=r.geom) for r in rs], grid.x_max, grid.y_max)
            for name, rs in roads.items() if rs
        }
        self._anchor_index: dict[tuple[str, AnchorConfig], WindowIndex | None] = {}  # built on first use

    @classmethod
    def from_worlds(cls, worlds: Sequence[World], grid: BEVGrid = DEFAULT_GRID, seed: int = 0,
                    sd_cfg: SDMapConfig = SDMapConfig()) -> SDLayer:
        """OSM worlds' own SD layer; every other world's SD map derived from its lane graph (seeded)."""
        roads = {}
        for w in worlds:  # the GPS error is seeded by the map's name: the same SD map in every set
            own = getattr(w, "sd_roads", None)
            roads[w.name] = list(own) if own else map_sd_roads(w.name, w.lanes, seed, sd_cfg)
        return cls(roads, grid)

    def raster(self, world: str, pose: Sequence[float], line_px: int) -> np.ndarray:
        """(1, H, W) float32 {0, 1}: the SD roads of `world` around pose (x, y, yaw) in the ego frame."""
        if world not in self.roads:
            raise ValueError(f"SD layer: no SD map for world {world!r} (have {', '.join(sorted(self.roads))})")
        out = np.zeros((1,) + self.grid.shape, np.float32)
        index = self._index.get(world)
        if index is None:
            return out
        vecs = [(DIVIDER, v.pts) for v in index.query(*map(float, pose))]
        out[0] = rasterize(vecs, self.grid, thickness=line_px)[DIVIDER]
        return out

    def anchors(self, world: str, pose: Sequence[float], n_points: int,
                cfg: AnchorConfig | None = None) -> list[tuple[int, np.ndarray]]:
        """SD anchors of `world` around pose (x, y, yaw): [(cls, (n_points, 2) ego metres)] (sd_anchors;
        cfg None: AnchorConfig())."""
        cfg = AnchorConfig() if cfg is None else cfg
        if world not in self.roads:
            raise ValueError(f"SD layer: no SD map for world {world!r} (have {', '.join(sorted(self.roads))})")
        key = (world, cfg)
        if key not in self._anchor_index:
            els = sd_anchor_elements(self.roads[world], cfg)
            self._anchor_index[key] = WindowIndex(els, self.grid.x_max, self.grid.y_max) if els else None
        return window_vectors(self._anchor_index[key], pose, n_points, cfg.min_anchor_m)


def _stretch(p: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The part of polyline p (P, 2) between arc-length shares lo < hi, resampled to P points."""
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return p
    t = np.linspace(lo * s[-1], hi * s[-1], len(p))
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=-1)


def _sideways(p: np.ndarray, d: float) -> np.ndarray:
    """Polyline p (P, 2) moved d metres to its left (along the normal of its chord)."""
    chord = p[-1] - p[0]
    n = float(np.hypot(*chord))
    if n <= 0:
        return p
    return p + d * np.array([-chord[1], chord[0]]) / n


def simulated_memory_vectors(truth: Sequence[tuple[int, np.ndarray]], rng: np.random.Generator,
                             cfg: PGInputConfig, training: bool = True) -> list[tuple[int, np.ndarray]]:
    """True ego vectors [(cls, (P, 2) m)] -> the memory's vectors [(cls, (P, 2) m)], degraded (module doc);
    [] for a training sample without memory (evaluation samples always have one)."""
    if rng.uniform() < cfg.mem_p_empty and training:
        return []
    ang = math.radians(rng.uniform(-cfg.mem_rot_deg, cfg.mem_rot_deg))
    r, a = cfg.mem_shift_m * math.sqrt(rng.uniform()), rng.uniform(0.0, 2.0 * math.pi)
    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    shift = r * np.array([math.cos(a), math.sin(a)])
    kept = []
    for c, p in truth:
        noise = rng.normal(0.0, cfg.mem_vector_sigma_m, 2)
        if rng.uniform() < cfg.mem_p_drop:
            continue
        q = np.asarray(p, np.float64) @ rot.T + shift + noise
        if cfg.mem_p_cut > 0 and rng.uniform() < cfg.mem_p_cut:
            keep = rng.uniform(cfg.mem_cut_keep, 1.0)
            lo = rng.uniform(0.0, 1.0 - keep)
            q = _stretch(q, lo, lo + keep)
        kept.append((int(c), q))
        if cfg.mem_p_spurious > 0 and rng.uniform() < cfg.mem_p_spurious:
            d = rng.uniform(*cfg.mem_spurious_m) * (1.0 if rng.uniform() < 0.5 else -1.0)
            kept.append((int(c), _sideways(q, d)))
    return kept


def simulated_memory(truth: Sequence[tuple[int, np.ndarray]], rng: np.random.Generator, cfg: PGInputConfig,
                     grid: BEVGrid = DEFAULT_GRID) -> np.ndarray:
    """True ego vectors [(cls, (P, 2) m)] -> (3, H, W) float32 memory raster, degraded (module doc)."""
    return rasterize(simulated_memory_vectors(truth, rng, cfg), grid).astype(np.float32)


def sd_shift_px(seed: int, max_shift_px: int) -> tuple[int, int]:
    """The (rows, cols) shift `jitter_sd_raster` draws for one sample from a generator seeded with `seed`
    (the same draw), so the SD anchors move with the raster (tests check that the two agree)."""
    g = torch.Generator().manual_seed(seed)
    dr, dc = torch.randint(-max_shift_px, max_shift_px + 1, (1, 2), generator=g)[0].tolist()
    return int(dr), int(dc)


@dataclass
class PGFrameSet(FrameSet):
    """A FrameSet whose samples also carry sd_raster (1, H, W), memory_raster (3, H, W) and the anchors
    anchor_pts (A, P, 2), anchor_cls (A,), anchor_valid (A,) (A = pg.anchors.slots)."""

    sd: SDLayer | None = None
    pg: PGInputConfig = field(default_factory=PGInputConfig)
    training: bool = False  # training: jittered SD, simulated memory; else: fixed SD, eval_memory

    def sample(self, i: int, epoch: int = 0) -> dict:
        if self.sd is None:
            raise ValueError("PGFrameSet: no SD layer")
        s = super().sample(i, epoch)
        f = self.frames
        sd = self.sd.raster(str(f.world[i]), f.poses[i], self.pg.sd_line_px)  # (1, H, W)
        shift = (0, 0)
        exact = self.training and self.pg.sd_p_exact > 0 and np.random.default_rng(
            [self.seed, epoch, i, _SD_EXACT_STREAM]).uniform() < self.pg.sd_p_exact
        if self.training and self.pg.sd_jitter_m > 0 and not exact:
            seed = int(np.random.default_rng([self.seed, epoch, i, _SD_STREAM]).integers(2**62))
            g = torch.Generator().manual_seed(seed)
            px = int(round(self.pg.sd_jitter_m / self.grid.res))
            sd = jitter_sd_raster(torch.from_numpy(sd)[None], px, g)[0].numpy()
            shift = sd_shift_px(seed, px) if px > 0 else (0, 0)
        s["sd_raster"] = sd
        memory: list[tuple[int, np.ndarray]] = []
        if self.training or self.pg.eval_memory == "simulated":
            rng = np.random.default_rng([self.seed, epoch, i, _MEM_STREAM])
            memory = simulated_memory_vectors(f.true_vectors(i), rng, self.pg, self.training)
        s["memory_raster"] = rasterize(memory, self.grid).astype(np.float32)  # (3, H, W), zeros: none
        n_points = self.cfg.num_points
        sd_vecs = self.sd.anchors(str(f.world[i]), f.poses[i], n_points, self.pg.anchors)
        if shift != (0, 0):  # the raster moved by (rows, cols): row 0 is the front, column 0 the left
            move = np.array([-shift[0] * self.grid.res, -shift[1] * self.grid.res])
            sd_vecs = [(c, p + move) for c, p in sd_vecs]
        s.update(anchor_arrays(memory, sd_vecs, self.pg.anchors.slots, self.grid, n_points))
        return s


def with_pg_inputs(fs: FrameSet, worlds: Sequence[World], training: bool, pg: PGInputConfig = PGInputConfig(),
                   sd_cfg: SDMapConfig = SDMapConfig()) -> PGFrameSet:
    """The same frames and priors with PGMapNet's rasters; `worlds` must include every world of the frames."""
    have = {w.name for w in worlds}
    missing = sorted(set(map(str, fs.frames.world)) - have)
    if missing:
        raise ValueError(f"PGMapNet inputs: frames of worlds {missing} but no such world given")
    sd = SDLayer.from_worlds(list(worlds), fs.grid, pg.sd_seed, sd_cfg)
    return PGFrameSet(fs.frames, fs.bias, fs.seed, fs.cfg, fs.grid, sd=sd, pg=pg, training=training)


def split_worlds(split: str, data_dir: Path | None = None,
                 train_worlds: Sequence[str] = TRAIN_WORLDS) -> list[World]:
    """The worlds of the train split (train_worlds: OSM-generated + procedural, as
    DatasetConfig.train_worlds) or the val split (the real maps)."""
    if split == "train":
        out = []
        for name in train_worlds:
            out.extend(procedural_worlds() if name == "procedural" else [load_world(name)])
        return out
    if split == "val":
        return [load_world(p) for p in validation_maps(data_dir)]
    raise ValueError(f"unknown split {split!r}; expected 'train' or 'val'")


def build_pg_split(split: str, n_frames: int, seed: int, bias: str, training: bool, grid: BEVGrid = DEFAULT_GRID,
                   data_cfg: DatasetConfig = DatasetConfig(), pg: PGInputConfig = PGInputConfig(),
                   progress: bool = False) -> PGFrameSet:
    """build_split plus the SD layer of the split's worlds (see build_split for the arguments)."""
    fs = build_split(split, n_frames, seed, bias, data_cfg, progress=progress, grid=grid)
    return with_pg_inputs(fs, split_worlds(split, train_worlds=data_cfg.train_worlds), training, pg)


__all__ = ["MEMORY_MODES", "PGFrameSet", "PGInputConfig", "SDLayer", "build_pg_split", "sd_shift_px",
           "simulated_memory", "simulated_memory_vectors", "split_worlds", "with_pg_inputs"]
