"""The mix of real-world change types and their sizes, with a default taken from TbV.

TbV (Lambert & Hays, "Trust, but Verify", NeurIPS 2021) annotates real map changes; its validation
split (`../shared/data/tbv/tbv_val_split_annotations.json`) has 147 lane-geometry changes, 46 crosswalk
deletions and 20 crosswalk insertions. `default_mix()` counts them from the file when it is present
and falls back to `TBV_FALLBACK_COUNTS` (the same published numbers) when it is not. The other
operator types (Syn-D-Maps topology changes, divider deletion, dashed<->solid, ...) have weight 0 in
the default and can be given weight in a custom `ChangeMix`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from changedet.paths import shared_data_dir

# Change types (names of ChangeRecord.change_type); the three TbV ones use TbV's own names.
LANE_GEOMETRY_CHANGE = "lane_geometry_change"
DELETE_CROSSWALK = "delete_crosswalk"
INSERT_CROSSWALK = "insert_crosswalk"
LANE_WIDENING = "lane_widening"
LANE_NARROWING = "lane_narrowing"
LANE_ADDITION = "lane_addition"
LANE_REDUCTION = "lane_reduction"
ROTATION = "rotation"
TRANSLATION = "translation"
LOCAL_WARP = "local_warp"
DELETE_DIVIDER = "delete_divider"
DASHED_SOLID = "dashed_solid"
CHANGE_TYPES: tuple[str, ...] = (
    LANE_GEOMETRY_CHANGE, DELETE_CROSSWALK, INSERT_CROSSWALK, LANE_WIDENING, LANE_NARROWING, LANE_ADDITION,
    LANE_REDUCTION, ROTATION, TRANSLATION, LOCAL_WARP, DELETE_DIVIDER, DASHED_SOLID,
)
TBV_TYPES: tuple[str, ...] = (LANE_GEOMETRY_CHANGE, DELETE_CROSSWALK, INSERT_CROSSWALK)

# Published counts of the TbV validation split (the shared data README and the file agree).
TBV_FALLBACK_COUNTS: dict[str, int] = {LANE_GEOMETRY_CHANGE: 147, DELETE_CROSSWALK: 46, INSERT_CROSSWALK: 20}
TBV_RELATIVE_PATH = Path("tbv") / "tbv_val_split_annotations.json"


@dataclass(frozen=True)
class ChangeSizes:
    """How big a world change is; defaults from issue 3 and typical TbV change extents."""

    site_length_m: float = 20.0  # full-effect stretch of a local change (TbV change polygons: ~10-40 m)
    taper_m: float = 10.0  # smooth ramp on each side of the stretch (a painted taper is ~10-30 m)
    widening_factor: float = 1.2  # Syn-D-Maps / PriorMaskMap lane widening
    narrowing_factor: float = 0.8  # Syn-D-Maps / PriorMaskMap lane narrowing
    lane_shift_fraction: tuple[float, float] = (0.25, 0.45)  # re-striping shift, x the narrower side lane
    warp_amplitude_m: float = 1.0  # local Bezier bend peak
    crosswalk_width_m: float = 4.0  # zebra width along the road (typical 3-5 m)
    crosswalk_min_spacing_m: float = 20.0  # no new crosswalk this close to an existing one
    rotation_target_fraction: float = 0.6  # Syn-D-Maps rotation: fraction of points moved more than d
    rotation_distance_m: float = 1.0  # Syn-D-Maps "medium" distance level (0.5 / 1.0 / 1.5)
    rotation_patch_radius_m: float = 20.0  # elements wholly inside this disc rotate together
    translation_m: float = 1.0  # global translation magnitude


@dataclass(frozen=True)
class ChangeMix:
    """Relative weights of change types for `apply_world_changes`, plus their sizes."""

    weights: dict[str, float]
    sizes: ChangeSizes = field(default_factory=ChangeSizes)

    def __post_init__(self):
        unknown = sorted(set(self.weights) - set(CHANGE_TYPES))
        if unknown:
            raise ValueError(f"change mix: unknown change types {unknown}; known: {', '.join(CHANGE_TYPES)}")
        if any(not np.isfinite(v) or v < 0 for v in self.weights.values()):
            raise ValueError(f"change mix: weights must be finite and >= 0, got {self.weights}")
        if sum(self.weights.values()) <= 0:
            raise ValueError("change mix: all weights are zero")

    def probabilities(self) -> dict[str, float]:
        total = float(sum(self.weights.values()))
        return {k: v / total for k, v in self.weights.items() if v > 0}

    def sample(self, rng: np.random.Generator) -> str:
        p = self.probabilities()
        types = sorted(p)
        return str(types[int(rng.choice(len(types), p=[p[t] for t in types]))])


def parse_mix(text: str, sizes: ChangeSizes = ChangeSizes()) -> ChangeMix:
    """`TYPE=WEIGHT,...` (the CLI's --mix, e.g. "lane_addition=1,delete_crosswalk=2") -> a ChangeMix;
    ValueError naming the bad item, an unknown type or a bad weight."""
    weights: dict[str, float] = {}
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        name, sep, value = item.partition("=")
        try:
            weights[name.strip()] = float(value) if sep else 1.0
        except ValueError:
            raise ValueError(f"--mix: {item!r} is not TYPE=WEIGHT (weight a number)") from None
    if not weights:
        raise ValueError(f"--mix: no change type in {text!r}; expected TYPE=WEIGHT,... of {', '.join(CHANGE_TYPES)}")
    return ChangeMix(weights, sizes)


def tbv_counts(path: str | Path) -> dict[str, int]:
    """Count change events per TbV change type in a TbV annotation file; ValueError naming the file."""
    path = Path(path)
    try:
        logs = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read TbV annotations ({exc})") from exc
    if not isinstance(logs, list):
        raise ValueError(f"{path}: expected a list of logs, got {type(logs).__name__}")
    counts = {t: 0 for t in TBV_TYPES}
    for i, log in enumerate(logs):
        events = log.get("events") if isinstance(log, dict) else None
        if not isinstance(events, list):
            raise ValueError(f"{path}: log {i} has no 'events' list")
        for j, ev in enumerate(events):
            t = ev.get("change_type") if isinstance(ev, dict) else None
            if t not in counts:
                raise ValueError(f"{path}: log {i} event {j}: unknown change_type {t!r}")
            counts[t] += 1
    return counts


def default_mix(path: str | Path | None = None, sizes: ChangeSizes = ChangeSizes()) -> ChangeMix:
    """The TbV mix: counts from the TbV file (`path`, else the shared data one) or the fallback."""
    p = Path(path) if path is not None else shared_data_dir() / TBV_RELATIVE_PATH
    counts = tbv_counts(p) if p.is_file() else dict(TBV_FALLBACK_COUNTS)
    return ChangeMix({k: float(v) for k, v in counts.items()}, sizes)


DEFAULT_MIX = ChangeMix({k: float(v) for k, v in TBV_FALLBACK_COUNTS.items()})
