import json
from pathlib import Path

import pytest
from recipe_utils import load_recipe, recipe_config, run_recipe

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "toy_ring" / "train.py"


def run(*overrides, cwd=ROOT):
    return run_recipe("toy_ring/train.py", *overrides, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy_ci")
    proc = run("preset=ci", f"out_dir={out}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_ci_preset_writes_results_summary_and_figures(ci_run):
    for name in ("results.json", "summary.md", "figure_profiles.png", "figure_samples.png"):
        assert (ci_run / name).stat().st_size > 0, name
    results = json.loads((ci_run / "results.json").read_text())
    rows = results["rows"]
    metrics = {r["metric"] for r in rows}
    assert metrics == {
        "oracle_R_v",
        "v_mse",
        "conditional_energy_distance",
        "mode_hit_rate",
        "energy_distance_floor",
    }
    for r in rows:
        assert {"fs", "r", "H", "schedule"} <= set(r)
    eds = [r for r in rows if r["metric"] == "conditional_energy_distance"]
    assert {r["fs"] for r in eds} == {1, 10}
    assert {r["condition"] for r in eds} == {"none", "group", "mode"}
    assert {r["seed"] for r in eds} == {0, 1}
    oracle = {r["condition"]: r["value"] for r in rows if r["metric"] == "oracle_R_v"}
    # t=0 endpoint ordering: no condition > group > exact mode
    assert oracle["none"][0] > oracle["group"][0] > oracle["mode"][0]
    summary = (ci_run / "summary.md").read_text()
    assert "| none |" in summary and "fs=1" in summary and "fs=10" in summary


def test_same_seed_same_numbers(ci_run, tmp_path):
    proc = run("preset=ci", f"out_dir={tmp_path}", "conditions=[mode]", "train.seeds=[0]")
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((tmp_path / "results.json").read_text())["rows"]
    first = json.loads((ci_run / "results.json").read_text())["rows"]
    pick = lambda rows: [  # noqa: E731
        r["value"] for r in rows if r["condition"] == "mode" and r.get("seed") in (0, None)
    ]
    assert pick(again) == pick(first)


@pytest.mark.parametrize(
    "override, needle",
    [
        ("schedule=cosine", "'cosine'"),
        ('schedule="shift(0)"', "alpha=0"),
        ("schedule={name:beta,a:0,b:1}", "a=0"),
        ("eval.flow_steps=[0,10]", "fs=0"),
        ("conditions=[none,color]", "'color'"),
        ("toy.std=-1", "std=-1"),
    ],
)
def test_bad_config_fails_before_work(override, needle):
    recipe = load_recipe("toy_ring")  # validation runs in-process, before any work
    with pytest.raises(ValueError) as err:
        recipe.validate(recipe_config("toy_ring", override))
    assert needle in str(err.value)


def test_bad_config_exits_nonzero_and_writes_nothing(tmp_path):
    proc = run("preset=ci", f"out_dir={tmp_path}", "schedule=cosine")
    assert proc.returncode != 0 and "'cosine'" in proc.stderr
    assert not (tmp_path / "results.json").exists()
