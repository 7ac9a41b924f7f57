"""Vet rule sets (changedet.patches.vet_rules, `changedet vet-rules`, `changedet vet`): one JSON/TOML file per region,
unknown rules refused with one line, results as JSON; the two geometric rules that came with them."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import patch_scenarios as S
import pytest
from cli_run import run
from shapely.geometry import LineString, Polygon

from changedet.patches.build import Patch
from changedet.patches.lifecycle import load_patch
from changedet.patches.vet import VetConfig, vet
from changedet.patches.vet_rules import (
    RuleSetError,
    parse_rule_set,
    read_rule_file,
    region_vet_config,
    shipped_rule_set,
    stored_rule_set,
    to_config,
)
from mapstore.crs import av2_city_region
from mapstore.store import MapStore
from mapstore.versioning import Op

STRICT = {"name": "strict", "rules": {"crossing_overlap": {"enabled": True},
                                      "divider_outside_road": {"enabled": True}}}


def _write(path: Path, doc) -> Path:
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    return path


def _patch(*ops: Op) -> Patch:
    return Patch("Ptest", S.REGION, [S.TILE], list(ops), {"base_version": 1, "evidence": {}}, 0.9)


def _add(geom, eid="n1", cls=0) -> Op:
    return Op("add", eid, cls, geom=geom, attrs={}, evidence={"support": 3, "spread_m": 0.05})


@pytest.fixture()
def store(tmp_path):
    s = S.make_store(tmp_path / "map.db")
    yield s
    s.close()


def test_the_shipped_rule_set_is_what_vetting_always_did():
    rs = shipped_rule_set()
    assert rs.name == "default" and set(rs.rules) == set(to_config(rs).off) | {
        r for r, b in rs.rules.items() if b["enabled"]}
    assert to_config(rs) == replace(VetConfig(), rule_set=rs.label)
    assert not to_config(rs).runs("crossing_overlap") and to_config(rs).runs("support")


def test_a_crossing_drawn_twice_needs_review_only_where_the_rule_is_on(store):
    twice = Polygon([(21, 10.5), (25, 10.5), (25, 23.5), (21, 23.5)])  # the prior's c1 is x 20..24: 75 % shared
    p = _patch(_add(twice, "n1", cls=1))
    assert vet(store, p).status == "approved"  # off in the shipped rule set
    res = vet(store, p, to_config(parse_rule_set(STRICT, "strict.json")))
    assert res.status == "needs_review"
    (f,) = [f for f in res.findings if f.rule == "crossing_overlap"]
    assert f.kind == "review" and "overlaps crossing c1 by 75%" in f.message
    # a crossing elsewhere on the road passes
    apart = Polygon([(60, 10.5), (64, 10.5), (64, 23.5), (60, 23.5)])
    assert vet(store, _patch(_add(apart, "n2", cls=1)), to_config(parse_rule_set(STRICT, "s"))).status == "approved"


def test_a_divider_beyond_the_kerb_needs_review(store):
    strict = to_config(parse_rule_set(STRICT, "strict.json"))
    # the road runs between the kerbs at y = 10 and y = 24; this divider leaves b2 and runs beyond it
    outside = LineString([(0, 24), (2, 30), (38, 30), (40, 24)])
    p = _patch(_add(outside))
    assert vet(store, p).status == "approved"
    res = vet(store, p, strict)
    assert res.status == "needs_review"
    (f,) = res.findings
    assert f.rule == "divider_outside_road" and "lies outside the road" in f.message
    inside = LineString([(0, 10), (2, 13.5), (38, 13.5), (40, 10)])
    assert vet(store, _patch(_add(inside)), strict).status == "approved"


def test_unknown_rules_parameters_and_values_are_named(tmp_path):
    with pytest.raises(RuleSetError, match=r"bad\.json: unknown rule 'self_intersect' \(known rules: support, "):
        read_rule_file(_write(tmp_path / "bad.json", {"rules": {"self_intersect": {}}}))
    with pytest.raises(RuleSetError, match=r"rule 'support': unknown parameter 'min_suport'"):
        read_rule_file(_write(tmp_path / "p.json", {"rules": {"support": {"min_suport": 2}}}))
    with pytest.raises(RuleSetError, match=r"rule 'support': min_support must be a whole number"):
        read_rule_file(_write(tmp_path / "w.json", {"rules": {"support": {"min_support": 2.5}}}))
    with pytest.raises(RuleSetError, match=r"rule 'geometry' cannot be turned off"):
        read_rule_file(_write(tmp_path / "g.json", {"rules": {"geometry": {"enabled": False}}}))
    with pytest.raises(RuleSetError, match=r"n\.json: not valid JSON"):
        read_rule_file(_write(tmp_path / "n.json", "{rules: "))
    toml = read_rule_file(_write(tmp_path / "r.toml", 'name = "t"\n[rules.support]\nmin_support = 2\n'))
    assert to_config(toml).min_support == 2 and to_config(toml).max_spread_m == VetConfig().max_spread_m


def test_rule_sets_switch_per_region_and_vet_the_nightly_patches(monkeypatch, capsys, tmp_path):
    db = tmp_path / "map.db"
    with S.make_store(db) as store:
        store.add_region(av2_city_region("MIA", "other"))
        S.lane_added(store, n_logs=1)  # a new divider seen by one traversal: the shipped support rule rejects it
    lenient = _write(tmp_path / "lenient.json", {"name": "lenient", "rules": {"support": {"min_support": 1}}})
    code, out, err = run(monkeypatch, capsys, "vet-rules", "set", lenient, "--db", db, "--region", S.REGION)
    assert code == 0, err
    assert "vet rule set lenient@" in out
    code, out, _ = run(monkeypatch, capsys, "vet-rules", "show", "--db", db, "--region", "other", "--json")
    assert code == 0 and json.loads(out)["stored"] is False and json.loads(out)["rules"]["support"]["min_support"] == 3
    code, out, _ = run(monkeypatch, capsys, "vet-rules", "show", "--db", db, "--region", S.REGION, "--json")
    shown = json.loads(out)
    assert shown["stored"] is True and shown["name"] == "lenient" and shown["rules"]["support"]["min_support"] == 1
    # what `show --json` prints is a rule file
    assert read_rule_file(_write(tmp_path / "shown.json", out)).rules["support"]["min_support"] == 1

    code, out, err = run(monkeypatch, capsys, "patches", "build", "--db", db, "--region", S.REGION, "--json")
    assert code == 0, err
    (built,) = json.loads(out)
    assert built["status"] == "approved"
    with MapStore.open(db, read_only=True) as store:
        stored = load_patch(store, built["patch_id"])
        assert stored.provenance["vet"]["rule_set"].startswith("lenient@")
        assert region_vet_config(store, "other").min_support == 3

    # the JSON report: the region's rules say approved; a trial file says rejected, by the support rule
    report = tmp_path / "reports" / "vet_report.json"
    code, out, err = run(monkeypatch, capsys, "vet", "--db", db, "--region", S.REGION, "--json", "--out", report)
    assert code == 0, err
    doc = json.loads(out)
    assert doc == json.loads(report.read_text()) and doc["counts"]["approved"] == 1
    (p,) = doc["patches"]
    assert {r["rule"]: r["passed"] for r in p["rules"]}["support"] is True
    code, out, _ = run(monkeypatch, capsys, "vet", "--db", db, "--region", S.REGION, "--json", "--rules",
                       _write(tmp_path / "strict.json", {"rules": {"support": {"min_support": 3}}}))
    (p,) = json.loads(out)["patches"]
    assert p["status"] == "rejected" and p["stored_status"] == "approved"
    (f,) = p["findings"]
    assert f["rule"] == "support" and f["kind"] == "drop" and "support 1 traversal(s) < 3" in f["message"]

    code, out, _ = run(monkeypatch, capsys, "vet-rules", "reset", "--db", db, "--region", S.REGION)
    assert code == 0
    with MapStore.open(db, read_only=True) as store:
        assert stored_rule_set(store, S.REGION) is None


def test_a_rule_file_with_an_unknown_rule_changes_nothing(monkeypatch, capsys, tmp_path):
    db = tmp_path / "map.db"
    S.make_store(db).close()
    good = _write(tmp_path / "good.json", {"rules": {"spread": {"max_spread_m": 0.8}}})
    assert run(monkeypatch, capsys, "vet-rules", "set", good, "--db", db, "--region", S.REGION)[0] == 0
    bad = _write(tmp_path / "typo.json", {"rules": {"spread": {"max_spread_m": 0.3}, "crosing_overlap": {}}})
    code, out, err = run(monkeypatch, capsys, "vet-rules", "set", bad, "--db", db, "--region", S.REGION)
    assert code == 1 and out == "" and err.count("\n") == 1
    assert err.startswith("error: ") and "'crosing_overlap'" in err and str(bad) in err
    code, _, err = run(monkeypatch, capsys, "vet-rules", "check", bad)
    assert code == 1 and "unknown rule 'crosing_overlap'" in err
    with MapStore.open(db, read_only=True) as store:
        assert stored_rule_set(store, S.REGION).rules == {"spread": {"max_spread_m": 0.8}}
    code, _, err = run(monkeypatch, capsys, "vet-rules", "set", good, "--db", db, "--region", "nowhere")
    assert code == 1 and "unknown region 'nowhere'" in err
