"""`--backend` of `changedet run` and `changedet bench changes` (issue 31): the ONNX path chosen from the command
line gives the reference's decisions, and a wrong choice is a usage error (exit 2) that runs nothing."""

from __future__ import annotations

import pytest

from changedet.frames import fast_infer
from changedet.frames.network import DEFAULT_CHECKPOINT, ModelFrameSource
from changedet.frames.sources import make_source
from tests.cli_run import run_cli

GEOMETRY_ATOL_M = 0.02  # issue 31: applied patches' geometry within 2 cm of the reference's


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CHANGEDET_HOME", str(tmp_path / "home"))
    monkeypatch.setattr(fast_infer, "_NETWORKS", {})


def test_make_source_passes_the_backend_on():
    src = make_source("model", None, 0, "onnx")
    assert isinstance(src, ModelFrameSource) and src.config.backend == "onnx"
    assert make_source("model").config.backend == "torch"
    with pytest.raises(ValueError, match="backend"):
        make_source("model", None, 0, "tensorrt")
    with pytest.raises(ValueError, match="runs no network"):
        make_source("oracle", None, 0, "onnx")


@pytest.mark.parametrize("args, msg", [
    (["--frames", "model", "--backend", "tensorrt"], "--backend must be one of"),
    (["--frames", "oracle", "--backend", "onnx"], "needs --frames model"),
])
def test_a_wrong_backend_is_a_usage_error(args, msg, capsys):
    code, out, err = run_cli(["bench", "changes", "--map", "procedural", "--changes", "1", *args], capsys)
    assert code == 2 and msg in err + out, (out, err)


def test_a_wrong_backend_fails_the_run_before_anything_runs(tmp_path, capsys):
    db = tmp_path / "s.duckdb"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = db.read_bytes()
    code, out, err = run_cli(["run", "--db", str(db), "--logs", str(tmp_path), "--backend", "tensorrt"], capsys)
    assert code == 2 and "--backend must be one of" in err + out
    assert db.read_bytes() == before


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="the shipped checkpoint is not in models/weights")
def test_bench_changes_on_onnx_decides_as_the_reference(tmp_path):
    pytest.importorskip("onnxruntime", reason="onnxruntime is a dependency (pyproject.toml); install the project")
    from changedet.bench.changes import ChangeBenchConfig, run_change_benchmark

    cfg = ChangeBenchConfig(random_drives_per_night=0, duration_s=8.0)
    ref, fast = (run_change_benchmark("procedural", 1, 2, seed=1, frames="model", cfg=cfg, backend=b)
                 for b in ("torch", "onnx"))
    assert list((tmp_path / "home" / "onnx").rglob("*.onnx")), "the onnx run built no export: it ran torch"
    assert fast["frames_total"] == ref["frames_total"] > 0
    assert fast["final_tile_states"] == ref["final_tile_states"]
    assert fast["patches"] == ref["patches"] and fast["current_elements"] == ref["current_elements"]
    g_ref, g_fast = ref["patch_geometry_error"], fast["patch_geometry_error"]
    assert g_fast["n"] == g_ref["n"]
    if g_ref["n"]:
        assert abs(g_fast["median_m"] - g_ref["median_m"]) <= GEOMETRY_ATOL_M
