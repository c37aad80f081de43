"""The paper's remaining studies and the one-command reproduction, at the ci preset: every
recipe runs in order, each study writes its table, figure and claims, PAPER.md covers every
table and figure of the paper; bad input is refused before any work, and a corrupt cached
cell or policy is refused and recomputed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_utils import ROOT, recipe_config

from torchrl_flowvla.envs import get_task
from torchrl_flowvla.envs.perturbations import make_varied_variant, varied_factors
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.experiments.registry import PAPER_ITEMS, STEPS, STUDIES

STUDY = ROOT / "recipes" / "tabletop_studies" / "run.py"
FIGURES = {
    "conditions": "figure_conditions.png",
    "horizon": "figure_horizon.png",
    "replan": "figure_replan.png",
    "padded": "figure_padded.png",
    "robustness": "figure_robustness.png",
    "shift_sweep": "figure_shift_sweep.png",
    "profiles": "figure_profiles.png",
}


def run_study(study: str, root: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(STUDY), f"study={study}", "preset=ci", f"root={root}", *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )


def study_module():
    from recipe_utils import load_recipe

    return load_recipe("tabletop_studies")


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    root = tmp_path_factory.mktemp("paper")
    done = subprocess.run(
        [sys.executable, "-m", "torchrl_flowvla.reproduce", "preset=ci", f"root={root}", "jobs=2"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return root


def test_reproduce_runs_every_recipe_in_order_and_writes_paper_md(paper):
    record = json.loads((paper / "reproduce_ci.json").read_text())
    assert list(record) == list(STEPS) and all(r["exit"] == 0 for r in record.values())
    text = (paper / "PAPER.md").read_text()
    for item in PAPER_ITEMS:
        assert f"## {item.section}" in text
        if item.runnable:
            assert f"({item.name}/ci/summary.md)" in text
    assert text.count("not testable here") >= 2  # the full encoder and the real robot
    claims = [line for line in text.splitlines() if line.startswith("- ")]
    reports = [e for e in PAPER_ITEMS if e.kind == "report"]  # measured at their own preset
    assert reports and all(f"not run yet at preset `{e.preset}`" in text for e in reports)
    claims = [c for c in claims if "not run yet" not in c]
    assert claims and all("not testable" in c for c in claims)  # ci never claims a result


def test_each_study_writes_results_summary_figure_and_claims(paper):
    for study in STUDIES:
        folder = paper / f"tabletop_{study}" / "ci"
        results = json.loads((folder / "results.json").read_text())
        assert results["experiment"] == f"tabletop_{study}" and results["rows"]
        assert results["claims"], study
        assert (folder / FIGURES[study]).stat().st_size > 0
        summary = (folder / "summary.md").read_text()
        assert "claims at this scale" in summary
    rows = json.loads((paper / "tabletop_replan/ci/results.json").read_text())["rows"]
    assert {r["r"] for r in rows} == {1, 4} and {r["fs"] for r in rows} == {1, 10}
    conditions = (paper / "tabletop_conditions/ci/summary.md").read_text()
    assert "no state (mask)" in conditions and "no state (drop)" in conditions
    assert "| no state | 0.4 |" in conditions  # the paper's goal column beside ours
    horizon = json.loads((paper / "tabletop_horizon/ci/results.json").read_text())["rows"]
    assert {r["H"] for r in horizon} == {2, 4} and all(r["r"] == r["H"] for r in horizon)


def test_a_corrupt_cached_cell_is_refused_and_recomputed(paper):
    cells = sorted(paper.glob("tabletop_schedules/ci/train/runs/*/closed_loop/*/eval_config.json"))
    robust = [c.parent for c in cells if '"perturbation": "lighting"' in c.read_text()]
    assert len(robust) == 1
    cell = robust[0]
    before = (cell / "episodes.jsonl").read_text()
    lines = before.splitlines()
    lines[0] = '{"suite": "goal", "task": "six", "success": 3}'  # parses, but is no episode
    (cell / "episodes.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:10])
    done = run_study("robustness", paper)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "corrupt episode rows refused" in done.stderr
    after = sorted(
        json.loads(x)["init_index"] for x in (cell / "episodes.jsonl").read_text().splitlines()
    )
    assert after == sorted(json.loads(x)["init_index"] for x in before.splitlines())
    rerun = {
        (
            json.loads(x)["fs"],
            json.loads(x)["init_index"],
            json.loads(x)["task"],
            json.loads(x)["success"],
        )
        for x in (cell / "episodes.jsonl").read_text().splitlines()
    }
    assert rerun == {
        (
            json.loads(x)["fs"],
            json.loads(x)["init_index"],
            json.loads(x)["task"],
            json.loads(x)["success"],
        )
        for x in before.splitlines()
    }  # recomputed, same numbers

    (cell / "eval_config.json").write_text("{not json")
    done = run_study("robustness", paper)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "eval_config.json is corrupt; refused" in done.stderr
    assert list(cell.glob("corrupt-*/eval_config.json"))
    assert json.loads((cell / "eval_config.json").read_text())["perturbation"] == "lighting"


def test_a_corrupt_cached_policy_is_refused_and_recomputed(paper):
    (policy,) = paper.glob("tabletop_conditions/ci/train/runs/*/policy.pt")
    policy.write_bytes(b"not a checkpoint")
    done = run_study("conditions", paper)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "cached policy refused" in done.stdout
    assert policy.stat().st_size > 1000 and (policy.parent / "policy.pt.corrupt").exists()


def test_train_missing_false_reports_the_cached_and_trains_nothing(paper, tmp_path):
    out = tmp_path / "conditions"
    runs = lambda: sorted(paper.glob("tabletop_conditions/ci/train/runs/*"))  # noqa: E731
    before = runs()
    done = run_study(
        "conditions",
        paper,
        "train_missing=false",
        "conditions.components=[state,image]",
        f"out_dir={out}",
    )
    assert done.returncode == 0, done.stderr[-3000:]
    summary = (out / "summary.md").read_text()
    assert "Pending (train_missing=false; not trained yet): no image (drop)." in summary
    assert "| no image (mask) |" in summary and "| no state (drop) |" in summary
    assert runs() == before  # nothing trained
    record = json.loads((out / "results.json").read_text())
    assert record["pending"] == ["image (drop)"] and "train_missing=false" in record["overrides"]
    done = run_study("horizon", paper, "train_missing=false", "horizon.H=[3]", f"out_dir={out}")
    assert done.returncode != 0 and "not trained yet" in done.stderr


# -- bad input, refused before any work ----------------------------------------------------------
def validate(*overrides, data_path=None):
    cfg = recipe_config("tabletop_studies", *overrides)
    cfg.root, cfg.preset_name = "/tmp/unused", "ci"
    if data_path is not None:
        cfg.data_path = str(data_path)
    study_module().validate(cfg)


def test_unknown_study_and_unknown_drop_component_are_refused():
    with pytest.raises(ValueError, match="unknown study 'nope'"):
        validate("study=nope")
    with pytest.raises(ValueError, match=r"unknown components \['eyes'\]"):
        validate("study=conditions", "conditions.components=[eyes]")


def test_an_H_the_dataset_cannot_supply_is_refused(tmp_path):
    episodes = [{"suite": "goal", "task": t, "length": 33} for t in (6, 8)]
    (tmp_path / "manifest.json").write_text(json.dumps({"episodes": episodes}))
    with pytest.raises(ValueError, match="H=40 is longer than the shortest demo"):
        validate("study=horizon", "horizon.H=[4,40]", data_path=tmp_path)


def test_r_above_H_is_refused():
    with pytest.raises(ValueError, match="replan.r=8 exceeds the horizon H=4"):
        validate("study=replan", "replan.r=[1,8]")


def test_a_probe_that_cannot_apply_is_refused():
    with pytest.raises(ValueError, match="cannot apply to any of the suites"):
        validate(
            "study=robustness",
            "robustness.probes=[swap_positions]",
            "closed_loop.suites=[spatial]",
            "closed_loop.tasks=[0]",
        )
    with pytest.raises(ValueError, match="not defined for spatial/0"):
        EvalConfig(suites=["spatial"], tasks=[0], perturbation="swap_positions")
    with pytest.raises(ValueError, match="unknown perturbation 'fog'"):
        EvalConfig(suites=["goal"], tasks=[6], perturbation="fog")
    with pytest.raises(ValueError, match="mask must list distinct components"):
        EvalConfig(suites=["goal"], tasks=[6], mask=["eyes"])


def test_a_bad_position_cell_is_refused():
    with pytest.raises(ValueError, match="position_init_states must be an integer >= 1"):
        validate(
            "study=robustness",
            "robustness.position_schedules=[uniform]",
            "robustness.position_init_states=0",
        )
    with pytest.raises(ValueError, match="sheft"):
        validate("study=robustness", "robustness.position_schedules=['sheft(4)']")


def test_the_position_cells_stand_beside_libero_pros_position_test(tmp_path):
    done = run_study(
        "robustness",
        tmp_path / "root",
        f"out_dir={tmp_path}",
        "robustness.probes=[lighting]",
        "robustness.position_schedules=[uniform,'shift(4)']",
        "robustness.position_init_states=3",
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    summary = (tmp_path / "summary.md").read_text()
    assert "## Beside LIBERO-Pro's Position: `layout_shuffle` on the object suite" in summary
    assert "(6 episodes per cell" in summary  # tasks 6 and 8, 3 init states each
    assert "| ours, uniform |" in summary and "| ours, shift(4.0, uniform) |" in summary
    assert (
        "| LIBERO-Pro Position, pi0 (its own decoding; the range over its four suites) | 0 |"
        in summary
    )
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    position = [r for r in rows if r["experiment"] == "tabletop_robustness_position"]
    assert {(r["schedule"], r["fs"], r["suite"]) for r in position} == {
        (s, fs, suite)
        for s in ("uniform", "shift(4.0, uniform)")
        for fs in (1, 10)
        for suite in ("object", "all")
    }
    assert all(r["n"] == 6 for r in position)


def test_older_cells_keep_their_keys():
    identity = EvalConfig(suites=["goal"], tasks=[6]).identity()
    assert "perturbation" not in identity and "mask" not in identity
    assert EvalConfig(suites=["goal"], tasks=[6], mask=["state"]).identity()["mask"] == ["state"]


def test_the_varied_set_is_seeded_fixed_and_mild():
    spec = get_task("goal", 6)
    draws = [varied_factors(spec, i) for i in range(20)]
    assert draws == [varied_factors(spec, i) for i in range(20)]  # fixed
    assert all(d and all(0.3 <= a <= 0.7 for a in d.values()) for d in draws)
    assert len({tuple(sorted(d)) for d in draws}) > 3  # combinations vary across episodes
    k = next(i for i, d in enumerate(draws) if "distractor" in d)
    assert len(make_varied_variant(spec, k).spec.objects) == len(spec.objects) + 1


def test_readiness_and_its_rank_correlation():
    study_module()
    from torchrl_flowvla.experiments.tabletop.studies.profiles import readiness, spearman

    assert readiness([0.0, 0.5, 1.0], [1.0, 2.0, 3.0]) == (1.0, 0.0)  # minimum at the noise end
    assert readiness([0.0, 0.5, 1.0], [3.0, 1.0, 2.0]) == (3.0, 0.5)  # lowest mid-path
    assert spearman([1.0, 2.0, 3.0], [3.0, 2.0, 1.0]) == pytest.approx(-1.0)
    assert spearman([1.0, 1.0, 2.0], [1.0, 2.0, 3.0]) == pytest.approx(0.866, abs=1e-3)  # ties
    assert spearman([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]) is None  # a constant predictor


def test_pooled_cells_pair_on_the_condition_too():
    from torchrl_flowvla.evaluation.tables import EPISODE, paired_comparison

    def row(probe, success):
        return {
            "suite": "goal",
            "task": 6,
            "init_index": 0,
            "seed": 0,
            "probe": probe,
            "success": success,
        }

    a = [row("lighting", False), row("paraphrase", True)]
    b = [row("lighting", True), row("paraphrase", True)]
    with pytest.raises(ValueError, match="share an episode key"):
        paired_comparison(a, b)  # two probes' episodes would collapse into one
    c = paired_comparison(a, b, keys=("probe", *EPISODE))
    assert c["n"] == 2 and c["b01"] == 1 and c["b10"] == 0


def test_condition_claims_come_out_badly_when_the_rows_say_so():
    study_module()
    from torchrl_flowvla.experiments.tabletop.studies.conditions import check_claims

    def rows(recipe, successes):
        return [
            {
                "recipe": recipe,
                "suite": s,
                "task": 0,
                "init_index": i,
                "seed": 0,
                "fs": 1,
                "success": ok,
            }
            for s in ("spatial", "goal")
            for i, ok in enumerate(successes)
        ]

    full = rows("full", [True] * 20)
    dead = check_claims(full + rows("no state (drop)", [False] * 20), ["spatial", "goal"], 1)
    [state] = [c for c in dead if c.text.startswith("no state is catastrophic")]
    assert state.holds is True and ": holds:" in str(state)
    alive = check_claims(full + rows("no state (drop)", [True] * 20), ["spatial", "goal"], 1)
    [state] = [c for c in alive if c.text.startswith("no state is catastrophic")]
    assert state.holds is False and "does not hold" in str(state)
    assert any("0 of 1 degrade" in str(c) for c in alive)  # removing it did not hurt


def test_padded_claims_follow_the_papers_sign_per_cell():
    study_module()
    from torchrl_flowvla.experiments.tabletop.studies.padded import check_claims

    def rows(schedule, fs, supervision, n_success):
        return [
            {
                "schedule": schedule,
                "supervision": supervision,
                "suite": "long",
                "task": 0,
                "init_index": i,
                "seed": 0,
                "fs": fs,
                "success": i < n_success,
            }
            for i in range(20)
        ]

    s3 = "shift(3.0, uniform)"
    # Mask4 ahead at fs=1 (the paper's sign) and at fs=10 (where the paper has Full32 ahead).
    cells = rows(s3, 1, "Mask4", 18) + rows(s3, 1, "Full32", 2)
    cells += rows(s3, 10, "Mask4", 12) + rows(s3, 10, "Full32", 8)
    fs1, fs10 = check_claims(cells)
    assert fs1.text.startswith(f"{s3}, fs=1: Mask beats Full32") and fs1.holds is True
    assert "holds (significant)" in str(fs1)
    assert fs10.text.startswith(f"{s3}, fs=10: Full32 beats Mask") and fs10.holds is False
    assert "does not hold" in str(fs10)


def test_paper_md_marks_a_step_partial_from_its_results_not_a_later_killed_run(tmp_path):
    from torchrl_flowvla.paper_report import write_paper

    def step(name, **record):
        folder = tmp_path / name / "ci"
        (folder / ".hydra").mkdir(parents=True)
        (folder / ".hydra" / "overrides.yaml").write_text("- preset=ci\n")  # a later full run
        (folder / "summary.md").write_text("# s\n")
        (folder / "results.json").write_text(json.dumps({"policies": [], **record}))

    step("tabletop_conditions", pending=["image (drop)"], overrides=["preset=ci"])
    step("tabletop_horizon", pending=[], overrides=["preset=ci", "horizon.H=[10,20]"])
    step("tabletop_padded", pending=[], overrides=["preset=ci"])
    table = write_paper(tmp_path, "ci").read_text()
    assert "| tabletop_conditions | 0 | - | partial (pending: image (drop)) |" in table
    assert "| tabletop_horizon | 0 | - | partial (horizon.H=[10,20]) |" in table
    assert "| tabletop_padded | 0 | - | done |" in table


def test_paper_md_names_each_sections_preset_and_suite_version(tmp_path):
    """Each section names the preset, the suite version of the policies it used and their
    demos (the tabletop_vla preset's: DART at cpu40, plain at cpu); a
    section the registry also shows at cpu40 gets its cpu40 result after the page's, and a
    compute row of its own."""
    from torchrl_flowvla.paper_report import write_paper

    def step(preset, version, train_s):
        run = tmp_path / "runs" / f"{preset}_run"
        run.mkdir(parents=True)
        record = {"suite_version": version} if version > 1 else {}
        (run / "results.json").write_text(json.dumps({"train_seconds": train_s, **record}))
        folder = tmp_path / "tabletop_schedules" / preset
        folder.mkdir(parents=True)
        (folder / "summary.md").write_text(f"# s\n\n## Ours\n\n| {preset} table |\n")
        results = {"policies": [str(run)], "compute_s": 7.0, "episodes_s": 3.0}
        (folder / "results.json").write_text(json.dumps(results))

    step("cpu", 1, 10.0)
    step("cpu40", 2, 20.0)
    text = write_paper(tmp_path, "cpu").read_text()
    own = text.index(
        "**Ours (preset `cpu`, suite version 1, plain demos, 50 per task):** [tabletop_schedules/cpu/"
    )
    other = text.index(
        "**Ours (preset `cpu40`, suite version 2, DART demos (noise 0.1), 50 per task, "
        "whatever this page's):**"
    )
    assert own < text.index("| cpu table |") < other < text.index("| cpu40 table |")
    assert "| tabletop_schedules at `cpu40` | 7 | - | done |" in text
    assert "At preset `cpu40`: 23 s (0.0 h) more." in text
    assert "| tabletop_robustness at `cpu40`" in text  # listed, not run
