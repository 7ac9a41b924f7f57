"""Where the project finds the real shared data and keeps its own working data."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """The real maps and logs: $CHANGEDET_DATA, else ../shared/data beside the project."""
    env = os.environ.get("CHANGEDET_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


def remove_outputs(out: Path, names: list[str]) -> None:
    """Delete the files and folders `names` under `out` that an earlier run left (missing ones are fine)."""
    for n in names:
        p = Path(out) / n
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def project_data_dir() -> Path:
    """The project's own working folder (stores, Prefect home, outputs): $CHANGEDET_HOME or ./data."""
    d = Path(os.environ.get("CHANGEDET_HOME", ROOT / "data"))
    d.mkdir(parents=True, exist_ok=True)
    return d
