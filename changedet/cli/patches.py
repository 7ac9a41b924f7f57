"""`changedet patches ... / review`: candidate map patches and their review pictures."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from changedet.cli.app import _table_text, app, echo_json, fail, usage

patches_app = typer.Typer(help="Candidate map patches: list, show, approve, reject, apply, roll back; conflicts with "
                          "a map delivery and their resolution.",
                          no_args_is_help=True)
app.add_typer(patches_app, name="patches")


def _patch_store(db: Path, read_only: bool, wait_s: Optional[float]):
    from mapstore.store import MapStore, StoreError

    try:
        return MapStore.open(db, read_only=read_only, wait_s=wait_s)
    except StoreError as e:
        fail(str(e))


def _patch_step(db: Path, patch_id: str, step: str, wait_s: float, as_json: bool, text: str = "") -> None:
    """approve / reject / apply / rollback one patch and report it."""
    from changedet.patches import lifecycle as L
    from mapstore.store import StoreError

    with _patch_store(db, False, wait_s) as store:
        try:
            if step == "approve":
                p, v = L.approve_patch(store, patch_id, text or "approved by hand"), None
            elif step == "reject":
                p, v = L.reject_patch(store, patch_id, text or "rejected by hand"), None
            elif step == "apply":
                v = L.apply_patch(store, patch_id)
                p = L.load_patch(store, patch_id)
            else:
                v = L.rollback_patch(store, patch_id)
                p = L.load_patch(store, patch_id)
        except StoreError as e:  # PatchError, PatchConflict, StoreError
            fail(str(e))
    info = L.patch_summary(p) | ({"version": v} if v is not None else {})
    if as_json:
        echo_json(info)
    else:
        typer.echo(f"patch {p.patch_id}: {p.status}" + (f" (region {p.region} version {v})" if v is not None else ""))


_DB = typer.Option(..., "--db", help="DuckDB store file.")
_WAIT = typer.Option(None, "--wait", help="Seconds to wait while another process holds the store "
                     "(default: reads wait 10 s; a change fails at once while a flow is writing).")
_JSON = typer.Option(False, "--json", help="Machine-readable output.")
_PID = typer.Argument(..., help="Patch id (see `changedet patches list`).")


@patches_app.command("list")
def patches_list_cmd(db: Path = _DB, region: Optional[str] = typer.Option(None, "--region", help="Only this region."),
                     status: Optional[str] = typer.Option(None, "--status", help="Only this status."),
                     wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """List patches with status, confidence and op counts."""
    from changedet.patches import lifecycle as L
    from mapstore.store import StoreError

    with _patch_store(db, True, wait_s) as store:
        try:
            ps = L.list_patches(store, region, status)
        except StoreError as e:
            fail(str(e))
    rows = [L.patch_summary(p) for p in ps]
    if as_json:
        echo_json(rows)
        return
    cols = ["patch_id", "region", "status", "confidence", "add", "retire", "replace", "tiles", "logs"]
    typer.echo(_table_text(cols, [(r["patch_id"], r["region"], r["status"], r["confidence"], r["ops"]["add"],
                                   r["ops"]["retire"], r["ops"]["replace"], len(r["tiles"]), r["logs"])
                                  for r in rows], 10_000))


@patches_app.command("show")
def patches_show_cmd(patch_id: str = _PID, db: Path = _DB, wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """One patch: its operations (old and new geometry), provenance and vetting reasons."""
    import shapely

    from changedet.patches import lifecycle as L
    from mapstore.store import StoreError

    with _patch_store(db, True, wait_s) as store:
        try:
            p = L.load_patch(store, patch_id)
        except StoreError as e:
            fail(str(e))
    ops = []
    for op in p.ops:
        d = {k: v for k, v in op.to_json().items() if k not in ("wkb", "old_wkb")}
        d["wkt"] = None if op.geom is None else shapely.to_wkt(op.geom, rounding_precision=2)
        d["old_wkt"] = None if op.old_geom is None else shapely.to_wkt(op.old_geom, rounding_precision=2)
        ops.append(d)
    info = L.patch_summary(p) | {"operations": ops, "provenance": p.provenance}
    if as_json:
        echo_json(info)
        return
    typer.echo(f"patch {p.patch_id} ({p.region}): {p.status}, confidence {p.confidence:.3f}, base version "
               f"{p.base_version}, {len(p.tiles)} tile(s), {len(p.provenance.get('logs', []))} log(s)")
    for d in ops:
        ev = d["evidence"]
        facts = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in ev.items() if k != "logs")
        typer.echo(f"  {d['op']:8s} {d['element_id']} ({d['class']}): {facts}")
        if d["old_wkt"]:
            typer.echo(f"           old {d['old_wkt'][:160]}")
        if d["wkt"]:
            typer.echo(f"           new {d['wkt'][:160]}")
    for r in p.reasons:
        typer.echo(f"  reason: {r}")


@patches_app.command("build")
def patches_build_cmd(db: Path = _DB, region: str = typer.Option(..., "--region", help="Region to patch."),
                      no_vet: bool = typer.Option(False, "--no-vet", help="Leave new patches as candidates."),
                      wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Build candidate patches from the region's changed tiles and vet them."""
    from changedet.patches import lifecycle as L
    from changedet.patches.build import build_patches
    from changedet.patches.vet import vet_patch
    from changedet.patches.vet_rules import region_vet_config
    from mapstore.store import StoreError

    with _patch_store(db, False, wait_s) as store:
        try:
            ps = build_patches(store, region)
            if not no_vet:
                cfg = region_vet_config(store, region)  # the region's rule set (changedet vet-rules)
                ps = [vet_patch(store, p, cfg) for p in ps]
        except StoreError as e:
            fail(str(e))
    rows = [L.patch_summary(p) for p in ps]
    if as_json:
        echo_json(rows)
    else:
        for r in rows:
            typer.echo(f"patch {r['patch_id']}: {r['status']}, ops {r['ops']}, confidence {r['confidence']}")
        typer.echo(f"{len(rows)} new patch(es) for {region}")


@patches_app.command("approve")
def patches_approve_cmd(patch_id: str = _PID, db: Path = _DB,
                        note: str = typer.Option("", "--note", help="Why (kept in the patch's reasons)."),
                        wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Approve a patch that is a candidate or needs review."""
    _patch_step(db, patch_id, "approve", wait_s, as_json, note)


@patches_app.command("reject")
def patches_reject_cmd(patch_id: str = _PID, db: Path = _DB,
                       reason: str = typer.Option("", "--reason", help="Why (kept in the patch's reasons)."),
                       wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Reject a pending patch."""
    _patch_step(db, patch_id, "reject", wait_s, as_json, reason)


@patches_app.command("apply")
def patches_apply_cmd(patch_id: str = _PID, db: Path = _DB, wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Apply an approved patch as a new map version (refused on a conflict with an earlier patch)."""
    _patch_step(db, patch_id, "apply", wait_s, as_json)


@patches_app.command("rollback")
def patches_rollback_cmd(patch_id: str = _PID, db: Path = _DB, wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Undo an applied patch with a new version that restores the map from before it exactly."""
    _patch_step(db, patch_id, "rollback", wait_s, as_json)





# ---- conflicts with a map delivery (issue 29: changedet.patches.rebase) ----


@patches_app.command("conflicts")
def patches_conflicts_cmd(db: Path = _DB,
                          region: Optional[str] = typer.Option(None, "--region", help="Only this region."),
                          wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Applied patches whose elements a new delivery changed: the delivery, the elements and why."""
    from changedet.patches.rebase import list_conflicts
    from mapstore.store import StoreError

    with _patch_store(db, True, wait_s) as store:
        try:
            if region is not None:
                store.get_region(region)
            rows = list_conflicts(store, region)
        except StoreError as e:
            fail(str(e))
    if as_json:
        echo_json(rows)
        return
    cols = ["patch_id", "region", "delivery_version", "source", "elements", "reason"]
    typer.echo(_table_text(cols, [(r["patch_id"], r["region"], r["delivery_version"], r["source"],
                                   " ".join(r["elements"]), "; ".join(r["reasons"])) for r in rows], 10_000))
    if rows:
        typer.echo(f"{len(rows)} conflict(s): resolve each with `changedet patches resolve --db {db} PATCH_ID "
                   f"--keep ours|theirs`")


@patches_app.command("resolve")
def patches_resolve_cmd(patch_id: str = _PID, db: Path = _DB,
                        keep: str = typer.Option(..., "--keep", help="ours: apply the patch again over the "
                                                 "delivery (a new version); theirs: keep the delivery's elements "
                                                 "and mark the patch superseded."),
                        wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Resolve a patch in conflict with a map delivery by keeping ours or theirs."""
    from changedet.patches import lifecycle as L
    from changedet.patches.rebase import KEEP_CHOICES, resolve_conflict
    from mapstore.store import StoreError

    if keep not in KEEP_CHOICES:
        usage(f"--keep must be one of {', '.join(KEEP_CHOICES)}, got {keep!r}")
    with _patch_store(db, False, wait_s) as store:
        try:
            p = resolve_conflict(store, patch_id, keep)
        except StoreError as e:  # PatchError, PatchConflict
            fail(str(e))
    if as_json:
        echo_json(L.patch_summary(p))
    else:
        typer.echo(f"patch {p.patch_id}: {p.status}" + (f" (region {p.region} version {p.applied_version})"
                                                         if keep == "ours" else " (the delivery's elements kept)"))


# ---- review pictures (issue 7) ----


@app.command("review")
def review_cmd(patch_ids: Optional[list[str]] = typer.Argument(None, metavar="[PATCH_ID]...",
                                                                help="Patches to draw (default: all)."),
               db: Path = typer.Option(..., "--db", help="DuckDB store file (opened read-only)."),
               out: Path = typer.Option(..., "--out", help="Folder for the pictures and index.html."),
               region: Optional[str] = typer.Option(None, "--region", help="Only patches of this region."),
               wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
               as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Draw one review picture per patch (prior | erroneous evidence | drives | patched map), an HTML index, and a
    review map page (map.html: the layers on a pannable map, click a patch for its ops, reasons and picture)."""
    from changedet.patches.review import ReviewError, picture_name, select_patches
    from changedet.patches.review_map import render_review_and_maps
    from mapstore.store import MapStore, StoreError

    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            ids = [p.patch_id for p in select_patches(store, region, patch_ids)]
            index, maps = render_review_and_maps(store, region, ids, out)
    except (StoreError, ReviewError) as e:
        fail(str(e))
    info = {"index": str(index), "patches": ids, "pictures": [str(out / picture_name(i)) for i in ids],
            "maps": [str(m) for m in maps]}
    if as_json:
        echo_json(info)
    else:
        typer.echo(f"review of {len(ids)} patch(es): {index}, map {', '.join(str(m) for m in maps)}")
