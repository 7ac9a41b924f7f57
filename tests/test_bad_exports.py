"""Export inputs refused in one line and the command line's own promises (issue 29).

  export     a map version the region does not have (`--version 0`, one past the current), an inverted `--bbox`,
             an inverted, out-of-range or lat/lon-swapped `--wgs84-bbox`, an output folder that does not exist
             (never created): exit 1, one line, store checksum unchanged, no file written; an export that writes
             0 features warns on stderr
  usage      usage errors exit 2 (README); flags are shown as flags in help, not `--json <bool>`
  reasons    vetting reasons are never cut, in stdout or report.md
"""

from __future__ import annotations

import json

import pytest
from cli_run import run
from test_bad_inputs import REGION, checksum, one_line_error, proc_db  # noqa: F401 (fixture)

from changedet import night

# The procedural junction's region sits at lon 24.94, lat 60.17 (tests/test_bad_inputs.proc_db); its map is
# within ~100 m of that point.
LON, LAT = 24.94, 60.17
NEAR_DEG = 0.01  # ~1 km around it: covers the whole map


def _wgs84(lon: float, lat: float) -> str:
    return f"{lon - NEAR_DEG},{lat - NEAR_DEG},{lon + NEAR_DEG},{lat + NEAR_DEG}"


USAGE = 2  # a box malformed whatever the data is a usage error (exit 2); one that the data refutes fails (exit 1)
REFUSED = [
    (["--version", "0"], "has no map version 0", 1),
    (["--version", "2"], "has no map version 2", 1),
    (["--bbox", "100,0,-100,50"], "--bbox 100,0,-100,50 is inverted", USAGE),
    (["--bbox", "0,nan,10,10"], "not a finite number", USAGE),
    (["--bbox", "1,2,3"], "needs four comma-separated numbers", USAGE),
    (["--wgs84-bbox", f"{LON + 1},{LAT},{LON},{LAT + 1}"], "is inverted", USAGE),
    (["--wgs84-bbox", _wgs84(LAT, LON)], "read as LAT,LON", 1),  # lat/lon swapped, still a valid WGS84 box
    (["--wgs84-bbox", "10,100,11,101"], "looks like LAT,LON order", USAGE),  # latitudes out of range
    (["--wgs84-bbox", "190,10,191,11"], "outside WGS84", USAGE),
]


@pytest.mark.parametrize("extra,message,want", REFUSED, ids=[" ".join(e) for e, _, _ in REFUSED])
def test_export_refuses_in_one_line(monkeypatch, capsys, tmp_path, proc_db, extra, message, want):  # noqa: F811
    before = checksum(proc_db)
    out = tmp_path / "out.geojson"
    code, _, err = run(monkeypatch, capsys, "export", "--db", proc_db, "--region", REGION, *extra, out)
    one_line_error(1, err, message)  # one line naming the option and the value
    assert code == want, err
    assert not out.exists() and checksum(proc_db) == before


def test_export_into_a_missing_folder_is_an_error(monkeypatch, capsys, tmp_path, proc_db):  # noqa: F811
    out = tmp_path / "no" / "such" / "out.geojson"
    code, _, err = run(monkeypatch, capsys, "export", "--db", proc_db, "--region", REGION, out)
    one_line_error(code, err, f"output folder {out.parent} does not exist")
    assert not (tmp_path / "no").exists()


def test_an_empty_export_warns_on_stderr(monkeypatch, capsys, tmp_path, proc_db):  # noqa: F811
    out = tmp_path / "empty.geojson"
    code, stdout, err = run(monkeypatch, capsys, "export", "--db", proc_db, "--region", REGION,
                            "--bbox", "5000,5000,5100,5100", out)
    assert code == 0 and "wrote 0 features" in stdout
    assert err.startswith("warning: wrote 0 features") and err.count("\n") == 1, err
    assert json.loads(out.read_text())["features"] == []
    code, _, err = run(monkeypatch, capsys, "export", "--db", proc_db, "--region", REGION,
                       "--wgs84-bbox", _wgs84(LON, LAT), tmp_path / "all.geojson")
    assert code == 0 and err == ""  # the right order covers the map: no warning


@pytest.mark.parametrize("args", [
    ["export", "--db", "x.db"],  # OUT missing
    ["tiles", "--db", "x.db", "--json", "true"],  # a flag given a value
    ["tiles", "--db", "x.db", "--bogus"],
    ["no-such-command"],
    ["logs", "retry", "--db", "x.db"],  # neither LOG_ID nor --all
])
def test_usage_errors_exit_2(monkeypatch, capsys, args):
    code, _, err = run(monkeypatch, capsys, *args)
    assert code == 2, (code, err)
    assert "Usage:" in err


@pytest.mark.parametrize("args", [
    ["tiles", "--db", "x.db", "--state", "weird"],
    ["run", "--db", "{db}", "--logs", "x", "--frames", "bogus"],
    ["logs", "list", "--db", "x.db", "--status", "broken"],
    ["logs", "import", "av2", "x", "--db", "{db}", "--region", "r", "--out", "o", "--rate-hz", "0"],
    ["sql", "--db", "x.db"],  # neither a query nor --named
    ["train", "--out", "x.pt", "--stage", "middle"],
])
def test_option_values_out_of_their_choices_exit_2_in_one_line(monkeypatch, capsys, proc_db, args):  # noqa: F811
    code, _, err = run(monkeypatch, capsys, *[a.format(db=proc_db) for a in args])
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1, (code, err)


@pytest.mark.parametrize("command", [["tiles"], ["run"], ["logs", "list"], ["store", "check"], ["export"]])
def test_flags_are_shown_as_flags_in_help(monkeypatch, capsys, command):
    code, out, _ = run(monkeypatch, capsys, *command, "--help")
    assert code == 0 and "--json" in out
    assert "<bool>" not in out


LONG_REASON = ("support 3 drives >= 3; every line end meets the map within 1.5 m; the patch changes 4 elements of "
               "the tile (at most 12); the fused divider runs 41.3 m, longer than the 5 m minimum; confidence "
               "0.65 from the posterior of tile 2147483646 and its neighbours; re-based from version 2 onto 3 "
               "after patch Pad273cfd551 was applied; vetting-rule-with-a-very-long-name-at-the-end")


def _report() -> dict:
    patch = {"patch_id": "P1", "status": "approved", "ops": {"add": 0, "retire": 0, "replace": 1}, "support": 3,
             "confidence": 0.65, "reasons": [LONG_REASON, "second | reason"]}
    region = {"version_before": 1, "version_after": 1, "decided": True, "bootstrap": False,
              "tile_states": {"changed": 1}, "changed_tiles": [], "patched_tiles": [], "patches": [patch],
              "applied": {}, "conflicts": {}, "versions_created": [], "exports": []}
    logs = {k: 0 for k in ("found", "already_known", "new", "ingested", "skipped", "quarantined", "failed",
                           "frames", "real_frames", "cells", "retried")}
    return {"run": {"report_files": ["r.json", "r.md"]}, "logs": logs, "log_outcomes": [],
            "regions": {REGION: region}, "timings_s": {"total": 1.0}}


def test_vet_reasons_are_never_cut(capsys):
    from changedet.cli.night import _print_run

    md = night.report_markdown(_report())
    assert LONG_REASON in md and "second \\| reason" in md
    _print_run(_report())
    assert LONG_REASON in capsys.readouterr().out
