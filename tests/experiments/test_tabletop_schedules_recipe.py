"""The time-schedule study at its ci preset: one cached policy per schedule, paired cells,
the table beside the paper's, and config errors before any training."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from recipe_utils import load_recipe, recipe_config, run_recipe

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "tabletop_schedules" / "run.py"
recipe = load_recipe("tabletop_schedules")


#: a second training seed of uniform and a headline cell on more init states
EXTRA = ("extra_seeds=[1]", "seed_schedules=[uniform]", "headline=[uniform@1,uniform@10]",
         "headline_init_states=3")  # fmt: skip


def run(*overrides):
    return run_recipe("tabletop_schedules/run.py", *overrides)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("schedules")
    done = run("preset=ci", f"out_dir={out}", "schedules=[uniform,pure_noise]", "parallel_runs=2",
               *EXTRA)  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out, done.stdout


def test_each_schedule_is_trained_and_evaluated_on_the_same_episodes(study):
    out, _ = study
    every = json.loads((out / "results.json").read_text())["rows"]
    rows = [
        r for r in every if r["experiment"] == "tabletop_schedules" and "[" not in r["schedule"]
    ]
    cells = {(r["schedule"], r["fs"], r["suite"]) for r in rows}
    assert cells == {
        ("uniform", 1, "goal"),
        ("uniform", 10, "goal"),
        ("uniform", 1, "all"),
        ("uniform", 10, "all"),
        ("pure_noise", 1, "goal"),
        ("pure_noise", 1, "all"),
    }  # pure noise at fs=1 only, as in the paper
    assert all(r["n"] == 4 and r["r"] == 4 and r["H"] == 4 for r in rows)
    summary = (out / "summary.md").read_text()
    assert "The paper (standard LIBERO" in summary and "| uniform | 10 | 93.2 |" in summary
    assert "(4) pure noise is competitive" in summary and "McNemar p" in summary
    assert "First bar (uniform, fs=10, mean over goal >= 60%): 0.0%" in summary  # ci: meaningless
    assert (out / "figure_schedules.png").stat().st_size > 0


def test_a_second_seed_and_the_headline_cells_are_reported_beside_the_table(study):
    out, _ = study
    every = json.loads((out / "results.json").read_text())["rows"]
    seed = {
        (r["fs"], r["suite"], r["n"]) for r in every if r["schedule"] == "uniform [train.seed=1]"
    }
    assert seed == {(1, "goal", 4), (10, "goal", 4), (1, "all", 4), (10, "all", 4)}
    head = [r for r in every if r["experiment"] == "tabletop_schedules_headline"]
    assert {(r["schedule"], r["fs"], r["n"]) for r in head} == {
        ("uniform", 1, 6),
        ("uniform", 10, 6),
    }
    summary = (out / "summary.md").read_text()
    assert "## Training seeds" in summary and "| uniform [train.seed=1] | 10 |" in summary
    assert "## Headline cells: 6 episodes each (init states 0..2)" in summary
    assert "| uniform fs=1 | uniform fs=10 |" in summary
    assert len(json.loads((out / "results.json").read_text())["policies"]) == 3


def test_a_rerun_reads_every_cell_from_the_cache(study):
    out, _ = study
    episodes = sorted(out.glob("train/runs/*/closed_loop/*/episodes.jsonl"))
    before = [p.read_text() for p in episodes]
    again = run("preset=ci", f"out_dir={out}", "schedules=[uniform,pure_noise]")
    assert again.returncode == 0, again.stdout[-2000:]
    assert "cached: run" in again.stdout  # trained nothing
    assert [p.read_text() for p in episodes] == before  # ran no episode


def test_another_studys_cell_on_the_same_policy_is_not_read_as_this_table(study):
    import shutil

    out, _ = study
    summary = (out / "summary.md").read_text()
    cell = sorted(out.glob("train/runs/*/closed_loop/*"))[0]
    # a varied-set cell (shift_sweep) with the same fs and jobs, sorted first, every episode
    # flipped: a table read from it would change
    fake = cell.parent / "000000000000"
    shutil.copytree(cell, fake)
    identity = json.loads((fake / "eval_config.json").read_text())
    (fake / "eval_config.json").write_text(json.dumps({**identity, "perturbation": "varied"}))
    rows = [json.loads(line) for line in (fake / "episodes.jsonl").read_text().splitlines()]
    flipped = [{**r, "success": not r["success"]} for r in rows]
    (fake / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in flipped))
    try:
        again = run("preset=ci", f"out_dir={out}", "schedules=[uniform,pure_noise]")
        assert again.returncode == 0, again.stdout[-2000:]
        table = lambda text: [ln for ln in text.splitlines() if ln.startswith("| ")]  # noqa: E731
        assert table((out / "summary.md").read_text()) == table(summary)
    finally:
        shutil.rmtree(fake)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["schedules=[uniform,uniform]"], "lists one schedule twice"),
        (["schedules=['sheft(4)']"], "sheft"),
        (["closed_loop.init_states=0"], "init_states must be an integer >= 1"),
        (["fs=[0,10]"], "fs must be an integer >= 1"),
        (["train_overrides=[steps]"], "key=value"),
        (["parallel_runs=0"], "parallel_runs must be an integer >= 1"),
        (["extra_seeds=[1,1]"], "extra_seeds must be distinct integers >= 0"),
        (["extra_seeds=[-1]"], "extra_seeds must be distinct integers >= 0"),
        (["extra_seeds=[0]"], "the preset's own train.seed"),
        (["extra_seeds=[1]", "seed_schedules=['shift(16)']"], "seed_schedules must name"),
        (["headline=[uniform]"], "headline entries are schedule@fs"),
        (["headline=['uniform@x']"], "headline entries are schedule@fs"),
        (["headline=['uniform@3']"], "is not a cell of the study"),
        (["headline=['shift(8)@1']"], "is not a cell of the study"),
        (["headline=['uniform@1','uniform@1']"], "twice"),
        (["headline=['uniform@1']", "headline_init_states=0"], "headline_init_states"),
    ],
)
def test_bad_config_is_refused_before_training(overrides, match):
    with pytest.raises(ValueError, match=match):
        recipe.validate(recipe_config("tabletop_schedules", *overrides))


def _rows(rates: dict, n: int = 10) -> list[dict]:
    """Uniform fs=10 episodes with the given success rate per suite."""
    return [
        {"schedule": "uniform", "fs": 10, "suite": suite, "success": k < round(rate * n)}
        for suite, rate in rates.items()
        for k in range(n)
    ]


def test_first_bar_reports_a_weak_policy_as_not_met():
    weak = recipe.first_bar(_rows({"spatial": 0.9, "object": 0.0, "goal": 0.8}))  # mean 56.7%
    assert "56.7%" in weak and "NOT met" in weak
    strong = recipe.first_bar(_rows({"spatial": 0.8, "object": 0.2, "goal": 0.9, "long": 0.0}))
    assert "63.3%" in strong and ": met." in strong  # long does not count toward the bar
    assert recipe.first_bar([]).startswith("First bar: no uniform fs=10 cell")


def _paired(rates: dict, n: int = 40) -> list[dict]:
    """Episodes of each (schedule, fs) on the same n jobs, the first ``rate * n`` succeeding."""
    return [
        {"schedule": s, "fs": fs, "suite": "goal", "task": 0, "init_index": k, "seed": 0,
         "success": k < round(rate * n)}
        for (s, fs), rate in rates.items()
        for k in range(n)
    ]  # fmt: skip


@pytest.mark.parametrize("strong", [True, False])
def test_the_schedule_claims_are_decided_by_code_and_their_sentences_read_back(strong):
    """Each claim's verdict comes from its paired test, not from its sentence; the sentence
    that results.json keeps parses back to the same text and verdict."""
    from torchrl_flowvla.experiments.claims import Claim

    s4 = "shift(4.0, uniform)"
    high, low = (0.9, 0.2) if strong else (0.2, 0.9)
    rows = _paired(
        {("uniform", 1): 0.5, ("uniform", 10): 0.5, (s4, 1): high, (s4, 10): low,
         ("shift(8.0, uniform)", 1): 0.5, ("shift(8.0, uniform)", 10): 0.1,
         ("pure_noise", 1): high}
    )  # fmt: skip
    made = recipe.claims(rows)
    assert [c.text[:3] for c in made] == ["(1)", "(2)", "(3)", "(4)"]
    # (1) holds for shift(4) only when strong, never for shift(8): "holds for k of 2" is
    # undecided; (3) shift(8) loses most at fs=10 in both
    assert [c.holds for c in made] == (
        [None, True, True, True] if strong else [None, False, True, False]
    )
    for c in made:
        back = Claim.parse(str(c))
        assert (back.text, back.holds) == (c.text, c.holds), str(c)


@pytest.mark.parametrize("one_step", [0.9, 0.1])
def test_the_headline_claim_is_a_paired_test_of_shift4_fs1_against_uniform_fs10(one_step):
    from torchrl_flowvla.experiments.claims import Claim

    s4 = "shift(4.0, uniform)"
    rows = _paired({("uniform", 10): 0.5, (s4, 1): one_step, (s4, 10): 0.5})
    made = recipe.headline_claims(rows)
    assert [c.text[:3] for c in made] == ["(H)", "(2)"]
    assert made[0].holds is (one_step > 0.5) and made[1].holds is (one_step > 0.5)
    assert "(headline cells)" in made[1].text
    for c in made:
        back = Claim.parse(str(c))
        assert (back.text, back.holds) == (c.text, c.holds), str(c)
    assert recipe.headline_claims(_paired({("uniform", 1): 0.5})) == []
