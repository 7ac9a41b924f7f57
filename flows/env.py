"""Offline defaults for Prefect, applied before Prefect is imported (DESIGN.md, "Prefect").

The machines are offline: no telemetry (`DO_NOT_TRACK=1`), no server analytics
(`PREFECT_SERVER_ANALYTICS_ENABLED=false`), and Prefect's home (its SQLite database for the
temporary server, profiles, local result storage) inside the project's cache folder
(`changedet.paths.project_data_dir`: $CHANGEDET_HOME, else the user cache directory) instead of
`~/.prefect`; that folder is created first, because the temporary server needs its parent to exist.
Values already set in the environment win (a test harness, a user's standing server).
"""

from __future__ import annotations

import os
from pathlib import Path

from changedet.paths import project_data_dir

PREFECT_HOME_NAME = "prefect"  # <project data folder>/prefect
# The temporary server starts in a subprocess; on a busy 2-core machine its start-up takes well over
# Prefect's default 20 s, so allow more before giving up.
EPHEMERAL_STARTUP_TIMEOUT_S = "120"


def prefect_home() -> Path:
    return Path(os.environ.get("PREFECT_HOME") or project_data_dir() / PREFECT_HOME_NAME)


def apply_offline_defaults() -> Path:
    """Set the offline defaults where unset; returns PREFECT_HOME (created)."""
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", EPHEMERAL_STARTUP_TIMEOUT_S)
    home = prefect_home()
    home.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("PREFECT_HOME", str(home))
    return home
