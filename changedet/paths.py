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


APP_DIR_NAME = "changedet"  # the project's folder inside the user's cache directory


def user_cache_dir() -> Path:
    """The user's cache directory for the project (XDG Base Directory): $XDG_CACHE_HOME/changedet, else
    ~/.cache/changedet. A relative $XDG_CACHE_HOME is ignored, as the specification says."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".cache"
    return root / APP_DIR_NAME


def project_data_dir() -> Path:
    """The project's own working folder (caches, Prefect home, default run and demo outputs): $CHANGEDET_HOME, else
    the user cache directory (`user_cache_dir`), never the source tree. Created when missing."""
    env = os.environ.get("CHANGEDET_HOME")
    d = Path(env) if env else user_cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    return d
