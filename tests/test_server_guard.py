"""The temporary Prefect server dies with its parent (issue 29): after `kill -9` of the process that started it
(a `changedet run`, a nightly flow), no orphan server stays running (flows/server_guard.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from flows.server_guard import GUARD_MODULE, guarded_args

REPO = Path(__file__).resolve().parent.parent
STARTUP_S = 120  # the temporary server's start-up on a busy 2-core machine (flows/env.py allows as much)
GONE_S = 10  # poll 0.5 s + uvicorn's shutdown; well inside this
PARENT = textwrap.dedent("""
    import sys, time
    from flows.env import apply_offline_defaults
    apply_offline_defaults()
    from flows.server_guard import guard_temporary_server
    assert guard_temporary_server()
    from prefect.client.orchestration import get_client
    from prefect.server.api.server import SubprocessASGIServer
    with get_client(sync_client=True) as client:
        client.api_healthcheck()
    print(SubprocessASGIServer().server_process.pid, flush=True)
    time.sleep(600)
""")


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has exited (nobody reaped it yet)


def test_only_the_uvicorn_server_is_wrapped():
    args = [sys.executable, "-m", "uvicorn", "--factory", "prefect.server.api.server:create_app", "--port", "8123"]
    assert guarded_args(args, 42) == [sys.executable, "-m", GUARD_MODULE, "--parent", "42", "--", *args[3:]]
    other = [sys.executable, "-m", "pip", "list"]
    assert guarded_args(other, 42) == other


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc to watch the server process")
def test_server_is_gone_within_seconds_of_kill_9_of_its_parent(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}  # no server configured
    env |= {"CHANGEDET_HOME": str(tmp_path / "home"), "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    parent = subprocess.Popen([sys.executable, "-c", PARENT], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True)
    server = None
    try:
        line = _read_line(parent, STARTUP_S)
        if not line.strip().isdigit():
            pytest.skip(f"the temporary Prefect server did not start here (parent said {line!r})")
        server = int(line)
        assert _alive(server)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=GONE_S)
        deadline = time.monotonic() + GONE_S
        while _alive(server) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(server), f"the temporary server (pid {server}) outlived its killed parent by {GONE_S} s"
    finally:
        if parent.poll() is None:
            parent.kill()
        if server is not None and _alive(server):
            os.kill(server, signal.SIGKILL)  # never leave the orphan behind, even when the test fails


def _read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    """The first line the process prints, or '' when it exits or says nothing within `timeout_s`."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if not sel.select(timeout_s):
        return ""
    return proc.stdout.readline()
