"""Frame inference: one drive log -> per-frame `FrameOutputs` -> the traversal's evidence.

The frame sources share one interface, `source.frames(log, prior, context=None) -> list[FrameOutputs]`,
where `log` is a validated `changedet.frames.logs.DriveLog`, `prior` a `mapstore.window.WindowIndex` over the
region's prior map and `context` the region's `changedet.frames.pg_source.RegionContext` (SD roads and earlier
observations; only PGMapNet reads it):

* `ModelFrameSource(checkpoint)` - the shipped PriorMaskMap network. Per frame: the prior window
  around the (reported) pose in the ego frame, nearest to the ego vehicle first (the network
  examines `max_prior` = N of them per decoder pass, up to `prior_capacity`), resampled to 20 points
  and normalised, and the raster of the whole window
  (`models.bev.rasterize`); the
  sensor frame from the log; frames batched through the network; outputs are the PACE
  probabilities (softmax of `pace_logits`), the refined mask beta and the scored vectors
  (`models.priormaskmap.postprocess`, ego metres) above `score_threshold`, and what is there per cell
  (`FrameOutputs.class_probs`: sigmoid of `seg_logits`, uint8; none on the ONNX backends, which do not export
  the seg head). `InferConfig.backend` "onnx"
  (or "onnx-int8") runs the same network as a cached ONNX export through ONNX Runtime
  (`changedet.frames.fast_infer`); "torch", the default, is the reference.
* `PGFrameSource(pg_checkpoint)` (`changedet.frames.pg_source`) - the same PriorMaskMap for PACE and beta (the
  decisions), PGMapNet for the vectors (the patches). `make_source("model", "pgmapnet")` or
  `"pgmapnet:PATH"` selects it: what `changedet run --model pgmapnet[:PATH]` passes through the flow.
* `DenseFrameSource(dense_checkpoint)` (`changedet.frames.dense_source`) - the same PriorMaskMap for PACE and
  beta, the dense network (models/dense.py, the sensor alone) for the vectors and `class_probs`;
  `make_source("model", "dense")` or `"dense:PATH"` (`changedet run --model dense[:PATH]`). What each network
  reads, gives and decides is `changedet.frames.descriptions.NETWORKS`.
* `OracleFrameSource()` - `changedet.frames.oracle` on the log's ground truth (kept beside the log,
  `changedet.frames.logs.read_ground_truth`) and the same prior window: for tests, benchmarks of the
  aggregation, and `changedet run --frames oracle` on simulated logs. Its noise is seeded per log
  (from the log id), so a log gives the same evidence whichever worker processes it.

`process_log(prior, log_dir, source)` reads and validates the log (a defect is a `LogError`, which
the nightly flow quarantines), runs the source and returns the `TraversalEvidence`
(`changedet.evidence.traversal.traversal_evidence`). It writes nothing, so workers run it in parallel and the
flow, the single writer, merges what they return. `PriorSnapshot` carries one region's prior (and, by
default, its `RegionContext`) to the workers: it pickles as its elements and rows and builds its
window indexes once per process.
"""

from __future__ import annotations

import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from changedet.frames.descriptions import PRIORMASKMAP, NetworkDescription, missing_checkpoint
from changedet.frames.fast_infer import BACKENDS, file_sha256, network_for, warn_once
from changedet.frames.logs import DriveLog, LogError, read_ground_truth
from changedet.frames.outputs import FrameOutputs, FrameVector, class_probs_from_logits
from mapstore.window import WindowIndex
from models.bev import DEFAULT_GRID, NUM_POINTS, nearest_first, rasterize, resample_polyline

DEFAULT_CHECKPOINT = PRIORMASKMAP.default_checkpoint
FRAME_SOURCES = ("model", "oracle")
INFER_BACKENDS = BACKENDS  # "torch" (the reference), "onnx" and "onnx-int8" (changedet.frames.fast_infer)


class FrameSourceError(RuntimeError):
    """A frame source that cannot run (no checkpoint, no ground truth beside a log for the oracle, a
    network without PACE outputs): a setup problem, not a defect of the log, so never quarantined."""


@dataclass(frozen=True)
class InferConfig:
    batch_size: int = 16  # frames per forward pass: the tiny network at 16 x (3, 200, 100) is ~100 MB on CPU
    score_threshold: float = 0.3  # vectors scoring lower are dropped; the local map also needs >= 2 key
    #                               frames per track (changedet.evidence.traversal), so a low threshold is safe
    max_prior: int = 35  # prior instances per frame (the paper's N = 35; changedet.synth.dataset trains so)
    prior_capacity: int = 70  # prior instances passed on, nearest first: the network examines them N at a time
    num_points: int = NUM_POINTS  # points per prior vector fed to the network (20)
    torch_threads: int | None = None  # intra-op threads of the network (torch, or the ONNX Runtime session of
    #                                   backend "onnx"); None leaves the runtime's default
    backend: str = "torch"  # one of INFER_BACKENDS: "torch" (the reference), "onnx" or "onnx-int8"
    #                         (changedet.frames.fast_infer; CPU only)
    region_margin_m: float = 500.0  # a pose farther than this outside the prior map's bbox is a bad log
    coverage_gap_cells: int = 1  # a cell between lidar returns up to 2 x this many cells apart counts as observed
    #                              (`sensor_coverage`): the network reads the neighbourhood, not the one 0.3 m cell

    def __post_init__(self) -> None:
        if self.backend not in INFER_BACKENDS:
            raise ValueError(f"InferConfig.backend must be one of {', '.join(INFER_BACKENDS)}, got {self.backend!r}")


def sensor_coverage(observed: np.ndarray, gap_cells: int) -> np.ndarray:
    """(H, W) bool cells a lidar point fell in -> (H, W) bool cells the sensor covered.

    A sweep's returns thin out with range into rings and stripes with empty 0.3 m cells between them
    (about half the grid of a simulated or real sweep has a point). PACE judges a cell from its
    neighbourhood, so a cell whose gap to the next returns is at most `gap_cells` wide on each side is
    covered (a morphological closing with a (2g+1)^2 square); larger holes (the shadow behind a vehicle,
    beyond the last ring) stay unobserved. 0 returns the mask as it is."""
    if gap_cells < 0:
        raise ValueError(f"sensor_coverage: gap_cells must be >= 0, got {gap_cells}")
    observed = np.asarray(observed, dtype=bool)
    if gap_cells == 0:
        return observed
    from scipy import ndimage

    square = np.ones((2 * gap_cells + 1, 2 * gap_cells + 1), dtype=bool)
    grown = ndimage.binary_dilation(observed, structure=square)
    return ndimage.binary_erosion(grown, structure=square, border_value=1)  # the frame edge erodes nothing


class FrameSource(Protocol):
    name: str
    vectors: str  # which network (or "oracle") gives the frame vectors; recorded in the night's report
    needs_context: bool  # frames() reads a RegionContext (SD map, memory) from the PriorSnapshot

    def frames(self, log: DriveLog, prior: WindowIndex, context: Any = None) -> list[FrameOutputs]: ...


def log_seed(log_id: str, seed: int = 0) -> int:
    """A stable per-log seed (crc32 of the id, mixed with `seed`): the same whichever worker runs the log."""
    return (zlib.crc32(log_id.encode("utf-8")) ^ (seed * 0x9E3779B1)) & 0xFFFFFFFF


class OracleFrameSource:
    """`changedet.frames.oracle.OracleFrameSource` driven by the ground truth beside each log."""

    name = "oracle"
    vectors = "oracle"
    needs_context = False

    def __init__(self, config=None, seed: int = 0):
        from changedet.frames.oracle import OracleConfig

        self.config = config if config is not None else OracleConfig()
        self.seed = int(seed)

    def frames(self, log: DriveLog, prior: WindowIndex, context: Any = None) -> list[FrameOutputs]:
        from changedet.frames.oracle import OracleFrameSource as Oracle

        try:
            gt = read_ground_truth(log.path)
        except LogError as e:
            raise FrameSourceError(f"oracle frames need the ground truth beside the log: {e}") from None
        if len(gt.vectors) != len(log):
            raise FrameSourceError(f"log {log.log_id}: ground truth has {len(gt.vectors)} frames, the log {len(log)}")
        oracle = Oracle(self.config, seed=log_seed(log.log_id, self.seed))
        out = []
        for i in range(len(log)):
            pose = log.poses.pose(i)
            true_vectors = [(c, p) for c, p, _ in gt.vectors[i]]  # ego frame of the TRUE pose
            out.append(oracle.frame(pose, true_vectors, prior.query(*pose), int(log.poses.timestamp_ns[i])))
        return out


# ---------------------------------------------------------------- the model source

_MODEL_CACHE: dict[str, Any] = {}  # checkpoint path -> (model, ModelConfig), one load per process
_MODEL_SHA: dict[str, str] = {}  # checkpoint path -> sha256 of the bytes its cached model was loaded from
_MODEL_LOCK = threading.Lock()


def load_checkpoint(path: str | Path):
    """(model in eval mode, ModelConfig) from a checkpoint written by `models.train.save_weights`.

    FrameSourceError when the file is missing or unusable, or holds a network without PACE outputs."""
    path = Path(path)
    if not path.is_file():
        raise FrameSourceError(
            f"no model checkpoint at {path}; train one (`changedet train --config tiny --out {path} --minutes M`) "
            f"or, for simulated logs, use the oracle frame source (--frames oracle)")
    from models.priormaskmap import build_model
    from models.train import WrongFamilyError, load_weights

    try:
        state, cfg, _ = load_weights(path)
    except WrongFamilyError as e:
        raise FrameSourceError(f"{e}: the frames' PACE comes from PriorMaskMap (--checkpoint); a {e.family} "
                               f"network's vectors are chosen with --vectors {e.family}:{path}") from None
    except ValueError as e:
        raise FrameSourceError(str(e)) from None
    if cfg.variant != "priormaskmap":
        raise FrameSourceError(f"model checkpoint {path} is a {cfg.variant!r} network; change detection needs "
                               f"PriorMaskMap's PACE outputs (variant 'priormaskmap')")
    model = build_model(cfg)
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise FrameSourceError(f"model checkpoint {path} does not fit its config: {e}") from None
    model.eval()
    return model, cfg


def load_vector_network(path: str | Path, d: NetworkDescription, family: str, kind: str):
    """(network in eval mode, its ModelSpec) from the checkpoint `path` of the second network `d` of a frame
    source (PGMapNet, the dense net), loaded once per process and path (the cache PriorMaskMap's loads use).

    FrameSourceError when the file is missing (naming how to train one), unusable, or holds a network of another
    family than `family` (model_zoo's family name; `kind` names what it should have been)."""
    path = Path(path)
    key = f"{d.spec}:{path.resolve()}"
    with _MODEL_LOCK:
        if key in _MODEL_CACHE:
            return _MODEL_CACHE[key]
    if not path.is_file():
        raise FrameSourceError(missing_checkpoint(d, path))
    from changedet.frames.model_zoo import load_network

    try:
        model, spec, _ = load_network(path)
    except ValueError as e:
        raise FrameSourceError(str(e)) from None
    if spec.family != family:
        raise FrameSourceError(f"{path} holds a {spec.name!r} network, not {kind}; --model {d.spec}:PATH needs a "
                               f"checkpoint of `changedet train --model {d.spec}`")
    with _MODEL_LOCK:
        return _MODEL_CACHE.setdefault(key, (model, spec))


def prior_inputs(prior_vectors: list, cfg: InferConfig = InferConfig(), grid=DEFAULT_GRID) -> dict[str, np.ndarray]:
    """One frame's prior for the network from ego vectors (EgoVector-like: cls, pts (P, 2) metres).

    Returns prior_pts (N, M, 2) normalised, prior_cls (N,) int64, prior_valid (N,) bool, prior_raster
    (3, H, W) float32. The vector prior holds up to `prior_capacity` vectors, the `max_prior` nearest
    the ego vehicle first (the network examines them N at a time); the raster holds them all, so a
    prior line past the last slot is not mistaken for a missing one (as
    changedet.synth.dataset.make_sample)."""
    vecs = [(int(v.cls), np.asarray(v.pts, dtype=np.float64)) for v in prior_vectors if len(v.pts) >= 2]
    raster = rasterize(vecs, grid).astype(np.float32)  # (3, H, W)
    vecs = nearest_first(vecs, cfg.max_prior, cfg.prior_capacity)
    pts = np.zeros((cfg.prior_capacity, cfg.num_points, 2), np.float32)  # (N_slots, M, 2)
    cls = np.zeros(cfg.prior_capacity, np.int64)
    valid = np.zeros(cfg.prior_capacity, bool)
    for k, (c, p) in enumerate(vecs):
        pts[k] = np.clip(grid.normalize(resample_polyline(p, cfg.num_points)), 0.0, 1.0)
        cls[k], valid[k] = c, True
    return {"prior_pts": pts, "prior_cls": cls, "prior_valid": valid,
            "prior_raster": raster}


class ModelFrameSource:
    """The PriorMaskMap network as a frame source (CPU by default); the checkpoint loads on first use."""

    name = PRIORMASKMAP.name
    vectors = PRIORMASKMAP.vectors
    needs_context = PRIORMASKMAP.needs_context

    def __init__(self, checkpoint: str | Path | None = None, config: InferConfig = InferConfig(),
                 device: str = "cpu"):
        self.checkpoint = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        self.config = config
        self.device = device

    def check(self) -> None:
        """Load the checkpoint now (FrameSourceError when unusable): fail before any log is touched."""
        self._model()

    def _model(self):
        key = str(self.checkpoint.resolve())
        with _MODEL_LOCK:
            if key not in _MODEL_CACHE:
                digest = file_sha256(self.checkpoint) if self.checkpoint.is_file() else ""
                _MODEL_CACHE[key] = load_checkpoint(self.checkpoint)
                _MODEL_SHA[key] = digest
            model, mcfg = _MODEL_CACHE[key]
        return model.to(self.device), mcfg

    def network(self):
        """What `frames` runs on a batch dict: the torch network ("torch"), or its cached ONNX export
        (`InferConfig.backend` "onnx" / "onnx-int8", CPU only; `changedet.frames.fast_infer.network_for`)."""
        model, _ = self._model()
        backend = self.config.backend
        if backend != "torch" and self.device != "cpu":
            warn_once(f"device:{self.device}", f"inference backend {backend!r} runs on the CPU only: "
                                               f"PriorMaskMap runs on torch on {self.device}")
            backend = "torch"
        digest = _MODEL_SHA.get(str(self.checkpoint.resolve())) or file_sha256(self.checkpoint)
        return network_for(backend, model, self.checkpoint, digest, self.config.torch_threads)

    def __getstate__(self) -> dict:  # the network itself is not shipped to workers: they load the file
        return {"checkpoint": str(self.checkpoint), "config": self.config, "device": self.device}

    def __setstate__(self, s: dict) -> None:
        self.__init__(s["checkpoint"], s["config"], s["device"])

    def log_state(self, log: DriveLog, context: Any) -> Any:
        """Per-log state handed to every `batch_vectors` call of one `frames` call (here none)."""
        return None

    def batch_vectors(self, poses: list, sensor, outputs: dict, context: Any, state: Any
                      ) -> list[list[tuple[int, np.ndarray, float]]]:
        """The vectors of one batch, (cls, pts (P, 2) ego metres, score) per frame: PriorMaskMap's own decoding
        of `outputs` (sensor (B, 3, H, W) is there for sources that run a second network on it)."""
        from models.priormaskmap import postprocess

        return postprocess(outputs, self.config.score_threshold)

    def batch_perception(self, poses: list, sensor, outputs: dict, context: Any, state: Any
                         ) -> tuple[list[list[tuple[int, np.ndarray, float]]], np.ndarray | None]:
        """What the road looks like in one batch: the vectors (`batch_vectors`) and the per-cell class
        probabilities (B, 3, H, W) uint8 (`class_probs_from_logits` of PriorMaskMap's `seg_logits`; None on
        the ONNX backends, which do not export the seg head). A source with its own perception network
        (changedet.frames.dense_source) gives both from it."""
        seg = outputs.get("seg_logits")  # (B, 3, H, W)
        classes = class_probs_from_logits(seg) if seg is not None else None
        return self.batch_vectors(poses, sensor, outputs, context, state), classes

    def frames(self, log: DriveLog, prior: WindowIndex, context: Any = None) -> list[FrameOutputs]:
        import torch

        cfg = self.config
        if cfg.torch_threads is not None:
            torch.set_num_threads(cfg.torch_threads)
        _, mcfg = self._model()
        network = self.network()
        if log.sensor.shape[1] != mcfg.sensor_channels:
            raise LogError(f"log {log.log_id}: {log.sensor.shape[1]} sensor channels, the network takes "
                           f"{mcfg.sensor_channels}")
        state = self.log_state(log, context)
        out: list[FrameOutputs] = []
        for a in range(0, len(log), cfg.batch_size):
            idx = range(a, min(a + cfg.batch_size, len(log)))
            poses = [log.poses.pose(i) for i in idx]
            priors = [prior_inputs(prior.query(*p), cfg) for p in poses]
            batch = {"sensor": torch.from_numpy(np.stack([log.frame(i) for i in idx])).to(self.device)}  # (B, 3, H, W)
            for k in ("prior_pts", "prior_cls", "prior_valid", "prior_raster"):
                batch[k] = torch.from_numpy(np.stack([p[k] for p in priors])).to(self.device)
            with torch.inference_mode():
                res = network(batch)
                probs = res["pace_logits"].float().softmax(dim=1).cpu().numpy()  # (B, 3, H, W)
                beta = res["beta"].float().cpu().numpy()[:, 0]  # (B, H, W)
                dets, classes = self.batch_perception(poses, batch["sensor"], res, context, state)  # classes (B, 3, H, W)
            for j, i in enumerate(idx):
                out.append(FrameOutputs(
                    pose=poses[j], pace_probs=np.ascontiguousarray(probs[j], dtype=np.float32),
                    observed=sensor_coverage(log.observed_mask(i), cfg.coverage_gap_cells),
                    prior_occupied=priors[j]["prior_raster"].any(axis=0),
                    beta=beta[j].astype(np.float32),
                    vectors=[FrameVector(cls=c, pts=p, score=s) for c, p, s in dets[j]],
                    timestamp_ns=int(log.poses.timestamp_ns[i]),
                    class_probs=None if classes is None else classes[j]))
        return out


__all__ = ["DEFAULT_CHECKPOINT", "FRAME_SOURCES", "INFER_BACKENDS", "FrameSource", "FrameSourceError", "InferConfig",
           "ModelFrameSource", "OracleFrameSource", "load_checkpoint", "load_vector_network", "log_seed", "prior_inputs", "sensor_coverage"]
