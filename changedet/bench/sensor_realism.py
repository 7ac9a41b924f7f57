"""Real sweeps next to synthetic frames at the same pose, and what the network makes of each.

For every real sweep of the AV2 logs under a folder, `sweep_report` builds the real frame (the adapter:
the sweeps of its frame interval, motion-compensated, normalised) and renders synthetic frames at the same
pose from the same map (the log's own archive, with as many sweeps as the real frame holds), then measures
both with `changedet.sensor.stats.frame_stats`. `pace_class_shares` runs a PriorMaskMap checkpoint on a frame
with the correct prior and with the prior moved sideways (perpendicular to the ego's heading) and returns
the erroneous share of the observed prior cells: the measure of issue 28.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from changedet.sensor.av2 import LIDAR_DIR, GroundRaster, av2_frame, sweep_timestamps
from changedet.sensor.poses import read_av2_pose_table
from changedet.sensor.stats import StatsConfig, frame_stats, ground_ring_radii
from changedet.sensor.synthetic import SensorConfig, dashed_flags, render_frame

ERRONEOUS = 1  # models.pace channel order: reliable, erroneous, empty


@dataclass(frozen=True)
class RealismConfig:
    shifts_m: tuple[float, ...] = (0.0, 0.6, 1.2, 2.0)  # the prior moved this far to the ego's left
    synthetic_seeds: int = 3  # synthetic renders per sweep (their stats are averaged)
    coverage_gap_cells: int = 1  # = changedet.frames.network.InferConfig.coverage_gap_cells
    sensor: SensorConfig = SensorConfig()
    stats: StatsConfig = StatsConfig()


@dataclass
class SweepPair:
    log: str
    timestamp_ns: int
    pose: tuple[float, float, float]
    sweeps: int
    vectors: list  # the map's ego vectors at the pose (mapstore.window.EgoVector)
    real: np.ndarray  # (3, H, W)
    synthetic: list[np.ndarray]  # synthetic_seeds x (3, H, W)
    ring_radii: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the keyframe sweep's ground rings (m)
    real_stats: dict = field(default_factory=dict)
    synthetic_stats: dict = field(default_factory=dict)  # band -> stat -> mean over the seeds


def av2_sensor_logs(root: Path) -> list[Path]:
    """The AV2 log folders under `root` that hold lidar sweeps, sorted."""
    return sorted(p for p in Path(root).iterdir() if p.is_dir() and sweep_timestamps(p)) if Path(root).is_dir() else []


def log_pairs(log_dir: Path, cfg: RealismConfig = RealismConfig()) -> list[SweepPair]:
    """Every sweep of one AV2 log as a real frame and synthetic frames at its pose from the log's own map."""
    from mapstore.importers.av2 import read_av2
    from mapstore.window import WindowIndex

    elements = read_av2(log_dir).elements
    win = WindowIndex(elements)
    stamps, table, ground = sweep_timestamps(log_dir), read_av2_pose_table(log_dir), GroundRaster.from_log(log_dir)
    out = []
    for ts in stamps:
        fr = av2_frame(log_dir, ts, ground=ground, poses=table, timestamps=stamps)
        vecs = win.query(*fr.pose)
        scfg = dataclasses.replace(cfg.sensor, sweeps_per_frame=fr.sweeps)
        dashed = dashed_flags(vecs, elements)
        syn = [render_frame(vecs, np.random.default_rng(k), scfg, pose=fr.pose, dashed=dashed)
               for k in range(cfg.synthetic_seeds)]
        pair = SweepPair(log_dir.name, ts, fr.pose, fr.sweeps, vecs, fr.frame, syn,
                         ring_radii=_rings(log_dir, ts, fr, cfg.sensor))
        pair.real_stats = frame_stats(fr.frame, vecs, cfg.stats)
        per = [frame_stats(s, vecs, cfg.stats) for s in syn]
        pair.synthetic_stats = {b: {k: float(np.nanmean([p[b][k] for p in per])) for k in per[0][b]} for b in per[0]}
        out.append(pair)
    return out


def _rings(log_dir: Path, ts: int, fr, sensor: SensorConfig) -> np.ndarray:
    """The keyframe sweep's ground-ring radii (`ground_ring_radii`): its points are the last of the frame's."""
    from pyarrow import feather

    laser = feather.read_table(Path(log_dir) / LIDAR_DIR / f"{ts}.feather", columns=["laser_number"])
    laser = laser.column("laser_number").to_numpy()
    n = len(laser)
    return ground_ring_radii(fr.points[-n:], laser, fr.hag[-n:], (sensor.sensor_x_m, 0.0))


def moved(vectors: list, shift_m: float) -> list[tuple[int, np.ndarray]]:
    """Ego vectors (cls, pts) moved `shift_m` to the ego's left (+y): the prior moved sideways."""
    return [(int(v.cls), np.asarray(v.pts, np.float64) + np.array([0.0, shift_m])) for v in vectors]


def _pace_probs(model, frame: np.ndarray, vectors: list, shift_m: float) -> tuple[np.ndarray, np.ndarray]:
    """PACE on one (3, H, W) frame with the prior moved `shift_m`: ((3, H, W) probabilities, (3, H, W) prior
    raster), the prior made as the flow's frame source makes it (`changedet.frames.network.prior_inputs`)."""
    import torch

    from changedet.frames.network import InferConfig, prior_inputs
    from mapstore.window import EgoVector

    vec = [EgoVector(c, p, v.element_id) for (c, p), v in zip(moved(vectors, shift_m), vectors)]
    pi = prior_inputs(vec, InferConfig())
    batch = {"sensor": torch.from_numpy(frame[None].astype(np.float32))}
    for k in ("prior_pts", "prior_cls", "prior_valid", "prior_raster"):
        batch[k] = torch.from_numpy(pi[k][None])
    with torch.inference_mode():
        probs = model(batch)["pace_logits"].softmax(dim=1)[0].numpy()
    return probs, pi["prior_raster"]


def pace_class_shares(model, frame: np.ndarray, vectors: list,
                      cfg: RealismConfig = RealismConfig()) -> dict[float, dict[str, float]]:
    """{shift: {"all" and each class name: erroneous share of the observed prior cells}} for one (3, H, W)
    frame, PACE argmax. A class's cells are those of its raster channel (a cell where two classes meet counts
    for both); NaN where the frame observes none of them."""
    from changedet.frames.network import sensor_coverage
    from changedet.sensor.channels import observed_mask
    from mapstore.elements import CLASS_NAMES

    cover = sensor_coverage(observed_mask(frame), cfg.coverage_gap_cells)
    out = {}
    for d in cfg.shifts_m:
        probs, raster = _pace_probs(model, frame, vectors, d)
        wrong = probs.argmax(axis=0) == ERRONEOUS  # (H, W)
        masks = {"all": raster.any(axis=0)} | {name: raster[i] > 0 for i, name in enumerate(CLASS_NAMES)}
        out[d] = {k: float(wrong[m & cover].mean()) if (m & cover).any() else float("nan") for k, m in masks.items()}
    return out


def picture(pair: SweepPair, model, path: Path, cfg: RealismConfig = RealismConfig()) -> Path:
    """One PNG per sweep: rows real / synthetic; columns intensity, height, density, the prior, and PACE's
    P(erroneous) with the correct prior and with it moved 1.2 m (or the largest shift)."""
    import cv2

    shift = 1.2 if 1.2 in cfg.shifts_m else max(cfg.shifts_m)
    rows = []
    for frame in (pair.real, pair.synthetic[0]):
        tiles = [np.clip(frame[0] / 0.4, 0, 1), np.clip(frame[1] / 2.0, 0, 1), frame[2]]
        for d in (0.0, shift):
            probs, raster = _pace_probs(model, frame, pair.vectors, d)
            if d == 0.0:
                tiles.append(raster.any(axis=0).astype(np.float32))
            tiles.append(probs[ERRONEOUS])
        rows.append(np.concatenate([np.pad(t, 2, constant_values=0.5) for t in tiles], axis=1))
    img = (np.clip(np.concatenate(rows, axis=0), 0, 1) * 255).astype(np.uint8)
    img = cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path


__all__ = ["RealismConfig", "SweepPair", "av2_sensor_logs", "log_pairs", "moved", "pace_class_shares", "picture"]
