"""PGMapNet as the vector source of frame inference: decisions from PriorMaskMap, vectors from PGMapNet.

`PGFrameSource` is a `changedet.frames.network.ModelFrameSource` (the shipped PriorMaskMap, whose PACE
probabilities and refined mask beta drive the evidence and the tile decisions) whose per-frame vectors,
the ones `changedet.evidence.traversal.local_map` merges into the traversal's local map and `changedet.patches.build`
fuses into patches, come from a PGMapNet checkpoint instead of PriorMaskMap's own decoder.

PGMapNet reads two rasters beside the sensor frame (models/pgmapnet.py), made here per frame on the
network's own grid (`changedet.frames.model_zoo.network_grid`) from the region's `RegionContext`:

* ``sd_raster (1, H, W)``: the region's SD road layer (the store's ``sd_roads``, e.g. OSM ways). An
  HD-only region (AV2, Lanelet2, procedural imports have no SD layer) gets one derived from its lane
  graph (`changedet.synth.sdmap.derive_sd_roads`) without the simulated GPS error: that error is a
  training augmentation, at inference the derived map is the best stand-in for OSM there is. A region
  with neither has an empty SD raster.
* ``memory_raster (3, H, W)``: the global map memory, i.e. what the fleet predicted here before: the
  store's ``observations`` (one local map per ingested drive log) around the pose, in the ego frame,
  drawn one channel per class as the training simulation draws them
  (`changedet.synth.pg_inputs.simulated_memory`). Zeros where nothing was observed yet. In a region
  with no HD map but the fleet's (`MapStore.is_bootstrap`, changedet.patches.bootstrap) the memory is
  that map: the fused, vetted vectors of the earlier nights, one copy of each element as in training.
* anchors, for an anchored PGMapNet (``use_anchors``): ``anchor_pts (A, P, 2)``, ``anchor_cls (A,)``,
  ``anchor_valid (A,)`` with A = the network's ``num_anchors``: the same observations around the pose as
  vectors first, then the SD roads (the store's or the derived ones) offset into candidate boundaries
  and dividers (`changedet.synth.sd_anchors`), as the training data makes them.

`RegionContext` is read once per region by `changedet.frames.snapshot.PriorSnapshot.from_store` (the flow is the
store's single writer, so workers cannot open the store themselves) and travels to the workers inside
the snapshot: it pickles as its rows and builds its window indexes (and a derived SD map) lazily, once
per process, like the snapshot's prior index. The networks are not pickled either: a worker loads both
checkpoints from their files on first use.

Temporal fusion (paper configs, ``use_temporal``) is fed: frames of one log run in order, each with the
previous frame's BEV features and the ego motion between the two poses.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely

import sql as sql_files
from changedet.frames.descriptions import PGMAPNET, parse_spec
from changedet.frames.logs import DriveLog, LogError
from changedet.frames.network import FrameSourceError, InferConfig, ModelFrameSource, load_vector_network
from changedet.synth.pg_inputs import PGInputConfig
from changedet.synth.sd_anchors import AnchorConfig, anchor_arrays, sd_anchor_elements, window_vectors
from changedet.synth.sdmap import NO_OFFSET, SDMapConfig, map_sd_roads
from mapstore.elements import DIVIDER, Lane, MapElement, SDRoad
from mapstore.window import WindowIndex
from models.bev import DEFAULT_GRID, BEVGrid, rasterize

DEFAULT_PG_CHECKPOINT = PGMAPNET.default_checkpoint
PG_SPEC = PGMAPNET.spec  # `--model pgmapnet` or `--model pgmapnet:PATH` on the command line
SD_SOURCES = ("store", "derived", "none")


@dataclass(frozen=True)
class PGSourceConfig:
    """How PGMapNet's inputs are made at inference (defaults follow its training inputs)."""

    sd_line_px: int = PGInputConfig().sd_line_px  # SD centrelines drawn as training draws them (2 cells)
    sd_seed: int = PGInputConfig().sd_seed  # seed of a derived SD map (as changedet.synth.pg_inputs.SDLayer)
    sd_derive: SDMapConfig = NO_OFFSET  # HD-only regions: derived SD roads without the GPS-error augmentation
    memory_min_score: float = 0.0  # observations scoring lower stay out of the memory (0: all of them;
    #                                the local map already keeps only tracks seen in >= 2 key frames)
    anchors: AnchorConfig = PGInputConfig().anchors  # SD anchors made as in training (lane width, pieces)


def parse_pg_spec(value: str | Path | None) -> Path | None:
    """'pgmapnet' -> the default PGMapNet checkpoint, 'pgmapnet:PATH' -> PATH, anything else -> None
    (`changedet.frames.descriptions.parse_spec` for PGMapNet only)."""
    parsed = parse_spec(value)
    return parsed[1] if parsed is not None and parsed[0] is PGMAPNET else None


# ---------------------------------------------------------------- the region's SD layer and memory


class RegionContext:
    """One region's SD roads (or the lanes to derive them from) and its observations, region frame."""

    def __init__(self, region: str, sd_roads: list[SDRoad], lanes: list[Lane], observations: list[MapElement],
                 config: PGSourceConfig = PGSourceConfig()):
        self.region = region
        self.sd_roads = list(sd_roads)  # the store's SD layer; empty for an HD-only region
        self.lanes = list(lanes) if not sd_roads else []  # only kept to derive an SD layer from
        self.observations = list(observations)  # MapElement(id=obs_id, cls, geom, attrs={log_id, score})
        self.config = config
        self._lock = threading.Lock()
        self._roads: list[SDRoad] | None = None
        self._indexes: dict[tuple[str, float, float], WindowIndex | None] = {}

    @classmethod
    def from_store(cls, store, region: str, config: PGSourceConfig = PGSourceConfig()) -> RegionContext:
        """Read the region's SD roads (its lanes when it has none) and every observation (cheap: rows only)."""
        roads = store.sd_roads(region)
        lanes = [] if roads else store.lanes(region)
        if store.is_bootstrap(region):  # the map the nights so far made is the memory (none on the first night)
            return cls(region, roads, lanes, store.elements(region), config)
        rows = store.con.execute(sql_files.query("pg_memory_observations"), {"region": region}).fetchall()
        obs = [MapElement(id=str(r[0]), cls=int(r[2]), geom=shapely.from_wkb(r[3]),
                          attrs={"log_id": r[1], "score": None if r[4] is None else float(r[4])})
               for r in rows if r[4] is None or float(r[4]) >= config.memory_min_score]
        return cls(region, roads, lanes, obs, config)

    @property
    def sd_source(self) -> str:
        """'store' (the region's SD layer), 'derived' (from its lane graph) or 'none'."""
        return "store" if self.sd_roads else ("derived" if self.lanes else "none")

    def roads(self) -> list[SDRoad]:
        """The SD roads PGMapNet sees: the store's, else derived from the lanes (once), else none."""
        with self._lock:
            if self._roads is None:
                if self.sd_roads or not self.lanes:
                    self._roads = list(self.sd_roads)
                else:
                    try:
                        self._roads = map_sd_roads(self.region, self.lanes, self.config.sd_seed, self.config.sd_derive)
                    except ValueError:  # a lane graph of turn connectors / slivers only: no road to draw
                        self._roads = []
            return self._roads

    def _index(self, what: str, grid: BEVGrid) -> WindowIndex | None:
        """what: 'sd' (road centrelines), 'sd_anchor' (their anchors) or 'memory' (the observations)."""
        key = (what, grid.x_max, grid.y_max)
        roads = self.roads() if what in ("sd", "sd_anchor") else None
        with self._lock:
            if key not in self._indexes:
                if what == "sd":
                    els = [MapElement(id=r.id, cls=DIVIDER, geom=r.geom) for r in roads]
                elif what == "sd_anchor":
                    els = sd_anchor_elements(roads, self.config.anchors)
                else:
                    els = self.observations
                self._indexes[key] = WindowIndex(els, grid.x_max, grid.y_max) if els else None
            return self._indexes[key]

    def sd_raster(self, pose: tuple[float, float, float], grid: BEVGrid) -> np.ndarray:
        """(1, H, W) float32 {0, 1}: the SD road centrelines around pose (x, y, yaw) in the ego frame."""
        out = np.zeros((1,) + grid.shape, np.float32)
        index = self._index("sd", grid)
        if index is not None:
            vecs = [(DIVIDER, v.pts) for v in index.query(*pose)]
            out[0] = rasterize(vecs, grid, thickness=self.config.sd_line_px)[DIVIDER]
        return out

    def memory_raster(self, pose: tuple[float, float, float], grid: BEVGrid) -> np.ndarray:
        """(3, H, W) float32 {0, 1}: earlier observations around pose, one channel per class (zeros: none)."""
        index = self._index("memory", grid)
        if index is None:
            return np.zeros((3,) + grid.shape, np.float32)
        return rasterize([(v.cls, v.pts) for v in index.query(*pose)], grid).astype(np.float32)

    def anchors(self, pose: tuple[float, float, float], grid: BEVGrid, slots: int, n_points: int) -> dict[str, np.ndarray]:
        """One frame's anchors (module doc): anchor_pts (slots, n_points, 2) float32 normalised, anchor_cls
        (slots,) int64, anchor_valid (slots,) bool; the observations first, then the SD candidates."""
        min_len = self.config.anchors.min_anchor_m
        memory = window_vectors(self._index("memory", grid), pose, n_points, min_len)
        sd = window_vectors(self._index("sd_anchor", grid), pose, n_points, min_len)
        return anchor_arrays(memory, sd, slots, grid, n_points)

    def __getstate__(self) -> dict:
        return {"region": self.region, "sd_roads": self.sd_roads, "lanes": self.lanes,
                "observations": self.observations, "config": self.config}

    def __setstate__(self, s: dict) -> None:
        self.__init__(s["region"], s["sd_roads"], s["lanes"], s["observations"], s["config"])


# ---------------------------------------------------------------- the PGMapNet network


def load_pg_checkpoint(path: str | Path):
    """(PGMapNet in eval mode, its BEVGrid, canonical model name) from a checkpoint (models.train.save_weights).

    FrameSourceError when the file is missing or unusable, or holds another network."""
    from changedet.frames.model_zoo import PG_BASE, network_grid

    model, spec = load_vector_network(path, PGMAPNET, PG_BASE, "PGMapNet")
    return model, network_grid(model), spec.name


def ego_motion(prev: tuple[float, float, float], cur: tuple[float, float, float]) -> np.ndarray:
    """(3,) float32 (dx, dy, dyaw): the current pose in the previous ego frame (models.pgmapnet.warp_bev)."""
    c, s = math.cos(prev[2]), math.sin(prev[2])
    dx, dy = cur[0] - prev[0], cur[1] - prev[1]
    dyaw = (cur[2] - prev[2] + math.pi) % (2.0 * math.pi) - math.pi
    return np.array([c * dx + s * dy, -s * dx + c * dy, dyaw], np.float32)


@dataclass
class _Temporal:
    """The previous frame of a log, for PGMapNet's temporal fusion."""

    bev: Any = None  # (1, C, h, w) tensor of the previous frame
    pose: tuple[float, float, float] | None = None


class PGFrameSource(ModelFrameSource):
    """PriorMaskMap for PACE and beta (decisions), PGMapNet for the vectors; both load on first use."""

    name = PGMAPNET.name
    vectors = PGMAPNET.vectors
    needs_context = PGMAPNET.needs_context  # the SD map and the memory come from the store, through the PriorSnapshot

    def __init__(self, pg_checkpoint: str | Path | None = None, checkpoint: str | Path | None = None,
                 config: InferConfig = InferConfig(), device: str = "cpu"):
        super().__init__(checkpoint, config, device)  # PriorMaskMap (default: the shipped checkpoint)
        self.pg_checkpoint = Path(pg_checkpoint) if pg_checkpoint is not None else DEFAULT_PG_CHECKPOINT

    def check(self) -> None:
        """Load both checkpoints now (FrameSourceError when unusable): fail before any log is touched."""
        self._pg()
        super().check()

    def _pg(self):
        model, grid, name = load_pg_checkpoint(self.pg_checkpoint)
        if (grid.rows, grid.cols, grid.res) != (DEFAULT_GRID.rows, DEFAULT_GRID.cols, DEFAULT_GRID.res):
            raise FrameSourceError(
                f"PGMapNet checkpoint {self.pg_checkpoint} ({name}) reads {2 * grid.x_max:g} m x {2 * grid.y_max:g} m "
                f"at {grid.res} m; the logs and PriorMaskMap's PACE are {2 * DEFAULT_GRID.x_max:g} m x "
                f"{2 * DEFAULT_GRID.y_max:g} m at {DEFAULT_GRID.res} m: train it with --range 60x30")
        return model.to(self.device), grid

    def __getstate__(self) -> dict:  # paths only: a worker loads the networks from the files
        return {**super().__getstate__(), "pg_checkpoint": str(self.pg_checkpoint)}

    def __setstate__(self, s: dict) -> None:
        self.__init__(s["pg_checkpoint"], s["checkpoint"], s["config"], s["device"])

    def log_state(self, log: DriveLog, context: RegionContext | None) -> _Temporal:
        """Checks of one log against PGMapNet, and the log's temporal state (one per `frames` call: thread-safe)."""
        if context is None:
            raise FrameSourceError(f"log {log.log_id}: PGMapNet vectors need the region's SD layer and map memory; "
                                   f"run the log with a PriorSnapshot read from the store (PriorSnapshot.from_store)")
        model, grid = self._pg()
        if log.sensor.shape[1:] != (model.cfg.sensor_channels,) + grid.shape:
            raise LogError(f"log {log.log_id}: sensor frames {tuple(log.sensor.shape[1:])}, PGMapNet takes "
                           f"{(model.cfg.sensor_channels,) + grid.shape}")
        return _Temporal()

    def batch_vectors(self, poses: list, sensor, outputs: dict, context: RegionContext | None,
                      state: _Temporal) -> list[list[tuple[int, np.ndarray, float]]]:
        """PGMapNet's (cls, pts (P, 2) ego metres, score) per frame of the batch; sensor (B, 3, H, W) tensor."""
        import torch

        from models.priormaskmap import postprocess

        model, grid = self._pg()
        sd = np.stack([context.sd_raster(p, grid) for p in poses])  # (B, 1, H, W)
        mem = np.stack([context.memory_raster(p, grid) for p in poses])  # (B, 3, H, W)
        batch = {"sensor": sensor, "sd_raster": torch.from_numpy(sd).to(self.device),
                 "memory_raster": torch.from_numpy(mem).to(self.device)}
        if model.cfg.use_anchors:
            per = [context.anchors(p, grid, model.cfg.num_anchors, model.cfg.num_points) for p in poses]
            for k in per[0] if per else ():
                batch[k] = torch.from_numpy(np.stack([a[k] for a in per])).to(self.device)  # (B, A, ...)
        thr = self.config.score_threshold
        with torch.inference_mode():
            if not model.cfg.use_temporal:
                return postprocess(model(batch), thr, grid)
            dets = []
            for j, pose in enumerate(poses):  # in log order: each frame sees the previous one's BEV
                one = {k: v[j:j + 1] for k, v in batch.items()}
                if state.bev is not None:
                    one["prev_bev"] = state.bev  # (1, C, h, w)
                    one["ego_motion"] = torch.from_numpy(ego_motion(state.pose, pose)[None]).to(self.device)  # (1, 3)
                res = model(one)
                state.bev, state.pose = res["bev"], pose
                dets.extend(postprocess(res, thr, grid))
            return dets


__all__ = [
    "DEFAULT_PG_CHECKPOINT",
    "SD_SOURCES",
    "PGFrameSource",
    "PGSourceConfig",
    "RegionContext",
    "ego_motion",
    "load_pg_checkpoint",
    "parse_pg_spec",
]
