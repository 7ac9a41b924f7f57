"""The temporary Prefect server dies with the process that started it (issue 29: no orphan after `kill -9`).

A flow run with no server configured starts Prefect's temporary server as a child process
(`prefect.server.api.server.SubprocessASGIServer._run_uvicorn_command`: `python -m uvicorn ... create_app`).
Prefect stops it from an `atexit` hook, which never runs when the parent is killed with SIGKILL, so the
server (and its SQLite database under PREFECT_HOME) was left running. `guard_temporary_server()` makes that
child start through this module instead (`python -m flows.server_guard --parent PID -- <uvicorn args>`):
a daemon thread polls the parent's pid and, when the child has been re-parented (the parent is gone),
stops uvicorn with SIGTERM and exits hard after a grace period; then uvicorn runs in this same process,
so Prefect's own `terminate()` / exit-code checks (3: port taken) see what they always saw.

Why a watchdog and not PR_SET_PDEATHSIG: the death signal fires when the *thread* that forked the child
exits, and Prefect starts the server from whichever thread first asks for a client (a flow thread, its
events worker), so a signal tied to that thread could stop a server the run still needs. Polling the
parent pid works for any thread and any platform with `os.getppid`.
"""

from __future__ import annotations

import argparse
import os
import runpy
import signal
import subprocess
import sys
import threading
import time
import types
from dataclasses import dataclass
from pathlib import Path

UVICORN = ("-m", "uvicorn")  # how Prefect's temporary server is launched: [sys.executable, "-m", "uvicorn", ...]
GUARD_MODULE = "flows.server_guard"
PROJECT_ROOT = Path(__file__).resolve().parent.parent  # the folder holding `flows/` (put on the child's path)


@dataclass(frozen=True)
class GuardConfig:
    # How often the server checks that its parent lives: a kill -9 leaves the server at most this long
    # (plus the grace below); a getppid() call every half second costs nothing.
    poll_s: float = 0.5
    # After SIGTERM, how long uvicorn may take to shut down before the process exits hard (Prefect's own
    # stop() waits 5 s before kill()).
    grace_s: float = 5.0


# ---------------------------------------------------------------- the child: uvicorn with a watchdog


def _watch(parent: int, cfg: GuardConfig) -> None:
    while os.getppid() == parent:
        time.sleep(cfg.poll_s)
    os.kill(os.getpid(), signal.SIGTERM)  # uvicorn's graceful shutdown
    time.sleep(cfg.grace_s)
    os._exit(1)


def main(argv: list[str] | None = None, cfg: GuardConfig = GuardConfig()) -> None:
    """`python -m flows.server_guard --parent PID -- ARGS`: run `python -m uvicorn ARGS` in this process and
    stop it when PID is no longer this process's parent."""
    ap = argparse.ArgumentParser(prog=f"python -m {GUARD_MODULE}")
    ap.add_argument("--parent", type=int, required=True)
    ap.add_argument("uvicorn_args", nargs=argparse.REMAINDER)
    ns = ap.parse_args(argv)
    args = ns.uvicorn_args[1:] if ns.uvicorn_args[:1] == ["--"] else ns.uvicorn_args
    if os.getppid() != ns.parent:
        sys.exit(1)  # the parent died before the server started
    threading.Thread(target=_watch, args=(ns.parent, cfg), daemon=True, name="parent-watchdog").start()
    sys.argv = ["uvicorn", *args]
    runpy.run_module("uvicorn", run_name="__main__", alter_sys=True)


# ---------------------------------------------------------------- the parent: start the server guarded


def guarded_args(args: list[str], parent: int) -> list[str]:
    """Prefect's uvicorn command line -> the same server started through this module (other commands
    unchanged)."""
    if len(args) >= 3 and tuple(args[1:3]) == UVICORN:
        return [args[0], "-m", GUARD_MODULE, "--parent", str(parent), "--", *args[3:]]
    return list(args)


def _with_project_on_path(env: dict | None) -> dict:
    env = dict(os.environ if env is None else env)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(PROJECT_ROOT), env.get("PYTHONPATH", "")) if p)
    return env


class _GuardedSubprocess(types.ModuleType):
    """`subprocess` as Prefect's server module sees it: the same, except that Popen of the uvicorn server
    goes through the guard."""

    def __init__(self) -> None:
        super().__init__("subprocess")
        self._changedet_guard = True

    def __getattr__(self, name: str):
        return getattr(subprocess, name)

    @staticmethod
    def Popen(args, *a, **kw):
        if isinstance(args, (list, tuple)):
            new = guarded_args(list(args), os.getpid())
            if new != list(args):
                args, kw["env"] = new, _with_project_on_path(kw.get("env"))
        return subprocess.Popen(args, *a, **kw)


def guard_temporary_server() -> bool:
    """Make the temporary server that Prefect starts from now on die with this process. Only where no server
    is configured (PREFECT_API_URL unset: a standing server is not ours to stop). True when the guard is in
    place."""
    from prefect.settings import PREFECT_API_URL

    if PREFECT_API_URL.value():
        return False
    import prefect.server.api.server as server_module

    if not getattr(server_module.subprocess, "_changedet_guard", False):
        server_module.subprocess = _GuardedSubprocess()
    return True


if __name__ == "__main__":
    main()
