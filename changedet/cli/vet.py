"""`changedet vet-rules ... / vet`: a region's vet rule set (changedet.patches.vet_rules) and a JSON report of what
it says of the patches."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from changedet.cli.app import _table_text, app, echo_json, fail

rules_app = typer.Typer(help="The vet rule set of a region: show it, set it from a JSON/TOML file, reset it to the "
                        "shipped one, check a file.", no_args_is_help=True)
app.add_typer(rules_app, name="vet-rules")

_DB = typer.Option(..., "--db", help="DuckDB store file.")
_REGION = typer.Option(..., "--region", help="Region whose rule set it is.")
_WAIT = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store.")
_JSON = typer.Option(False, "--json", help="Machine-readable output.")


def _open(db: Path, read_only: bool, wait_s: float):
    from mapstore.store import MapStore, StoreError

    try:
        return MapStore.open(db, read_only=read_only, wait_s=wait_s)
    except StoreError as e:
        fail(str(e))


def _read(path: Path):
    from changedet.patches.vet_rules import RuleSetError, read_rule_file

    try:
        return read_rule_file(path)
    except RuleSetError as e:
        fail(str(e))


def _describe(rs, cfg, region: Optional[str], stored: bool) -> dict:
    from changedet.patches.vet_rules import effective_rules

    return {"region": region, "name": rs.name, "digest": rs.digest, "source": rs.source, "stored": stored,
            "description": rs.description, "rules": effective_rules(cfg)}


def _print_rules(info: dict) -> None:
    from changedet.patches.vet_rules import RULES

    where = f"region {info['region']}: " if info["region"] else ""
    typer.echo(f"{where}rule set {info['name']}@{info['digest']} ({'stored' if info['stored'] else 'shipped'}, "
               f"from {info['source']})")
    rows = [(name, RULES[name].kind, "on" if body["enabled"] else "off",
             ", ".join(f"{k} {v}" for k, v in body.items() if k != "enabled"))
            for name, body in info["rules"].items()]
    typer.echo(_table_text(["rule", "kind", "enabled", "parameters"], rows, 10_000))


@rules_app.command("show")
def rules_show_cmd(db: Optional[Path] = typer.Option(None, "--db", help="Store file (without: the shipped set)."),
                   region: Optional[str] = typer.Option(None, "--region", help="Region (with --db)."),
                   wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """The rule set that vets a region (or the shipped one), every rule with its numbers. `--json` prints it as a
    rule file: save it, edit it, `vet-rules set` it."""
    from changedet.patches.vet import VetConfig
    from changedet.patches.vet_rules import shipped_rule_set, stored_rule_set, to_config
    from mapstore.store import StoreError

    if (db is None) != (region is None):
        fail("give both --db and --region, or neither (the shipped rule set)")
    rs = None
    if db is not None:
        with _open(db, True, wait_s) as store:
            try:
                rs = stored_rule_set(store, region)
            except StoreError as e:
                fail(str(e))
    stored = rs is not None
    rs = rs or shipped_rule_set()
    info = _describe(rs, to_config(rs, VetConfig()), region, stored)
    if as_json:
        echo_json(info)
    else:
        _print_rules(info)


@rules_app.command("check")
def rules_check_cmd(path: Path = typer.Argument(..., help="Rule file (.json or .toml)."),
                    as_json: bool = _JSON) -> None:
    """Check a rule file without storing it: an unknown rule or parameter, or a bad value, fails with one line."""
    from changedet.patches.vet import VetConfig
    from changedet.patches.vet_rules import to_config

    rs = _read(path)
    info = _describe(rs, to_config(rs, VetConfig()), None, False)
    if as_json:
        echo_json(info)
    else:
        typer.echo(f"rule file {path}: rule set {rs.name}@{rs.digest}, {len(rs.rules)} rule(s) named, all known")


@rules_app.command("set")
def rules_set_cmd(path: Path = typer.Argument(..., help="Rule file (.json or .toml)."), db: Path = _DB,
                  region: str = _REGION, wait_s: float = typer.Option(None, "--wait", help="Seconds to wait while "
                                                                      "another process holds the store."),
                  as_json: bool = _JSON) -> None:
    """Vet the region's patches with this rule set from now on (the file is checked first; a bad one changes
    nothing). Rules the file does not name keep the shipped values."""
    from changedet.patches.vet import VetConfig
    from changedet.patches.vet_rules import set_region_rule_set, to_config
    from mapstore.store import StoreError

    rs = _read(path)
    with _open(db, False, wait_s) as store:
        try:
            set_region_rule_set(store, region, rs)
        except StoreError as e:
            fail(str(e))
    info = _describe(rs, to_config(rs, VetConfig()), region, True)
    if as_json:
        echo_json(info)
    else:
        typer.echo(f"region {region}: vet rule set {rs.name}@{rs.digest} (from {path})")


@rules_app.command("reset")
def rules_reset_cmd(db: Path = _DB, region: str = _REGION,
                    wait_s: float = typer.Option(None, "--wait", help="Seconds to wait while another process holds "
                                                 "the store."), as_json: bool = _JSON) -> None:
    """Vet the region with the shipped rule set again."""
    from changedet.patches.vet_rules import reset_region_rule_set
    from mapstore.store import StoreError

    with _open(db, False, wait_s) as store:
        try:
            had = reset_region_rule_set(store, region)
        except StoreError as e:
            fail(str(e))
    if as_json:
        echo_json({"region": region, "had_own_rule_set": had})
    else:
        typer.echo(f"region {region}: shipped vet rule set" + ("" if had else " (it had no rule set of its own)"))


@app.command("vet")
def vet_cmd(patch_ids: Optional[list[str]] = typer.Argument(None, metavar="[PATCH_ID]...",
                                                             help="Patches to vet (default: every patch of the region)."),
            db: Path = typer.Option(..., "--db", help="DuckDB store file (opened read-only)."),
            region: str = _REGION,
            rules: Optional[Path] = typer.Option(None, "--rules", help="Try this rule file instead of the region's "
                                                 "(nothing is stored)."),
            out: Optional[Path] = typer.Option(None, "--out", help="Also write the JSON report to this file."),
            wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Run the region's vet rules on its patches and report per patch and per rule (read-only: no status changes;
    the nightly run and `patches build` vet for real)."""
    from changedet.patches.lifecycle import list_patches, load_patch
    from changedet.patches.vet import VetConfig, vet
    from changedet.patches.vet_rules import region_vet_config, to_config, vet_report
    from mapstore.store import StoreError

    trial = _read(rules) if rules is not None else None
    with _open(db, True, wait_s) as store:
        try:
            cfg = to_config(trial, VetConfig()) if trial else region_vet_config(store, region)
            ps = [load_patch(store, pid) for pid in patch_ids] if patch_ids else list_patches(store, region)
            other = [p.patch_id for p in ps if p.region != region]
            if other:
                fail(f"patch {other[0]} is not in region {region!r} (store {db})")
            reports = [vet_report(p, vet(store, p, cfg), cfg) for p in ps]
        except StoreError as e:
            fail(str(e))
    doc = {"region": region, "rule_set": cfg.rule_set, "patches": reports,
           "counts": {s: sum(r["status"] == s for r in reports) for s in ("approved", "needs_review", "rejected")}}
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=2, default=str) + "\n", encoding="utf-8")
    if as_json:
        echo_json(doc)
        return
    typer.echo(f"region {region}: {len(reports)} patch(es) vetted with {cfg.rule_set}")
    for r in reports:
        typer.echo(f"  {r['patch_id']}: {r['status']} (stored {r['stored_status']})")
        for f in r["findings"]:
            typer.echo(f"    {f['kind']:6s} {f['rule']}: {f['message']}")
