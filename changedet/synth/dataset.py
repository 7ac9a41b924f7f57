"""Training and evaluation frames for PriorMaskMap: sensor + ground truth cached, biased priors drawn per sample.

A *base frame* is what is expensive to make: a pose on a drive through a world, the true ego
vectors of the window there (clipped to 60 m x 30 m; dividers and boundaries open polylines,
crossings closed outlines; resampled to 20 points and kept at full resolution) and the lidar-style
sensor frame rendered from them. Base frames are generated in seeded shards and cached as ``.npz``
files under ``project_data_dir()/cache`` (gitignored), so training is not limited by generation
and a rerun or a resumed run reuses them.

A *sample* adds the prior, which is cheap: ``biased_prior(true vectors, type, ratio 0.6)``; in
training the type is drawn uniformly from the four topology-altering ones per sample and epoch (as
the seed paper trains), in evaluation it is fixed per set (and seeded per frame). The prior is
padded to N = 35 instances x 20 points and rasterised; ``collate`` makes the model's batch dict.

Geography split (issue 5): training sees only the OSM-generated worlds (Helsinki, Kotka) and the
procedural ones; validation uses the real HD maps in ``../shared/data`` (three AV2 logs, the
Lanelet2 map), which training never sees.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from changedet.paths import project_data_dir, shared_data_dir
from changedet.sensor.randomize import SensorRandomization, draw_sensor, kerb_seen, paint_seen
from changedet.sensor.synthetic import SensorConfig, dashed_flags, render_frame
from changedet.synth.bias import TOPOLOGY_BIASES, LocalChangeConfig, biased_prior, local_prior, local_world
from changedet.synth.drives import DriveConfig, plan_traversals
from changedet.synth.procedural import ProceduralConfig, procedural_world
from changedet.synth.sd_anchors import ANCHOR_KEYS
from changedet.synth.segments import SegmentConfig, segment_world
from changedet.synth.style import StyleConfig, style_world
from changedet.synth.world import World
from mapstore.window import WindowIndex
from models.bev import DEFAULT_GRID, BEVGrid, nearest_first, rasterize

# Evaluation bias sets (CLI --bias): "mixed" draws one topology type per frame; "clean" = the true map
# as prior (upper bound); "none" = no prior at all (empty prior: zero raster, no valid instance).
EVAL_BIASES: tuple[str, ...] = ("mixed",) + TOPOLOGY_BIASES + ("rotation", "none", "clean")
TRAIN_WORLDS: tuple[str, ...] = ("osm:helsinki", "osm:kotka", "procedural")
CACHE_VERSION = 5  # bump when the cached arrays change meaning (2: OSM lane lines dashed, AV2 seams dropped;
#                    3: gt_dashed kept, for frames re-rendered from a changed world; 4: the realistic sensor
#                    (changedet.sensor: world around the road, normalised intensity) and paint_seen kept;
#                    5: kerb_seen kept)


PRIOR_MIXES: tuple[str, ...] = ("paper", "nightly")
# DatasetConfig fields that change the priors or the choice of worlds, never one world's cached frames
PRIOR_ONLY_FIELDS: tuple[str, ...] = ("prior_mix", "nightly", "train_worlds", "train_world_weights")


@dataclass(frozen=True)
class NightlyPriorMix:
    """The nightly prior mix (DatasetConfig.prior_mix = "nightly"): shares of training priors that are the
    true map, the truth with local world changes, and the paper's Syn-D-Maps topology bias.

    Why these shares: at night ~98 % of tiles are correct and changes are local, so a network trained only
    on priors with 60 % of lane groups changed learns that a prior is usually wrong (it calls 20-23 % of a
    correct real map erroneous). 40 % of the frames teach "a right prior is reliable"; 40 % teach small
    local changes of every kind; a fifth keep the paper's large biases, so the decoder still learns to
    correct a badly wrong prior (the mixed-bias benchmark). Measured: with half the frames clean (and PACE's
    erroneous cells weighted as the paper's) PACE stopped calling any cell erroneous."""

    clean: float = 0.4
    local: float = 0.4
    topology: float = 0.2
    local_changes: LocalChangeConfig = LocalChangeConfig()
    world_side: float = 0.0  # share of the local frames whose change is made to the WORLD the sensor sees (the
    #                          frame re-rendered, the true map as prior), as at night; the rest change the prior.
    #                          A change made to the prior leaves marks in it (a kink, a taper) that a network can
    #                          learn to spot without looking at the sensor; at night the prior has none

    def __post_init__(self) -> None:
        shares = (self.clean, self.local, self.topology)
        if any(v < 0 for v in shares) or abs(sum(shares) - 1.0) > 1e-6:
            raise ValueError(f"NightlyPriorMix shares must be >= 0 and sum to 1, got {shares}")
        if not 0.0 <= self.world_side <= 1.0:
            raise ValueError(f"NightlyPriorMix.world_side must be in [0, 1], got {self.world_side}")


@dataclass(frozen=True)
class DatasetConfig:
    """How frames and priors are made (values from the seed paper where it gives them, else ours)."""

    bias_ratio: float = 0.6  # paper: corruption ratio 0.6 for training and evaluation
    train_biases: tuple[str, ...] = TOPOLOGY_BIASES  # paper: type drawn uniformly per sample
    max_prior: int = 35  # paper: N = 35 prior instances
    # ours: evaluation frames carry up to this many prior instances (nearest first); the network examines
    # them in chunks of max_prior (models.priormaskmap `_later_chunks`), so a dense real-map frame's
    # prior is not cut to its 35 nearest lines. Training frames carry max_prior, as the paper trains.
    eval_prior_capacity: int = 70
    num_points: int = 20  # paper / MapTR: 20 points per vector
    max_gt: int = 50  # ours: = the model's 50 one-to-one queries (Hungarian needs Q >= K)
    min_gt: int = 2  # ours: frames with fewer true vectors are skipped (empty streets teach little)
    frame_stride: int = 5  # ours: keep every 5th 2 Hz frame (2.5 s, ~25 m apart at urban speed)
    drive_duration_s: float = 60.0  # ours: length of one planned drive
    shard_size: int = 128  # ours: frames per cached shard (~3 MB of float16 sensor per 100 frames)
    # ours: train frames per world, as fractions (Helsinki dense downtown, Kotka sparse, procedural junctions)
    train_world_weights: tuple[float, ...] = (0.45, 0.3, 0.25)
    # ours: procedural variety (lanes each way, lane width in metres)
    procedural_variants: tuple[tuple[int, int, float], ...] = ((2, 2, 3.5), (1, 1, 3.25), (3, 2, 3.6), (1, 2, 3.0))
    # ours: the training worlds' lines cut into HD-map-length pieces (changedet.synth.segments); None: as generated
    train_segments: SegmentConfig | None = SegmentConfig()
    # ours: companion lines drawn beside the training worlds' lines (changedet.synth.style); None: none
    train_style: StyleConfig | None = None
    # training priors: "paper" (a topology bias on every frame, ratio bias_ratio) or "nightly" (NightlyPriorMix)
    prior_mix: str = "paper"
    nightly: NightlyPriorMix = NightlyPriorMix()
    # the training worlds (load_world names), with train_world_weights; osm:PATH may name a shared-data file
    train_worlds: tuple[str, ...] = TRAIN_WORLDS
    # ours: the training frames' sensor drawn per frame (changedet.sensor.randomize); None: the default sensor
    sensor_randomization: SensorRandomization | None = None

    def __post_init__(self) -> None:
        if self.prior_mix not in PRIOR_MIXES:
            raise ValueError(f"DatasetConfig.prior_mix must be one of {', '.join(PRIOR_MIXES)}, got {self.prior_mix!r}")
        if len(self.train_world_weights) != len(self.train_worlds):
            raise ValueError(f"DatasetConfig: {len(self.train_world_weights)} train_world_weights for "
                             f"{len(self.train_worlds)} train_worlds")


@dataclass
class BaseFrames:
    """F base frames: sensor and ground truth (ego metres), plus where each came from."""

    sensor: np.ndarray  # (F, 3, H, W) float16
    gt_cls: np.ndarray  # (F, K) int64, -1 = padding
    gt_pts: np.ndarray  # (F, K, 20, 2) float32 ego metres (resampled)
    gt_dashed: np.ndarray  # (F, K) bool: the sensor painted this vector dashed (re-rendering keeps it so)
    full_pts: np.ndarray  # (T, 2) float32 ego metres, all full-resolution vectors end to end
    full_start: np.ndarray  # (V,) int64 first row of each vector in full_pts
    full_len: np.ndarray  # (V,) int64 points of each vector
    full_cls: np.ndarray  # (V,) int64
    full_frame: np.ndarray  # (V,) int64 frame of each vector
    poses: np.ndarray  # (F, 3) float64 x, y, yaw in the world's frame
    world: np.ndarray  # (F,) str world name
    paint_seen: np.ndarray  # (F,) bool: the frame's lidar shows paint (models.pace's label rule when it does not)
    kerb_seen: np.ndarray  # (F,) bool: the frame's ground marks the road boundary (kerb step or sidewalk)

    def __len__(self) -> int:
        return len(self.sensor)

    def true_vectors(self, i: int) -> list[tuple[int, np.ndarray]]:
        """Frame i's ground truth at 20 points: list of (cls, (20, 2) ego metres)."""
        keep = self.gt_cls[i] >= 0
        return [(int(c), p.astype(np.float64)) for c, p in zip(self.gt_cls[i][keep], self.gt_pts[i][keep])]

    def true_dashed(self, i: int) -> list[bool]:
        """Frame i's dashed flag per `true_vectors(i)` vector."""
        return [bool(d) for d in self.gt_dashed[i][self.gt_cls[i] >= 0]]

    def full_vectors(self, i: int) -> list[tuple[int, np.ndarray]]:
        """Frame i's ground truth at full resolution (for the evaluator)."""
        lo, hi = np.searchsorted(self.full_frame, [i, i + 1])
        return [
            (int(self.full_cls[v]), self.full_pts[self.full_start[v] : self.full_start[v] + self.full_len[v]].astype(np.float64))
            for v in range(lo, hi)
        ]

    def to_npz(self, path: Path) -> None:
        # per-process temporary name: two processes building the same shard at once (two benchmarks on a cold
        # cache) must not rename each other's file away; the last rename wins, both shards are identical
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")
        np.savez(tmp, **{k: v for k, v in asdict(self).items()})
        os.replace(tmp, path)  # atomic: an interrupted write leaves no half shard

    @classmethod
    def from_npz(cls, path: Path) -> BaseFrames:
        with np.load(path, allow_pickle=False) as z:
            return cls(**{k: z[k] for k in cls.__dataclass_fields__})

    @classmethod
    def concat(cls, parts: Sequence[BaseFrames]) -> BaseFrames:
        if not parts:
            raise ValueError("no base frames to concatenate")
        k = max(p.gt_cls.shape[1] for p in parts)
        out = {}
        offset_f, offset_t = 0, 0
        frames, starts = [], []
        for p in parts:
            frames.append(p.full_frame + offset_f)
            starts.append(p.full_start + offset_t)
            offset_f += len(p)
            offset_t += len(p.full_pts)
        out["gt_cls"] = np.concatenate([_pad_k(p.gt_cls, k, -1) for p in parts])
        out["gt_pts"] = np.concatenate([_pad_k(p.gt_pts, k, 0.0) for p in parts])
        out["gt_dashed"] = np.concatenate([_pad_k(p.gt_dashed, k, False) for p in parts])
        for name in ("sensor", "full_pts", "full_len", "full_cls", "poses", "world", "paint_seen", "kerb_seen"):
            out[name] = np.concatenate([getattr(p, name) for p in parts])
        out["full_frame"], out["full_start"] = np.concatenate(frames), np.concatenate(starts)
        return cls(**out)


def _pad_k(a: np.ndarray, k: int, fill) -> np.ndarray:
    if a.shape[1] == k:
        return a
    pad = np.full((a.shape[0], k - a.shape[1]) + a.shape[2:], fill, dtype=a.dtype)
    return np.concatenate([a, pad], axis=1)


# ---------------------------------------------------------------- worlds


def procedural_worlds(cfg: DatasetConfig = DatasetConfig()) -> list[World]:
    """The procedural training worlds (four-arm junctions with different lane counts and widths)."""
    out = []
    for k, (n_out, n_in, width) in enumerate(cfg.procedural_variants):
        w = procedural_world(ProceduralConfig(lanes_out=n_out, lanes_in=n_in, lane_width_m=width))
        w.name = f"procedural:{k}"
        out.append(w)
    return out


def load_world(source: str | Path) -> World:
    """A World from anything `changedet import` reads, or osm:helsinki / osm:kotka / procedural[:k].

    AV2 log folder or map archive JSON; a Lanelet2 .osm; an OpenDRIVE .xodr / .xodr.gz; an OSM extract (.osm,
    .osm.gz, .pbf: its lanes drawn by the OSM world generator); a GeoJSON file (its own UTM frame). Formats are
    told apart by `mapstore.sources.detect_format`, as `changedet import` does (OpenDRIVE links to missing roads
    are dropped with a warning, as `changedet import --lenient` does). Raises ValueError naming the source when
    it is not a map or holds no lanes to drive on.
    """
    text = str(source)
    if text.startswith("procedural"):
        k = int(text.split(":")[1]) if ":" in text else 0
        worlds = procedural_worlds()
        if not 0 <= k < len(worlds):
            raise ValueError(f"{text}: procedural world index must be in 0..{len(worlds) - 1}")
        return worlds[k]
    if text.startswith("osm:"):
        from changedet.synth.osm_world import build_osm_world, osm_source

        src = osm_source(text)  # a shipped extract, or an extract file (relative: under the shared data too)
        _, w = build_osm_world(src)
        w.name = text
        return w
    path = Path(text)
    if not path.exists() and not path.is_absolute() and (shared_data_dir() / text).exists():
        path = shared_data_dir() / text  # a map of the shared data, named relative to it (opendrive/krems.xodr.gz)
    if not path.exists():
        raise ValueError(f"{path}: no such map file or folder")
    from mapstore.sources import detect_format, read_source

    fmt = detect_format(path)  # the one map-source reader of `changedet import` (mapstore.sources)
    if fmt == "osm":  # a plain OSM extract: the generator draws its HD lanes (as osm:PATH does)
        from changedet.synth.osm_world import build_osm_world

        _, w = build_osm_world(path)
        w.name = f"osm:{path.name}"
        return w
    if fmt == "geojson":
        return _geojson_world(path)
    # lenient: a world to drive on and render frames from is never stored as a map, so an OpenDRIVE network's
    # links to roads it lacks are dropped with the importer's warning (training geography: berlin-siegessaeule,
    # monaco); only `changedet import`, which writes the store, refuses them unless told --lenient
    res = read_source(path, None, fmt, lenient=True)
    for line in res.warnings if fmt == "opendrive" else ():
        warnings.warn(line, UserWarning, stacklevel=2)
    name = {"av2": f"av2:{path.name[:8]}" if path.is_dir() else res.source,
            "lanelet2": f"lanelet2:{path.stem}"}.get(fmt, res.source)
    w = World.from_import(res, name=name)
    if not w.lanes:
        raise ValueError(f"{path}: the map has no lanes to drive along")
    return w


def _geojson_world(path: Path) -> World:
    """A GeoJSON map in a UTM region at its centroid; lanes are the dividers (drives follow them)."""
    from mapstore.crs import utm_region_at
    from mapstore.elements import DIVIDER, Lane
    from mapstore.geojson_io import geojson_centroid, read_geojson

    lon, lat = geojson_centroid(path)
    region = utm_region_at("geojson", lon, lat)
    res = read_geojson(path, region)
    elements = list(res.elements)
    lanes = list(res.lanes) or [
        Lane(id=f"lane:{e.id}", centerline=e.geom) for e in elements if e.cls == DIVIDER
    ]
    if not lanes:
        raise ValueError(f"{path}: no lanes or dividers to drive along")
    return World(elements=elements, lanes=lanes, name=f"geojson:{path.stem}")


def validation_maps(data_dir: Path | None = None) -> list[Path]:
    """The real HD maps of the validation split: the AV2 log folders and the Lanelet2 map."""
    d = data_dir or shared_data_dir()
    av2 = sorted(p for p in (d / "av2").glob("*") if p.is_dir()) if (d / "av2").is_dir() else []
    ll2 = d / "lanelet2" / "mapping_example.osm"
    maps = av2 + ([ll2] if ll2.is_file() else [])
    if not maps:
        raise ValueError(f"no validation maps found under {d} (set CHANGEDET_DATA to the shared data folder)")
    return maps


# ---------------------------------------------------------------- base frames


def generate_frames(world: World, n_frames: int, rng: np.random.Generator, cfg: DatasetConfig = DatasetConfig(),
                    sensor_cfg: SensorConfig = SensorConfig(), grid: BEVGrid = DEFAULT_GRID,
                    randomization: SensorRandomization | None = None) -> BaseFrames:
    """n_frames base frames on drives along the world's lanes (true poses; every frame_stride-th frame);
    randomization: draw each frame's sensor from it (training), else every frame uses `sensor_cfg`."""
    if not world.lanes:
        raise ValueError(f"world {world.name!r}: no lanes to drive along")
    index = WindowIndex(world.elements, grid.x_max, grid.y_max)
    by_id = {e.id: e for e in world.elements}
    dcfg = DriveConfig(duration_s=cfg.drive_duration_s)
    sensor, gt_cls, gt_pts, gt_dashed, poses, seen = [], [], [], [], [], []
    full_pts, full_len, full_cls, full_frame = [], [], [], []
    attempts = 0
    while len(sensor) < n_frames:
        attempts += 1
        if attempts > 50 + 10 * n_frames:
            raise ValueError(f"world {world.name!r}: found only {len(sensor)} of {n_frames} frames with "
                             f">= {cfg.min_gt} map vectors")
        drive = plan_traversals(world.lanes, rng, 1, cfg=dcfg, id_prefix="ds")[0]
        start = int(rng.integers(cfg.frame_stride))
        for j in range(start, len(drive.true_poses), cfg.frame_stride):
            if len(sensor) >= n_frames:
                break
            x, y, yaw = drive.true_poses.pose(j)
            full = [v for v in index.query(x, y, yaw) if len(v.pts) >= 2]
            if len(full) < cfg.min_gt:
                continue
            if len(full) > cfg.max_gt:  # keep the vectors nearest to the ego vehicle
                d = [float(np.min(np.hypot(v.pts[:, 0], v.pts[:, 1]))) for v in full]
                full = [full[k] for k in np.argsort(d, kind="stable")[: cfg.max_gt]]
            res = index.query_resampled(x, y, yaw, cfg.num_points)
            # query_resampled returns the same vectors in the same order as query; match by position
            res = _match_resampled(full, res)
            f = len(sensor)
            dashed = dashed_flags(full, by_id)
            fcfg = draw_sensor(rng, sensor_cfg, randomization) if randomization is not None else sensor_cfg
            sensor.append(render_frame(full, rng, fcfg, pose=(x, y, yaw), dashed=dashed,
                                       grid=grid).astype(np.float16))
            seen.append((paint_seen(fcfg), kerb_seen(fcfg)))
            c = np.full(cfg.max_gt, -1, np.int64)
            p = np.zeros((cfg.max_gt, cfg.num_points, 2), np.float32)
            d = np.zeros(cfg.max_gt, bool)
            for k, v in enumerate(res):  # res[k] is full[k] resampled
                c[k], p[k], d[k] = v.cls, v.pts, dashed[k]
            gt_cls.append(c)
            gt_pts.append(p)
            gt_dashed.append(d)
            poses.append((x, y, yaw))
            for v in full:
                full_pts.append(v.pts.astype(np.float32))
                full_len.append(len(v.pts))
                full_cls.append(v.cls)
                full_frame.append(f)
    lens = np.asarray(full_len, np.int64)
    return BaseFrames(
        sensor=np.stack(sensor), gt_cls=np.stack(gt_cls), gt_pts=np.stack(gt_pts), gt_dashed=np.stack(gt_dashed),
        full_pts=np.concatenate(full_pts) if full_pts else np.zeros((0, 2), np.float32),
        full_start=np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64), full_len=lens,
        full_cls=np.asarray(full_cls, np.int64), full_frame=np.asarray(full_frame, np.int64),
        poses=np.asarray(poses, np.float64), world=np.asarray([world.name] * len(sensor)),
        paint_seen=np.asarray([p for p, _ in seen], bool), kerb_seen=np.asarray([k for _, k in seen], bool),
    )


def _match_resampled(full, res):
    """The resampled twin of every full-resolution vector (same element id and end points)."""
    out = []
    pool = list(res)
    for v in full:
        best = min(range(len(pool)), key=lambda k: (pool[k].element_id != v.element_id,
                                                   float(np.abs(pool[k].pts[0] - v.pts[0]).sum()
                                                         + np.abs(pool[k].pts[-1] - v.pts[-1]).sum())))
        out.append(pool.pop(best))
    return out


def _cache_key(parts: dict) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def cache_dir() -> Path:
    d = project_data_dir() / "cache"
    d.mkdir(parents=True, exist_ok=True)
    return d


def cached_frames(source: str | Path, n_frames: int, seed: int, cfg: DatasetConfig = DatasetConfig(),
                  world: World | None = None, progress: bool = False, grid: BEVGrid = DEFAULT_GRID,
                  segments: SegmentConfig | None = None, style: StyleConfig | None = None,
                  randomization: SensorRandomization | None = None) -> BaseFrames:
    """n_frames base frames of one world, generated in seeded shards and cached (resumable).

    grid: the BEV grid (and so the perception range) of the frames; a non-default grid (PGMapNet's
    100 m x 50 m range) is part of the cache key, the default one is not (older shards stay valid).
    segments: cut the world's lines into pieces first (the training worlds; part of the cache key);
    style: then draw companion lines beside them (changedet.synth.style; part of the cache key);
    randomization: each frame's sensor drawn from it (the training frames; part of the cache key)."""
    cfg_key = asdict(cfg)
    cfg_key.pop("train_segments")  # only `segments` and `style` below change what this world's frames hold
    cfg_key.pop("train_style")
    cfg_key.pop("sensor_randomization")  # only `randomization` below does (the train split passes it)
    for name in PRIOR_ONLY_FIELDS:  # priors are made at batch time: base frames do not depend on them
        cfg_key.pop(name)
    parts_key = {"v": CACHE_VERSION, "src": str(source), "seed": seed, "cfg": cfg_key,
                 "sensor": asdict(SensorConfig())}
    if segments is not None:
        parts_key["segments"] = asdict(segments)
    if style is not None:
        parts_key["style"] = asdict(style)
    if randomization is not None:
        parts_key["randomization"] = asdict(randomization)
    if grid != DEFAULT_GRID:
        parts_key["grid"] = asdict(grid)
    key = _cache_key(parts_key)
    folder = cache_dir() / f"{Path(str(source)).name.replace(':', '_')}-{key}"
    folder.mkdir(parents=True, exist_ok=True)
    parts = []
    world_ready = False
    n_shards = -(-n_frames // cfg.shard_size)
    for s in range(n_shards):
        n = min(cfg.shard_size, n_frames - s * cfg.shard_size)
        path = folder / f"shard{s:04d}_n{n}.npz"
        if not path.exists():
            if not world_ready:  # load and cut the world once, and only when a shard must be generated
                world = load_world(source) if world is None else world
                world = segment_world(world, segments) if segments is not None else world
                world = style_world(world, style) if style is not None else world
                world_ready = True
            rng = np.random.default_rng([seed, s])
            generate_frames(world, n, rng, cfg, grid=grid, randomization=randomization).to_npz(path)
            if progress:
                print(f"[dataset] {source}: shard {s + 1}/{n_shards} ({n} frames) -> {path}", flush=True)
        parts.append(BaseFrames.from_npz(path))
    return BaseFrames.concat(parts)


def build_split(split: str, n_frames: int, seed: int, bias: str = "train", cfg: DatasetConfig = DatasetConfig(),
                progress: bool = False, grid: BEVGrid = DEFAULT_GRID) -> FrameSet:
    """The train split (OSM + procedural worlds) or the val split (the real maps), with its bias rule.

    bias: "train" (topology type drawn per sample and epoch) or one of EVAL_BIASES; grid: the BEV grid.
    """
    if split == "train":
        names = list(cfg.train_worlds)
        weights = np.asarray(cfg.train_world_weights, np.float64)
        counts = _split_counts(n_frames, weights)
        parts = []
        for name, n in zip(names, counts):
            if n == 0:
                continue
            if name == "procedural":
                worlds = procedural_worlds(cfg)
                for k, m in enumerate(_split_counts(n, np.ones(len(worlds)))):
                    if m:
                        parts.append(cached_frames(f"procedural:{k}", m, seed, cfg, worlds[k], progress, grid,
                                                   cfg.train_segments, cfg.train_style, cfg.sensor_randomization))
            else:
                parts.append(cached_frames(name, n, seed, cfg, None, progress, grid, cfg.train_segments,
                                           cfg.train_style, cfg.sensor_randomization))
    elif split == "val":
        maps = validation_maps()
        counts = _split_counts(n_frames, np.ones(len(maps)))
        parts = [cached_frames(m, n, seed, cfg, None, progress, grid) for m, n in zip(maps, counts) if n]
    else:
        raise ValueError(f"unknown split {split!r}; expected 'train' or 'val'")
    return FrameSet(BaseFrames.concat(parts), bias, seed, cfg, grid)


def _split_counts(n: int, weights: np.ndarray) -> list[int]:
    """n split by weights into integers that sum to n (largest remainders)."""
    raw = n * weights / weights.sum()
    out = np.floor(raw).astype(int)
    for k in np.argsort(-(raw - out), kind="stable")[: n - out.sum()]:
        out[k] += 1
    return out.tolist()


# ---------------------------------------------------------------- samples and batches


def nightly_kind(rng: np.random.Generator, mix: NightlyPriorMix) -> str:
    """One draw of the nightly mix: "clean", "local" or "topology"."""
    u = rng.random()
    return "clean" if u < mix.clean else "local" if u < mix.clean + mix.local else "topology"


def make_prior(true_vectors: list[tuple[int, np.ndarray]], bias: str, rng: np.random.Generator,
               cfg: DatasetConfig = DatasetConfig(), kind: str | None = None) -> list[tuple[int, np.ndarray]]:
    """The prior vectors of one frame for a bias set ("train" draws a topology type; with the nightly mix,
    `kind` is the mix's draw when the caller has made it)."""
    if bias == "none":
        return []
    if not true_vectors:
        return []
    if bias == "train" and cfg.prior_mix == "nightly":
        kind = nightly_kind(rng, cfg.nightly) if kind is None else kind
        if kind == "clean":
            return [(c, np.asarray(p, np.float64).copy()) for c, p in true_vectors]
        if kind == "local":
            prior, _ = local_prior(true_vectors, rng, cfg.nightly.local_changes)
            return [(c, p) for c, p in prior if len(p) >= 2]
        kind = cfg.train_biases[int(rng.integers(len(cfg.train_biases)))]
    elif bias == "train":
        kind = cfg.train_biases[int(rng.integers(len(cfg.train_biases)))]
    elif bias == "mixed":
        kind = TOPOLOGY_BIASES[int(rng.integers(len(TOPOLOGY_BIASES)))]
    elif bias == "clean":
        kind = "none"
    elif bias in TOPOLOGY_BIASES or bias == "rotation":
        kind = bias
    else:
        raise ValueError(f"unknown bias {bias!r}; expected 'train' or one of {', '.join(EVAL_BIASES)}")
    prior, _ = biased_prior(true_vectors, kind, cfg.bias_ratio, rng)
    return [(c, p) for c, p in prior if len(p) >= 2]


def draw_inputs(frames: BaseFrames, i: int, bias: str, rng: np.random.Generator, cfg: DatasetConfig = DatasetConfig(),
                grid: BEVGrid = DEFAULT_GRID
                ) -> tuple[list[tuple[int, np.ndarray]], list[tuple[int, np.ndarray]] | None, np.ndarray | None,
                           tuple[bool, bool] | None]:
    """Frame i's prior, and where the draw changes the WORLD instead (a nightly local change on the world
    side, `NightlyPriorMix.world_side`), the changed world's vectors and its sensor frame (3, H, W) rendered
    at the frame's pose, and whether that frame shows paint and marks its kerbs ((paint, kerb) bools);
    (prior, None, None, None) otherwise. The prior of a
    world-side frame is the frame's true map, the map as it was before the road changed."""
    true = frames.true_vectors(i)
    kind = None
    if bias == "train" and cfg.prior_mix == "nightly" and true:
        mix = cfg.nightly
        kind = nightly_kind(rng, mix)
        if kind == "local" and mix.world_side > 0 and rng.random() < mix.world_side:
            world, dashed, records = local_world(true, frames.true_dashed(i), rng, mix.local_changes)
            keep = [k for k, (_, p) in enumerate(world) if len(p) >= 2]
            world, dashed = [world[k] for k in keep], [dashed[k] for k in keep]
            if records:
                rnd = cfg.sensor_randomization
                scfg = draw_sensor(rng, SensorConfig(), rnd) if rnd is not None else SensorConfig()
                sensor = render_frame(world, rng, scfg, pose=tuple(frames.poses[i]), dashed=dashed, grid=grid)
                return true, world, sensor, (paint_seen(scfg), kerb_seen(scfg))
            return true, None, None, None  # no site for any change in this frame: a clean prior
    return make_prior(true, bias, rng, cfg, kind), None, None, None


def make_sample(frames: BaseFrames, i: int, prior: list[tuple[int, np.ndarray]], cfg: DatasetConfig = DatasetConfig(),
                grid: BEVGrid = DEFAULT_GRID, capacity: int | None = None,
                truth: list[tuple[int, np.ndarray]] | None = None, sensor: np.ndarray | None = None,
                seen: tuple[bool, bool] | None = None) -> dict:
    """Frame i with a prior -> numpy arrays of one sample (model tensor interface, no batch axis).

    capacity: prior instance slots (default cfg.max_prior, the network's N; evaluation sets use
    cfg.eval_prior_capacity). truth / sensor / seen: a changed world's vectors, sensor frame (3, H, W) and
    (paint, kerb) flags in place of the frame's own (`draw_inputs`)."""
    truth = frames.true_vectors(i) if truth is None else truth
    n_slots = cfg.max_prior if capacity is None else capacity
    raster_prior = prior  # M_R shows every prior vector in range: a raster has no instance limit
    prior = nearest_first(prior, cfg.max_prior, n_slots)  # the vector prior (DPQG tokens, anchors)
    pp = np.zeros((n_slots, cfg.num_points, 2), np.float32)  # (N_slots, M, 2) normalised
    pc = np.zeros(n_slots, np.int64)
    pv = np.zeros(n_slots, bool)
    for k, (c, p) in enumerate(prior):
        pp[k] = np.clip(grid.normalize(_to_n_points(p, cfg.num_points)), 0.0, 1.0)
        pc[k], pv[k] = c, True
    return {
        "sensor": (frames.sensor[i] if sensor is None else sensor).astype(np.float32),  # (3, H, W)
        "prior_pts": pp, "prior_cls": pc, "prior_valid": pv,
        "prior_raster": rasterize(raster_prior, grid).astype(np.float32),  # (3, H, W)
        "gt_raster": rasterize(truth, grid).astype(np.float32),  # (3, H, W)
        "gt_labels": np.asarray([c for c, _ in truth], np.int64),  # (K,)
        "paint_seen": np.asarray(bool(frames.paint_seen[i]) if seen is None else seen[0]),  # () bool
        "kerb_seen": np.asarray(bool(frames.kerb_seen[i]) if seen is None else seen[1]),  # () bool
        "gt_pts": (np.stack([grid.normalize(p) for _, p in truth]).astype(np.float32)
                   if truth else np.zeros((0, cfg.num_points, 2), np.float32)),  # (K, 20, 2)
    }


def _to_n_points(p: np.ndarray, n: int) -> np.ndarray:
    from models.bev import resample_polyline

    return p if len(p) == n else resample_polyline(p, n)


# keys that only some samples carry (PGMapNet's sd_raster (1, H, W), memory_raster (3, H, W) and its anchors
# anchor_pts (A, P, 2), anchor_cls (A,), anchor_valid (A,), computed at batch time by changedet.synth.pg_inputs);
# stacked when every sample has them
OPTIONAL_KEYS: tuple[str, ...] = ("sd_raster", "memory_raster", "paint_seen", "kerb_seen") + ANCHOR_KEYS


def collate(samples: list[dict]) -> dict:
    """Samples -> the model's batch dict (stacked tensors + the ragged "gt" list)."""
    keys = ("sensor", "prior_pts", "prior_cls", "prior_valid", "prior_raster", "gt_raster")
    keys += tuple(k for k in OPTIONAL_KEYS if all(k in s for s in samples))
    batch = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in keys}
    batch["gt"] = [{"labels": torch.from_numpy(s["gt_labels"]), "pts": torch.from_numpy(s["gt_pts"])} for s in samples]
    return batch


@dataclass
class FrameSet:
    """Base frames plus a bias rule: the samples of one split / evaluation set."""

    frames: BaseFrames
    bias: str  # "train" or one of EVAL_BIASES
    seed: int
    cfg: DatasetConfig = field(default_factory=DatasetConfig)
    grid: BEVGrid = DEFAULT_GRID  # the frames' BEV grid (PGMapNet's 100 m x 50 m range uses another)

    def __len__(self) -> int:
        return len(self.frames)

    def _rng(self, i: int, epoch: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, epoch, i, EVAL_BIASES.index(self.bias) if self.bias in EVAL_BIASES else 99])

    def prior(self, i: int, epoch: int = 0) -> list[tuple[int, np.ndarray]]:
        """The seeded prior of frame i (a fresh draw per epoch in training)."""
        return draw_inputs(self.frames, i, self.bias, self._rng(i, epoch), self.cfg, self.grid)[0]

    def sample(self, i: int, epoch: int = 0) -> dict:
        capacity = self.cfg.max_prior if self.bias == "train" else self.cfg.eval_prior_capacity
        prior, truth, sensor, seen = draw_inputs(self.frames, i, self.bias, self._rng(i, epoch), self.cfg, self.grid)
        return make_sample(self.frames, i, prior, self.cfg, self.grid, capacity, truth, sensor, seen)

    def batches(self, batch_size: int, shuffle: bool, epoch: int = 0) -> Iterator[dict]:
        """One pass over the set as collated batches (shuffled by (seed, epoch) when asked)."""
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self)) if shuffle else np.arange(len(self))
        for a in range(0, len(order), batch_size):
            yield collate([self.sample(int(i), epoch) for i in order[a : a + batch_size]])

    def forever(self, batch_size: int, start_batch: int = 0) -> Iterator[dict]:
        """Shuffled full batches epoch after epoch (fresh priors each epoch), from batch `start_batch` on.

        Batch b is always the same (epoch b // per_epoch, its slot in that epoch's permutation), so a
        resumed training run continues with exactly the batches it would have seen."""
        per_epoch = len(self) // batch_size
        if per_epoch == 0:
            raise ValueError(f"{len(self)} frames cannot fill one batch of {batch_size}")
        b = start_batch
        while True:
            epoch, slot = divmod(b, per_epoch)
            order = np.random.default_rng([self.seed, epoch]).permutation(len(self))
            idx = order[slot * batch_size : (slot + 1) * batch_size]
            yield collate([self.sample(int(i), epoch) for i in idx])
            b += 1


__all__ = [
    "EVAL_BIASES", "TRAIN_WORLDS", "BaseFrames", "DatasetConfig", "FrameSet", "build_split", "cached_frames",
    "collate", "draw_inputs", "generate_frames", "load_world", "make_prior", "make_sample", "nightly_kind",
    "validation_maps",
]
