"""The shipped checkpoints: PriorMaskMap (the nightly recipe's, what the flow runs), the paper-recipe
PriorMaskMap and its two baselines of the paper's comparison, and PGMapNet load as the models they name, the
paper's comparison runs out of the box (`changedet bench model --model hrmapnet | noprior`), and the
weights folder stays within its 20 MB."""

from __future__ import annotations

import json

import pytest
from cli_run import run_cli

from changedet.bench.model import WEIGHTS_DIR
from changedet.frames.model_zoo import load_network

SHIPPED = ("priormaskmap", "hrmapnet", "noprior", "pgmapnet")
WEIGHTS_BUDGET_BYTES = 20 * 1024 * 1024  # issue 16: the weights folder <= 20 MB in all


@pytest.mark.parametrize("name", SHIPPED)
def test_each_shipped_checkpoint_holds_its_model_and_its_record(name):
    ckpt = WEIGHTS_DIR / f"{name}_tiny.pt"
    assert ckpt.is_file(), f"{ckpt} is not shipped"
    _, spec, _ = load_network(ckpt, expect=name)
    assert spec.name == name
    record = json.loads(ckpt.with_suffix(".json").read_text())
    assert record["model"] == name and record["validation"]["frames"] > 0
    assert ckpt.with_suffix(".loss.csv").is_file() and ckpt.with_suffix(".loss.png").is_file()


def test_the_paper_recipe_priormaskmap_is_shipped_for_the_comparison():
    ckpt = WEIGHTS_DIR / "priormaskmap_paper_tiny.pt"
    _, spec, _ = load_network(ckpt, expect="priormaskmap")
    record = json.loads(ckpt.with_suffix(".json").read_text())
    assert spec.name == "priormaskmap" and record["validation"]["frames"] > 0


def test_the_baselines_have_the_paper_priormaskmaps_budget():
    """The paper's comparison (Tables 1-2) is at one budget: the baselines against the paper-recipe PriorMaskMap."""
    steps = {n: json.loads((WEIGHTS_DIR / f"{n}_tiny.json").read_text())["total_steps"]
             for n in ("priormaskmap_paper", "hrmapnet", "noprior")}
    assert steps["hrmapnet"] == steps["noprior"] == steps["priormaskmap_paper"]


@pytest.mark.parametrize("name", ("hrmapnet", "noprior"))
def test_the_realistic_sensor_baselines_are_their_paper_checkpoints_retrained_on_the_randomised_sensor(name):
    """Issue 28: beside the paper comparison's baselines, the same networks with 2,000 more steps of the nightly
    recipe's randomised sensor, the sensor the shipped PriorMaskMap was trained on (docs/results.md "Table 1 on
    the realistic sensor"); both at one budget."""
    ckpt = WEIGHTS_DIR / "realistic" / f"{name}_tiny.pt"
    _, spec, _ = load_network(ckpt, expect=name)
    record = json.loads(ckpt.with_suffix(".json").read_text())
    paper = json.loads((WEIGHTS_DIR / f"{name}_tiny.json").read_text())
    assert record["data"]["dataset_config"]["sensor_randomization"] is not None
    assert record["init"]["total_steps"] == paper["total_steps"] and record["steps"] == 2000


def test_the_shipped_priormaskmap_is_the_nightly_recipes():
    record = json.loads((WEIGHTS_DIR / "priormaskmap_tiny.json").read_text())
    assert record["data"]["prior_mix"] == "nightly" and record["data"]["dataset_config"]["nightly"]["world_side"] == 1.0
    assert "osm:helsinki" not in record["data"]["train_worlds"]  # the demo's world is held out


def test_the_shipped_pgmapnet_is_anchored_and_trained_on_the_nightly_towns():
    """Issue 18: queries anchored at the memory's and the SD roads' candidate vectors; the free-query network
    is the ablation `pgmapnet-noanchor`."""
    ckpt = WEIGHTS_DIR / "pgmapnet_tiny.pt"
    model, _, _ = load_network(ckpt, expect="pgmapnet")
    record = json.loads(ckpt.with_suffix(".json").read_text())
    assert model.cfg.use_anchors and record["model_config"]["use_anchors"]
    assert record["pg_inputs"]["mem_p_empty"] > 0.2 and record["pg_inputs"]["mem_p_spurious"] > 0  # the nightly memory
    assert record["pg_inputs"]["sd_p_exact"] > 0  # some SD layers unshifted
    assert "osm:helsinki" not in record["data"]["train_worlds"]  # (its first 1,000 steps: the paper recipe's towns)


def test_the_weights_folder_is_within_budget():
    assert sum(p.stat().st_size for p in WEIGHTS_DIR.rglob("*") if p.is_file()) <= WEIGHTS_BUDGET_BYTES


@pytest.mark.parametrize("name", ("hrmapnet", "noprior"))
def test_bench_model_runs_a_baseline_out_of_the_box(name, lanelet2_osm, capsys):
    code, out, err = run_cli(["bench", "model", "--map", lanelet2_osm, "--model", name, "--frames", "2",
                              "--bias", "mixed", "--json"], capsys)
    assert code == 0, err
    res = json.loads(out)
    assert res["model"] == name and 0.0 <= res["mAP"] <= 1.0
