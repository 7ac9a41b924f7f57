"""The package layout follows the flow (issue 17): no import circles, and imports only point down the flow
`cli -> night -> patches -> decide -> evidence -> frames -> models / mapstore` (../shared/DESIGN.md)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "changedet"
# the floor of each part of changedet (higher may import lower); synth, bench and training sit beside the flow
FLOORS = {"paths": 0, "sensor": 1, "frames": 2, "evidence": 3, "decide": 4, "patches": 5, "night": 6, "cli": 7}
BESIDE = ("synth", "bench", "training")
# what a stage may still take from beside the flow: PGMapNet's frame source reads the SD-map derivation and its
# input rasters and anchors, which live with the scenario engine because training renders the same inputs
# (docs/decisions.md, "Layout"); the lidar input moved below the flow (changedet/sensor, issue 28)
ALLOWED_BESIDE = {("frames.pg_source", "synth.pg_inputs"), ("frames.pg_source", "synth.sdmap"),
                  ("frames.pg_source", "synth.sd_anchors"),
                  # the int8 export is calibrated on the training towns' frames, which training renders (issue 31)
                  ("frames.fast_infer", "synth.dataset")}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """changedet modules a file imports (at the top or inside functions), as names below `changedet.`."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "changedet":
            mod = node.module.removeprefix("changedet").lstrip(".")
            for a in node.names:  # `from changedet.frames import logs` imports the module frames.logs
                sub = f"{mod}.{a.name}" if mod else a.name
                out.add(sub if (PKG / sub.replace(".", "/")).with_suffix(".py").exists()
                        or (PKG / sub.replace(".", "/")).is_dir() else mod)
        elif isinstance(node, ast.Import):
            out |= {a.name.removeprefix("changedet.") for a in node.names if a.name.startswith("changedet.")}
    return {m for m in out if m}


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) - {_module_name(p)} for p in PKG.rglob("*.py")}


def _part(mod: str) -> str:
    return mod.split(".")[0]


def test_no_import_circles():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if d not in graph:
                continue  # a package's __init__-less name or a module outside changedet
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                raise AssertionError("import circle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_imports_point_down_the_flow():
    bad = []
    for mod, deps in sorted(_graph().items()):
        part = _part(mod)
        if part in BESIDE or part not in FLOORS:
            continue
        for d in sorted(deps):
            dp = _part(d)
            if dp in BESIDE:
                if part != "cli" and (mod, d) not in ALLOWED_BESIDE:  # the command line wraps them all
                    bad.append(f"{mod} imports {d} (beside the flow)")
            elif dp in FLOORS and FLOORS[dp] > FLOORS[part]:
                bad.append(f"{mod} imports {d} (up the flow)")
    assert not bad, "\n".join(bad)


def test_models_and_mapstore_import_no_pipeline():
    for pkg in ("models", "mapstore"):
        for p in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(p.read_text())):
                names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                         else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
                assert not any(n.split(".")[0] in ("changedet", "flows") for n in names), f"{p} imports {names}"


def test_the_cli_imports_cleanly_in_a_fresh_interpreter():
    res = subprocess.run([sys.executable, "-c", "import changedet.cli; print(len(changedet.cli.app.registered_commands))"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert int(res.stdout.strip()) >= 10


def test_no_stage_asks_which_network_it_was_handed():
    """Issue 30, item 4: the stages read a network's description (changedet.frames.model_zoo.FAMILIES,
    changedet.frames.descriptions.NETWORKS), they do not test its class; only the zoo maps classes to families."""
    import re

    ask = re.compile(r"isinstance\([^)]*\b(PGMapNet|DenseNet|PGMapNetConfig|DenseConfig)\b|\bis_pgmapnet\(")
    bad = [f"{p.relative_to(ROOT)}:{i}" for pkg in ("changedet", "bench") for p in (ROOT / pkg).rglob("*.py")
           if p.name != "model_zoo.py" for i, line in enumerate(p.read_text().splitlines(), 1) if ask.search(line)]
    assert not bad, bad
