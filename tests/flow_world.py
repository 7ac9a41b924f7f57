"""A small simulated fleet scenario for the flow tests, built once per test session.

The procedural junction world stored as the prior (region "proc"), two world changes (a deleted
crosswalk and a lane-geometry change), seven 16 s drives in one night: six over the change sites
(three each, the minimum for a `changed` tile) and one random route. The pristine store (prior
only) is kept so every test starts from a copy of it."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from changedet.frames.logs import GT_SUFFIX
from changedet.synth.drives import DriveConfig
from changedet.synth.mix import ChangeMix
from changedet.synth.procedural import procedural_world
from changedet.synth.simulate import SimulateConfig, simulate
from mapstore.crs import tmerc_region
from mapstore.importers import ImportResult
from mapstore.store import MapStore

REGION = "proc"
SIM = SimulateConfig(n_changes=2, n_drives=7, nights=1, seed=3, changed_share=0.86,
                     mix=ChangeMix({"delete_crosswalk": 1.0, "lane_geometry_change": 1.0}),
                     drive=DriveConfig(duration_s=16.0))


# every table the flow writes, with the columns that carry wall-clock time left out
TABLES = {
    "logs": "log_id, region, status, reason, frames, checksum",
    "cell_evidence": "tile_id, cell, traversals, sum_rel, sum_err, sum_empty, last_seen",
    "tile_traversals": "tile_id, log_id, cells_observed, prior_occupied, err_mass, rel_mass, observed_at",
    "tile_state": "tile_id, state, posterior, support, last_seen",
    "observations": "obs_id, log_id, cls, wkb, score, tile_id",
    "patches": "patch_id, status, tiles, ops, provenance, confidence, reasons, applied_version",
    "map_versions": "version, kind, note, parent_version",
    "elements": "element_id, cls, wkb, version_added, version_retired, content_hash",
}


def snapshot(db: Path) -> dict[str, list]:
    """Every table the flow writes, sorted, without wall-clock columns (stores compare equal by this)."""
    with MapStore.open(db, read_only=True) as st:
        return {t: st.con.execute(f"SELECT {c} FROM {t} ORDER BY ALL").fetchall() for t, c in TABLES.items()}


@dataclass(frozen=True)
class FlowWorld:
    root: Path

    @property
    def prior_db(self) -> Path:
        return self.root / "prior.duckdb"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    def copy(self, dest: Path, logs: list[str] | None = None) -> tuple[Path, Path]:
        """A fresh store (prior only) and a copy of the logs (all, or the named ones) with their truth."""
        dest.mkdir(parents=True, exist_ok=True)
        db = dest / "store.duckdb"
        shutil.copyfile(self.prior_db, db)
        out = dest / "logs"
        names = logs or sorted(p.name for p in self.logs.iterdir() if p.is_dir())
        gt_src, gt_dst = self.logs.with_name("logs" + GT_SUFFIX), dest / ("logs" + GT_SUFFIX)
        for n in names:
            shutil.copytree(self.logs / n, out / n)
            shutil.copytree(gt_src / n, gt_dst / n)
        for f in gt_src.iterdir():  # the scenario-level truth (scenario.json, true world)
            if f.is_file():
                shutil.copyfile(f, gt_dst / f.name)
        return db, out


def build_flow_world(root: Path) -> FlowWorld:
    """Build (or reuse, within one session) the scenario under `root`."""
    fw = FlowWorld(root)
    if (root / "READY").exists():
        return fw
    root.mkdir(parents=True, exist_ok=True)
    w = procedural_world()
    with MapStore.open(fw.prior_db) as st:
        st.import_result(ImportResult(tmerc_region(REGION, 24.94, 60.17), w.elements, w.lanes, source="procedural"))
        simulate(st, REGION, fw.logs, SIM)
    (root / "READY").touch()
    return fw
