"""Vet rule sets: which of `changedet.patches.vet`'s rules run, and with which numbers, as one file per region.

A rule set is one JSON (or TOML) file:

    {"name": "city-centre", "description": "...",
     "rules": {"support": {"min_support": 4}, "crossing_overlap": {"enabled": true}, "lanelet2": {"enabled": false}}}

Every key of "rules" must be a rule of `RULES`, every key inside it "enabled" or one of that rule's parameters
(the `VetConfig` fields it reads); anything else is refused with a one-line `RuleSetError` naming the rule (or
parameter) and the file (the keys `changedet vet-rules show --json` adds are ignored, so its output is a rule
file). Rules a file does not name keep the shipped values (`vet_rules.json` next to this module,
which is exactly `VetConfig()`): a file only says what differs. "geometry" (valid, non-degenerate geometry) cannot
be turned off: the store refuses invalid geometry.

A region's rule set is stored in the store (table `vet_rule_sets`, sql/migrations/009): the file's content, its
name and a digest, so a store carries the rules it vets with and a patch's provenance names the rule set
(`name@digest`) that vetted it. A region with none stored is vetted by the shipped file.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import sql as sql_files
from changedet.patches.model import Patch
from changedet.patches.vet import VetConfig, VetResult
from mapstore.store import MapStore

SHIPPED_NAME = "vet_rules.json"  # the shipped rule set, next to this module
DIGEST_CHARS = 12  # of the sha256 of the canonical rules: enough to tell two rule sets apart in a report


class RuleSetError(ValueError):
    """A rule file that cannot be used (unreadable, malformed, an unknown rule or parameter, a bad value)."""


@dataclass(frozen=True)
class RuleSpec:
    kind: str  # "op": a failing op is dropped; "review": the patch needs a person (changedet.patches.vet)
    params: tuple[str, ...]  # the VetConfig fields the rule reads
    switchable: bool = True  # whether "enabled": false is allowed
    about: str = ""


RULES: dict[str, RuleSpec] = {
    "support": RuleSpec("op", ("min_support",), about="independent traversals behind every op"),
    "geometry": RuleSpec("op", (), switchable=False, about="valid, non-degenerate geometry"),
    "self_intersection": RuleSpec("op", (), about="a line that crosses itself"),
    "length": RuleSpec("op", ("min_length_m", "min_crossing_area_m2"), about="shortest line, smallest crossing"),
    "reliable": RuleSpec("op", ("max_retire_rel_share",), about="never retire mostly reliable cells"),
    "new_place": RuleSpec("op", ("min_new_place_cells", "min_new_place_err"), about="paint at a move's new place"),
    "spread": RuleSpec("review", ("max_spread_m",), about="traversals that disagree"),
    "continuity": RuleSpec("review", ("continuity_tol_m",), about="end points that meet nothing"),
    "size": RuleSpec("review", ("max_retire_share", "max_ops"), about="large patches"),
    "crossing_overlap": RuleSpec("review", ("max_crossing_overlap_share",), about="a crossing drawn twice"),
    "divider_outside_road": RuleSpec("review", ("road_reach_m", "max_outside_share", "road_sample_step_m"),
                                     about="a divider beyond the kerb"),
    "lanelet2": RuleSpec("review", ("lanelet2_margin_m",), about="errors Lanelet2 finds that the map had not"),
}
# what `changedet vet-rules show --json` adds around a rule file: ignored when that output is read back as one
_SHOWN_KEYS = frozenset({"region", "digest", "source", "stored"})
_INT_PARAMS = {f.name for f in fields(VetConfig) if f.type in ("int", int)}


@dataclass(frozen=True)
class RuleSet:
    name: str
    rules: dict[str, dict[str, Any]]  # rule -> {"enabled": bool, param: value}, only what the file names
    source: str  # the file it was read from ("shipped" for the shipped one)
    description: str = ""

    @property
    def digest(self) -> str:
        canon = json.dumps(self.rules, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()[:DIGEST_CHARS]

    @property
    def label(self) -> str:
        return f"{self.name}@{self.digest}"

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "rules": self.rules}


def _check_value(where: str, rule: str, param: str, value: Any) -> Any:
    if param == "enabled":
        if not isinstance(value, bool):
            raise RuleSetError(f"{where}: rule {rule!r}: 'enabled' must be true or false, not {value!r}")
        if not value and not RULES[rule].switchable:
            raise RuleSetError(f"{where}: rule {rule!r} cannot be turned off ({RULES[rule].about})")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
        raise RuleSetError(f"{where}: rule {rule!r}: {param} must be a number >= 0, not {value!r}")
    if param in _INT_PARAMS:
        if int(value) != value:
            raise RuleSetError(f"{where}: rule {rule!r}: {param} must be a whole number, not {value!r}")
        return int(value)
    return float(value)


def parse_rule_set(doc: Any, source: str) -> RuleSet:
    """A rule set from its parsed file (a dict); RuleSetError names what is wrong and `source`."""
    where = f"vet rule file {source}"
    if not isinstance(doc, dict) or not isinstance(doc.get("rules"), dict):
        raise RuleSetError(f"{where}: expected an object with a \"rules\" object")
    extra = sorted(set(doc) - {"name", "description", "rules"} - _SHOWN_KEYS)
    if extra:
        raise RuleSetError(f"{where}: unknown key {extra[0]!r} (known: name, description, rules)")
    rules: dict[str, dict[str, Any]] = {}
    for rule, body in doc["rules"].items():
        if rule not in RULES:
            raise RuleSetError(f"{where}: unknown rule {rule!r} (known rules: {', '.join(RULES)})")
        if not isinstance(body, dict):
            raise RuleSetError(f"{where}: rule {rule!r} must be an object of parameters")
        known = ("enabled", *RULES[rule].params)
        for param in body:
            if param not in known:
                raise RuleSetError(f"{where}: rule {rule!r}: unknown parameter {param!r} (known: {', '.join(known)})")
        rules[rule] = {p: _check_value(where, rule, p, body[p]) for p in known if p in body}
    return RuleSet(str(doc.get("name") or Path(source).stem), rules, source, str(doc.get("description", "")))


def read_rule_file(path: str | Path) -> RuleSet:
    """Read a JSON (or, by suffix, TOML) rule file; RuleSetError on anything wrong."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise RuleSetError(f"vet rule file {p}: cannot read it ({e.strerror or e})") from e
    try:
        doc = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise RuleSetError(f"vet rule file {p}: not valid {p.suffix.lstrip('.').upper() or 'JSON'} ({e})") from e
    return parse_rule_set(doc, str(p))


def shipped_rule_set() -> RuleSet:
    """The rule set shipped with the package (= VetConfig())."""
    doc = json.loads((resources.files(__package__) / SHIPPED_NAME).read_text(encoding="utf-8"))
    return parse_rule_set(doc, "shipped")


def to_config(rs: RuleSet, base: VetConfig = VetConfig()) -> VetConfig:
    """`base` with the rule set's numbers and switches (rules it does not name keep base's)."""
    values: dict[str, Any] = {}
    off = set(base.off)
    for rule, body in rs.rules.items():
        values.update({k: v for k, v in body.items() if k != "enabled"})
        if "enabled" in body:
            (off.discard if body["enabled"] else off.add)(rule)
    return replace(base, **values, off=frozenset(off), rule_set=rs.label)


def effective_rules(cfg: VetConfig) -> dict[str, dict[str, Any]]:
    """Every rule with its switch and numbers under `cfg`, in the rule file's form (a file that says all of it)."""
    return {name: {"enabled": cfg.runs(name)} | {p: getattr(cfg, p) for p in spec.params} for name, spec in RULES.items()}


def vet_report(patch: Patch, res: VetResult, cfg: VetConfig) -> dict:
    """The JSON of one patch's vetting: outcome, the rule set, every rule (enabled or not, passed or not) and its
    findings."""
    rules = []
    for name, spec in RULES.items():
        mine = [f.to_json() for f in res.findings if f.rule == name]
        rules.append({"rule": name, "kind": spec.kind, "enabled": cfg.runs(name), "passed": not mine, "findings": mine})
    return {"patch_id": patch.patch_id, "region": patch.region, "status": res.status, "stored_status": patch.status,
            "rule_set": cfg.rule_set, "kept_ops": len(res.kept), "dropped_ops": len(res.dropped),
            "findings": [f.to_json() for f in res.findings], "rules": rules}


# ---------------------------------------------------------------- per region, in the store


def stored_rule_set(store: MapStore, region: str) -> RuleSet | None:
    """The rule set stored for a region, None when it has none (the shipped one applies)."""
    store.get_region(region)
    row = store.con.execute(sql_files.query("vet_rules_get"), [region]).fetchone()
    if row is None:
        return None
    return parse_rule_set(json.loads(row[0]), row[1])


def region_rule_set(store: MapStore, region: str) -> RuleSet:
    """The rule set that vets a region: its stored one, else the shipped one."""
    return stored_rule_set(store, region) or shipped_rule_set()


def region_vet_config(store: MapStore, region: str, base: VetConfig = VetConfig()) -> VetConfig:
    """`base` with the region's stored rule set applied; with none stored, `base` as it is (the shipped rule set is
    VetConfig(), so a caller's own numbers stay), labelled with the shipped rule set."""
    rs = stored_rule_set(store, region)
    return replace(base, rule_set=shipped_rule_set().label) if rs is None else to_config(rs, base)


def set_region_rule_set(store: MapStore, region: str, rs: RuleSet) -> None:
    """Store `rs` as the region's rule set (replacing any); the region must exist."""
    store.get_region(region)
    with store.transaction():
        store.con.execute(sql_files.query("vet_rules_set"),
                          [region, rs.name, rs.source, json.dumps(rs.to_json(), sort_keys=True), rs.digest]).fetchall()


def reset_region_rule_set(store: MapStore, region: str) -> bool:
    """Drop the region's stored rule set (the shipped one applies again); False when it had none."""
    had = stored_rule_set(store, region) is not None
    with store.transaction():
        store.con.execute(sql_files.query("vet_rules_delete"), [region]).fetchall()
    return had


__all__ = [
    "RULES",
    "RuleSet",
    "RuleSetError",
    "RuleSpec",
    "effective_rules",
    "parse_rule_set",
    "read_rule_file",
    "region_rule_set",
    "region_vet_config",
    "reset_region_rule_set",
    "set_region_rule_set",
    "shipped_rule_set",
    "stored_rule_set",
    "to_config",
    "vet_report",
]
