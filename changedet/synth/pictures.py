"""Sample pictures of the scenario engine: per change type, prior vs truth vs the sensor frame.

For each change type, one world change is applied to a world (the procedural junction by default)
with ``changedet.synth.changes.apply_world_changes``; the ego is placed facing along the road a
little before the change (the change lies ahead), and one PNG shows, side by side in the BEV frame (car driving up):
  1. the prior (old map), elements the change removed or moved in red;
  2. the truth (new map), elements the change added or moved in red;
  3. the sensor frame rendered from the truth: intensity, 4. height above ground, 5. density.
Matplotlib with the Agg backend (no display needed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import shapely

from changedet.synth import mix as M
from changedet.synth.changes import ChangeRecord, apply_world_changes
from changedet.sensor.synthetic import (
    CH_DENSITY,
    CH_HEIGHT,
    CH_INTENSITY,
    SensorConfig,
    dashed_flags,
    render_frame,
)
from changedet.synth.world import World
from mapstore.elements import BOUNDARY, DIVIDER, MapElement
from mapstore.window import EgoVector, WindowIndex
from models.bev import DEFAULT_GRID, BEVGrid

CLASS_COLOURS = ("#d08c00", "#2b6cb0", "#222222")  # divider, ped_crossing, boundary
CHANGED_COLOUR = "#e53e3e"
# sensor panels: channel, title, colour range (paint is ~0.3-0.7, asphalt ~0.07; curbs 0.15 m), colour map
SENSOR_PANELS = ((CH_INTENSITY, "intensity", (0.0, 0.6), "inferno"), (CH_HEIGHT, "height (m)", (-0.05, 0.3), "viridis"),
                 (CH_DENSITY, "density", (0.0, 1.2), "gray"))


@dataclass(frozen=True)
class PictureConfig:
    change_types: tuple[str, ...] = M.CHANGE_TYPES  # one picture per type
    seed: int = 0
    dpi: int = 90  # 5 panels of 100 x 200 cells: ~1000 x 450 px
    panel_inches: tuple[float, float] = (2.2, 4.4)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    min_separation_m: float = 30.0  # passed to apply_world_changes (one change: unused)
    lead_m: float = 12.0  # the ego stands this far before the change, so it lies ahead, clear of the blind zone


@dataclass
class Scene:
    change_type: str
    prior: list[MapElement]
    truth: list[MapElement]
    record: ChangeRecord
    pose: tuple[float, float, float]  # ego x, y, yaw in the world frame


def _pose_at_change(truth: Sequence[MapElement], prior: Sequence[MapElement], record: ChangeRecord,
                    lead_m: float) -> tuple[float, float, float]:
    """Ego pose ``lead_m`` before the centre of the change's area, heading along the nearest line."""
    area = record.area
    if area.is_empty:
        ids = record.changed_ids
        geoms = [e.geom for e in list(truth) + list(prior) if e.id in ids]
        area = shapely.union_all(geoms) if geoms else shapely.Point(0, 0)
    c = area.centroid
    lines = [e.geom for e in truth if e.cls in (DIVIDER, BOUNDARY)]
    if not lines:
        return float(c.x), float(c.y), 0.0
    line = min(lines, key=lambda g: g.distance(c))
    s = line.project(c)
    a, b = line.interpolate(max(s - 1.0, 0.0)), line.interpolate(min(s + 1.0, line.length))
    yaw = math.atan2(b.y - a.y, b.x - a.x)
    return float(c.x) - lead_m * math.cos(yaw), float(c.y) - lead_m * math.sin(yaw), yaw


def make_scene(world: World, change_type: str, rng: np.random.Generator, min_separation_m: float = 30.0,
               lead_m: float = 12.0) -> Scene:
    """One world change of the given type applied to the world, with the ego pose at the change."""
    truth, records = apply_world_changes(world, 1, rng, mix=M.ChangeMix({change_type: 1.0}),
                                         min_separation_m=min_separation_m)
    rec = records[0]
    return Scene(change_type, list(world.elements), truth, rec, _pose_at_change(truth, world.elements, rec, lead_m))


def _draw_vectors(ax, vecs: list[EgoVector], highlight: set[str], grid: BEVGrid) -> None:
    for v in vecs:
        cr = grid.ego_to_pixel(v.pts)
        hit = v.element_id in highlight
        ax.plot(cr[:, 0], cr[:, 1], color=CHANGED_COLOUR if hit else CLASS_COLOURS[v.cls],
                lw=2.0 if hit else 1.0, zorder=3 if hit else 2)
    ax.set_xlim(0, grid.cols)
    ax.set_ylim(grid.rows, 0)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def render_scene(scene: Scene, rng: np.random.Generator, cfg: PictureConfig = PictureConfig(),
                 grid: BEVGrid = DEFAULT_GRID) -> plt.Figure:
    """The five-panel figure of one scene (prior, truth, intensity, height, density)."""
    x, y, yaw = scene.pose
    prior_v = WindowIndex(scene.prior, grid.x_max, grid.y_max).query(x, y, yaw)
    truth_v = WindowIndex(scene.truth, grid.x_max, grid.y_max).query(x, y, yaw)
    frame = render_frame(truth_v, rng, cfg.sensor, pose=scene.pose, dashed=dashed_flags(truth_v, scene.truth), grid=grid)
    rec = scene.record
    fig, axes = plt.subplots(1, 5, figsize=(cfg.panel_inches[0] * 5, cfg.panel_inches[1]))
    _draw_vectors(axes[0], prior_v, set(rec.removed) | set(rec.moved) | set(rec.attr_changed), grid)
    axes[0].set_title("prior (old map)", fontsize=9)
    _draw_vectors(axes[1], truth_v, set(rec.added) | set(rec.moved) | set(rec.attr_changed), grid)
    axes[1].set_title("truth (new map)", fontsize=9)
    for ax, (ch, title, (lo, hi), cmap) in zip(axes[2:], SENSOR_PANELS):
        ax.imshow(frame[ch], cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest")
        ax.set_title(f"sensor: {title}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{scene.change_type}  (changed elements in red; 60 m x 30 m, car drives up)", fontsize=10)
    fig.tight_layout()
    return fig


def default_world() -> World:
    """The procedural junction world (fast, no data needed)."""
    from changedet.synth.procedural import procedural_world

    return procedural_world()


def save_scenario_pictures(out_dir: Path | str, world: World | None = None,
                           cfg: PictureConfig = PictureConfig()) -> list[Path]:
    """One PNG per change type into out_dir (``<type>.png``); types that cannot apply to the world are skipped."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    world = world if world is not None else default_world()
    written: list[Path] = []
    for k, t in enumerate(cfg.change_types):
        rng = np.random.default_rng([cfg.seed, k])
        try:
            scene = make_scene(world, t, rng, cfg.min_separation_m, cfg.lead_m)
        except ValueError:  # ChangeNotApplicable: this world has no place for the type
            continue
        fig = render_scene(scene, rng, cfg)
        path = out / f"{t}.png"
        fig.savefig(path, dpi=cfg.dpi)
        plt.close(fig)
        written.append(path)
    return written
