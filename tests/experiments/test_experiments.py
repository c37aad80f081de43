"""The tabletop pipeline as a library (torchrl_flowvla.experiments): its composed config is
Hydra's, its keys find every committed policy, and parallel trainings come back as values."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_flowvla.components import make_time_sampler
from torchrl_flowvla.experiments import digest, tabletop

ROOT = Path(__file__).resolve().parents[2]
#: the committed demo set (python -m torchrl_flowvla.data.tabletop_demos n=50, mujoco 4.0.1)
DATASET = {
    "committed_steps": 213434, "format_version": 2,
    "suites": ["spatial", "object", "goal", "long"], "tasks": list(range(10)),
    "n_per_task": 50, "image_size": 64, "expert_seed": 0, "init_set": "demo",
    "state_dim": 8, "action_dim": 4,
}  # fmt: skip


def hydra_compose(preset: str, overrides: list[str]) -> dict:
    with initialize_config_dir(str(tabletop.conf_dir()), version_base="1.3"):
        cfg = compose("config", overrides=[f"preset={preset}", *overrides])
    out = OmegaConf.to_container(cfg, resolve=True)
    out.pop("hydra", None)
    return out


#: the version-2 demo sets of preset cpu40 (plain, and DART at noise 0.1: long/9 keeps 14)
DATASET_V2 = {**DATASET, "committed_steps": 210218, "suite_version": 2}
DATASET_V2_DART = {**DATASET, "committed_steps": 203949, "dart_noise": 0.1, "suite_version": 2}


@pytest.mark.parametrize(
    "dataset, overrides, key",
    [
        (DATASET_V2_DART, [], "a41c36c68748"),
        (DATASET_V2, ["data.dart_noise=0.0"], "bb5456b010d8"),
    ],
)
def test_the_cpu40_committed_runs_are_found(dataset, overrides, key):
    """The two cpu40 runs (results/tabletop_cpu40/{dart,plain}) under the preset as it is
    now: data.suite_version and data.dart_noise, recorded by the dataset, stay out of the
    key."""
    cfg = tabletop.compose_config("cpu40", ["data.path=/unused", "threads=1", *overrides])
    assert tabletop.run_key(cfg, dataset) == key
    plain = "plain" if "dart_noise" not in dataset else "dart"
    assert (ROOT / "results" / "tabletop_cpu40" / plain / "runs" / key / "policy.pt").exists()


@pytest.mark.parametrize("preset", ["ci", "quick", "cpu", "paper_tiny"])
def test_compose_config_is_hydras_composition(preset):
    overrides = [
        "out_dir=/tmp/unused",
        "schedule=uniform",
        "data.tasks=[0,1]",
        "train.steps=16000",
        "closed_loop={suites:null,tasks:null,init_states:3,fs:[1],replan:10,seed:0,"
        "workers:1,videos:0}",
    ]
    ours = OmegaConf.to_container(tabletop.compose_config(preset, overrides), resolve=True)
    theirs = hydra_compose(preset, overrides)
    assert (
        ours.pop("preset_name") == preset and theirs.pop("preset_name") is None
    )  # Hydra's: its choice
    assert ours == theirs


def test_compose_config_refuses_an_unknown_preset():
    with pytest.raises(ValueError, match="no preset 'cpu_big'.*'cpu'"):
        tabletop.compose_config("cpu_big")


def test_digest_is_the_key_every_committed_folder_is_named_by():
    blob = {"b": [1, 2], "a": {"z": None, "y": "shift(4.0, uniform)"}}
    legacy = hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:12]
    assert digest(blob) == legacy and len(digest(blob, 16)) == 16


@pytest.mark.parametrize("schedule", ["uniform", "shift(3)", "shift(4)", "shift(8)", "pure_noise"])
def test_the_schedule_studys_committed_policies_are_found(schedule):
    """The cpu schedule study's policies, composed from the package's configs and keyed by
    run_key, are the committed run folders (nothing to migrate)."""
    conf = tabletop.conf_dir("tabletop_schedules")
    preset = OmegaConf.load(conf / "preset" / "cpu.yaml")
    cfg = tabletop.compose_config(
        str(preset.train_preset), list(preset.train_overrides), {"schedule": schedule}
    )
    run_dir = ROOT / "results" / "tabletop_schedules" / "cpu" / "train" / "runs"
    key = tabletop.run_key(cfg, DATASET)
    assert (run_dir / key / "policy.pt").exists(), (schedule, key, sorted(run_dir.iterdir()))
    results = json.loads((run_dir / key / "results.json").read_text())
    assert results["run"] == key and results["schedule"] == make_time_sampler(schedule).spec


def test_train_many_trains_in_processes_and_returns_the_run_folders(tmp_path):
    """Two ci trainings at once, each in its own process: their folders are the run keys of
    their configs; asked again, both are read from the cache, untouched."""
    data = {"data.path": str(tmp_path / "data")}
    first = tabletop.compose_config(
        "ci", ["train.steps=10"], {"out_dir": str(tmp_path / "a"), **data}
    )
    ((a, cell),) = tabletop.train_many([first])  # it writes the demos, alone
    assert cell is None and a.parent == tmp_path / "a" / "runs"
    second = tabletop.compose_config(
        "ci", ["train.steps=10", "schedule=uniform"], {"out_dir": str(tmp_path / "b"), **data}
    )
    both = tabletop.train_many([first, second], workers=2)
    assert [d for d, _ in both][0] == a
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos

    demos = TabletopDemos(tmp_path / "data")
    assert both[1][0].name == tabletop.run_key(second, tabletop.dataset_identity(demos))
    stamps = [(d / "policy.pt").stat().st_mtime_ns for d, _ in both]
    again = tabletop.train_many([first, second], workers=2)
    assert [d for d, _ in again] == [d for d, _ in both]
    assert [(d / "policy.pt").stat().st_mtime_ns for d, _ in again] == stamps
    assert tabletop.finished_run_dir(second) == both[1][0]


def test_train_many_refuses_a_bad_worker_count():
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got True"):
        tabletop.train_many([], workers=True)


def test_every_committed_cell_finds_its_policy():
    """Each committed cell's eval_config.json names its policy by a digest of the config and
    weights; loading the cached policy.pt today gives one of the digests the Evaluator
    accepts for it, so rerunning any study reads its cells instead of refusing them."""
    from torchrl_flowvla.evaluation.store import LEVER_BATCHES, policy_digests
    from torchrl_flowvla.policies.checkpoint import load_policy
    from torchrl_flowvla.policies.config import LEVER_DEFAULTS

    assert sorted(n for b in LEVER_BATCHES for n in b) == sorted(LEVER_DEFAULTS)
    cells = sorted((ROOT / "results").glob("**/closed_loop/*/eval_config.json"))
    assert len(cells) >= 71
    lost = []
    for path in cells:
        policy = load_policy(path.parents[2] / "policy.pt", "cpu")
        if json.loads(path.read_text())["policy"] not in policy_digests(policy):
            lost.append(str(path.relative_to(ROOT)))
    assert not lost, lost


def test_console_commands_point_at_functions_that_exist():
    import importlib

    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"flowvla-train", "flowvla-evaluate", "flowvla-serve", "flowvla-reproduce"} <= set(
        scripts
    )
    for target in scripts.values():
        module, name = target.split(":")
        assert callable(getattr(importlib.import_module(module), name)), target


def test_the_registry_orders_every_experiment_after_what_it_reads():
    from torchrl_flowvla.experiments import registry
    from torchrl_flowvla.experiments.tabletop.studies import MODULES

    stages = [[e.name for e in stage] for stage in registry.stages()]
    assert stages == [
        ["toy_ring", "mnist_image_to_text", "class_to_image", "tabletop_vla", "tabletop_schedules"],
        ["tabletop_conditions", "tabletop_horizon", "tabletop_replan", "tabletop_robustness"],
        ["tabletop_padded", "tabletop_shift_sweep"],
        ["tabletop_profiles"],
    ]
    done = set()
    for stage in registry.stages():
        assert all(set(e.depends) <= done for e in stage)
        done |= {e.name for e in stage}
    assert set(MODULES) == set(registry.STUDIES)
    assert {e.study for e in registry.EXPERIMENTS if e.kind == "study"} == set(registry.STUDIES)
    ranks = [e.paper_rank for e in registry.PAPER_ITEMS]
    assert ranks == sorted(ranks) and len(set(ranks)) == len(ranks)
    with pytest.raises(ValueError, match="unknown experiment 'toy'.*'toy_ring'"):
        registry.get("toy")


def test_paper_md_regenerates_unchanged_but_its_date(tmp_path):
    """PAPER.md written from the committed results by the registry equals the committed one
    (every table and claim line), but for the line naming when it was written."""
    import shutil

    from torchrl_flowvla.paper_report import write_paper

    root = tmp_path / "results"
    shutil.copytree(ROOT / "results", root, ignore=shutil.ignore_patterns("*.pt", "*.mp4"))
    text = write_paper(root, "cpu").read_text().splitlines()
    committed = (ROOT / "results" / "PAPER.md").read_text().splitlines()
    assert len(text) == len(committed)
    moved = [(a, b) for a, b in zip(committed, text, strict=True) if a != b]
    assert len(moved) == 1 and moved[0][0].startswith("Written by"), moved[:3]


def test_a_cell_of_another_policy_is_still_refused(tmp_path):
    """The older digest forms the Evaluator accepts are forms of the SAME policy: a cell
    written by one committed policy is refused for another, and accepted, untouched, for its
    own."""
    import shutil

    from torchrl_flowvla.evaluation.config import EvalConfig
    from torchrl_flowvla.evaluation.store import CellStore, policy_digests
    from torchrl_flowvla.policies import load_policy

    runs = ROOT / "results" / "tabletop_schedules" / "cpu" / "train" / "runs"
    cell = runs / "e406ff50c234" / "closed_loop" / "60679faf8b64"
    stored = json.loads((cell / "eval_config.json").read_text())
    fields = ("suites", "tasks", "init_states", "init_indices", "fs", "replan", "seed")
    config = EvalConfig(
        **{k: stored[k] for k in fields},
        max_steps=stored.get("max_steps"),
        suite_version=stored.get("suite_version", 1),  # a committed cell: version 1
    )
    shutil.copy(cell / "eval_config.json", tmp_path / "eval_config.json")

    def claim(run_key: str) -> None:
        digest, *legacy = policy_digests(load_policy(runs / run_key / "policy.pt"))
        identity = {"policy": digest, "label": stored["label"], **config.identity()}
        CellStore(tmp_path, config).claim(identity, legacy=tuple(legacy))

    claim("e406ff50c234")  # its own policy, under the older digest form: accepted as written
    assert json.loads((tmp_path / "eval_config.json").read_text()) == stored
    with pytest.raises(ValueError, match=r"different evaluation \(differing: \['policy'\]\)"):
        claim("90518f60d136")  # the shift(4) policy


def test_compare_results_finds_a_moved_table(tmp_path):
    """scripts/compare_results.py, the regeneration check: equal trees pass; a changed
    success line or a changed row fails; a changed wall time does not."""
    import subprocess
    import sys

    def tree(root, rate, wall, value):
        (root / "s").mkdir(parents=True)
        (root / "s" / "summary.md").write_text(
            f"| uniform | 1 | {rate} |\nTotal wall time {wall} s.\n"
        )
        rows = {"rows": [{"metric": "success", "value": value}], "claims": ["c"]}
        (root / "s" / "results.json").write_text(json.dumps(rows))
        return root

    def compare(a, b):
        script = ROOT / "scripts" / "compare_results.py"
        return subprocess.run([sys.executable, str(script), str(a), str(b)], capture_output=True)

    base = tree(tmp_path / "a", 65.0, 10, 0.65)
    assert compare(base, tree(tmp_path / "b", 65.0, 99, 0.65)).returncode == 0
    assert compare(base, tree(tmp_path / "c", 66.0, 10, 0.65)).returncode == 1
    assert compare(base, tree(tmp_path / "d", 65.0, 10, 0.66)).returncode == 1


def test_claims_are_dataclasses_with_a_three_valued_verdict():
    """Every committed claim reads back as a Claim whose sentence is unchanged; its
    ``holds`` is True, False, or None for a direction without significance."""
    from torchrl_flowvla.experiments import registry
    from torchrl_flowvla.experiments.claims import Claim

    c = Claim.parse("x beats y (the paper: 5 vs 4): holds (not significant): 40% vs 25% (p=0.45)")
    assert (c.text, c.holds, c.why) == (
        "x beats y (the paper: 5 vs 4)",
        None,
        "40% vs 25% (p=0.45)",
    )
    assert Claim.parse("a: does not hold: -4.2 points").holds is False
    assert Claim.parse("the profiles rise toward data: hold. spatial 1.0").holds is True
    assert Claim.parse("no verdict here").holds is None
    assert Claim.parse("pure noise is no worse: fails: fs=1 20% vs 40%").holds is False
    assert Claim.parse("r=1 looks worse: holds for 3 of 5 (uniform ...)").holds is None
    assert str(Claim("a claim", True, "3 vs 2")) == "a claim: holds: 3 vs 2"
    seen = 0
    for experiment in registry.EXPERIMENTS:
        for folder in (ROOT / "results" / experiment.name).glob("*"):
            if not (folder / "results.json").exists():
                continue
            claims = experiment.read_claims(folder)
            if claims is None:
                continue
            data = json.loads((folder / "results.json").read_text())
            if experiment.claims is None:  # sentences written by the experiment
                assert [str(c) for c in claims] == data["claims"]
            assert all(isinstance(c, Claim) and c.holds in (True, False, None) for c in claims)
            seen += len(claims)
    assert seen >= 20


def test_a_judged_claim_must_read_back_as_decided():
    from torchrl_flowvla.experiments.claims import Claim

    c = Claim.judged("shift(4) beats uniform", False, "does not hold", "40% vs 60%")
    assert str(c) == "shift(4) beats uniform: does not hold: 40% vs 60%"
    assert (Claim.parse(str(c)).text, Claim.parse(str(c)).holds) == (c.text, False)
    partial = Claim.judged("a beats b at each H", None, "holds at 2 of 3", "(...)", sep=" ")
    assert Claim.parse(str(partial)).holds is None
    with pytest.raises(ValueError, match="reads back as holds=None"):
        Claim.judged("a beats b at each H", True, "holds at 2 of 3", "(...)", sep=" ")
