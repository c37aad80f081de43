"""The tabletop VLA training recipe: ci preset end to end, interruption and resume, the
held-out profile, and config/dataset errors raised before any work."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from recipe_utils import recipe_config

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "tabletop_vla" / "train.py"

from torchrl_flowvla.experiments import tabletop as recipe  # noqa: E402
from torchrl_flowvla.io import DatasetError  # noqa: E402
from torchrl_flowvla.policies import FlowVLAPolicy  # noqa: E402
from torchrl_flowvla.training.checkpoint import CheckpointError  # noqa: E402


def run(*overrides, timeout=600):
    return subprocess.run(
        [sys.executable, str(RECIPE), *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def config(*overrides):
    return recipe_config("tabletop_vla", *overrides)


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tvla_ci")
    first = run("preset=ci", f"out_dir={out}", "train.stop_after=15")  # an interruption
    assert first.returncode == 0, first.stderr[-3000:]
    assert "stopped at step 15" in first.stdout
    second = run("preset=ci", f"out_dir={out}")  # resumes from the step-10 checkpoint
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resuming from step 10" in second.stdout
    return out


def test_ci_preset_writes_results_profile_and_weights(ci_run):
    (run_dir,) = (ci_run / "runs").iterdir()
    for name in ("results.json", "summary.md", "figure_profile.png", "figure_training.png"):
        assert (run_dir / name).stat().st_size > 0, name
    results = json.loads((run_dir / "results.json").read_text())
    assert results["steps"] == 30 and results["schedule"] == "shift(4.0, uniform)"
    rows = [r for r in results["rows"] if r["metric"] == "heldout_v_mse"]
    assert [r["t"] for r in rows] == pytest.approx([0, 0.25, 0.5, 0.75, 1.0])
    assert all(r["H"] == 4 and r["value"] > 0 for r in rows)
    assert results["history"][-1]["step"] == 30
    policy = FlowVLAPolicy.from_checkpoint(run_dir / "policy.pt")
    assert policy.config.H == 4 and policy.config.vocab
    assert "tau = 1 - t" in (run_dir / "summary.md").read_text()


def test_ci_preset_evaluates_closed_loop_at_each_fs(ci_run):
    """Stage 5: 2 tasks x 2 init states at fs=1 and fs=2, paired, with latency per fs."""
    (run_dir,) = (ci_run / "runs").iterdir()
    (ev_dir,) = (run_dir / "closed_loop").iterdir()
    episodes = [json.loads(line) for line in (ev_dir / "episodes.jsonl").read_text().splitlines()]
    assert sorted((r["fs"], r["task"], r["init_index"]) for r in episodes) == sorted(
        (fs, task, i) for fs in (1, 2) for task in (6, 8) for i in (0, 1)
    )
    assert all(
        r["r"] == 4 and r["H"] == 4 and r["schedule"] == "shift(4.0, uniform)" for r in episodes
    )
    assert all(1 <= r["steps"] <= 40 for r in episodes)  # closed_loop.max_steps
    rows = json.loads((run_dir / "results.json").read_text())["rows"]
    success = [r for r in rows if r["metric"] == "success"]
    assert {(r["fs"], r["suite"]) for r in success} == {
        (1, "goal"),
        (2, "goal"),
        (1, "all"),
        (2, "all"),
    }
    assert all(r["n"] == 4 and 0 <= r["ci_low"] <= r["value"] <= r["ci_high"] <= 1 for r in success)
    latency = {r["fs"]: r["value"] for r in rows if r["metric"] == "query_latency_ms"}
    assert set(latency) == {1, 2} and all(v > 0 for v in latency.values())
    summary = (run_dir / "summary.md").read_text()
    assert "Paired fs=1 against fs=2" in summary and "McNemar p" in summary
    assert len(list((ev_dir / "videos").glob("*.mp4"))) == 4  # the first init of each task, per fs
    assert (ev_dir / "figure_success.png").stat().st_size > 0


def test_the_schedule_is_parsed_once_per_training_run(ci_run, tmp_path, monkeypatch):
    """The config boundary (``validate``) parses the schedule and writes back its canonical
    spec; the run key, the policy's config, its loss and the result rows take that value,
    so one training parses its schedule text exactly once."""
    from torchrl_flowvla.components import time_samplers

    monkeypatch.setattr(time_samplers, "_PARSED", {})  # as in a fresh process
    parsed, parse = [], time_samplers._parse_spec
    monkeypatch.setattr(
        time_samplers, "_parse_spec", lambda text: parsed.append(text) or parse(text)
    )
    cfg = config(
        f"out_dir={tmp_path}", f"data.path={ci_run}/data", "schedule=' shift( 3 )'",
        "train.steps=6", "train.checkpoint_every=3", "closed_loop=null",
    )  # fmt: skip
    recipe.train_and_evaluate(cfg)
    assert parsed == [" shift( 3 )"]
    results = json.loads((tmp_path / "results.json").read_text())
    spec = "shift(3.0, uniform)"  # the canonical spec
    assert results["schedule"] == spec and {r["schedule"] for r in results["rows"]} == {spec}


def test_rerun_of_a_finished_run_trains_nothing_and_rewrites_nothing(ci_run):
    (run_dir,) = (ci_run / "runs").iterdir()
    files = [run_dir / "results.json", run_dir / "summary.md", ci_run / "results.json"]
    before = [f.read_bytes() for f in files]
    (cell,) = (run_dir / "closed_loop").iterdir()
    latency = json.loads((cell / "latency.json").read_text())["median_ms"]
    rows = json.loads(before[0])["rows"]
    assert latency == {str(r["fs"]): r["value"] for r in rows if r["metric"] == "query_latency_ms"}
    again = run("preset=ci", f"out_dir={ci_run}")
    assert again.returncode == 0, again.stderr[-2000:]
    assert "cached: run" in again.stdout
    # the latency is not measured again, the wall time not rewritten: the files are as written
    assert [f.read_bytes() for f in files] == before


def test_corrupt_checkpoint_is_refused_on_resume(ci_run, tmp_path):
    import shutil

    out = tmp_path / "corrupt"
    shutil.copytree(ci_run, out)
    (run_dir,) = (out / "runs").iterdir()
    last = run_dir / "checkpoints" / (run_dir / "checkpoints" / "last").read_text()
    last.write_bytes(b"garbage")
    (run_dir / "policy.pt").unlink()  # not finished: the run resumes from its checkpoint
    proc = run("preset=ci", f"out_dir={out}")
    assert proc.returncode != 0 and "not a readable checkpoint" in proc.stderr


def test_corrupt_cached_policy_is_refused_and_recomputed(ci_run, tmp_path):
    import shutil

    from torchrl_flowvla.policies import FlowVLAPolicy

    out = tmp_path / "corrupt_policy"
    shutil.copytree(ci_run, out)
    (run_dir,) = (out / "runs").iterdir()
    (run_dir / "policy.pt").write_bytes(b"garbage")
    proc = run("preset=ci", f"out_dir={out}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "cached policy refused (cannot load the policy checkpoint" in proc.stdout
    assert (run_dir / "policy.pt.corrupt").read_bytes() == b"garbage"
    FlowVLAPolicy.from_checkpoint(run_dir / "policy.pt")  # recomputed, loads


@pytest.mark.parametrize(
    "override, error, needle",
    [
        ("schedule=cosine", ValueError, "unknown time schedule 'cosine'"),
        ("train.lr=0", ValueError, "lr must be > 0"),
        ("train.lr=-1", ValueError, "lr must be > 0"),
        ("train.warmup_steps=500", ValueError, "warmup_steps \\(500\\) is longer"),
        ("train.ema_decay=1.5", ValueError, "ema_decay must be in \\(0, 1\\)"),
        ("policy.drop=[smell]", ValueError, "unknown components \\['smell'\\]"),
        ("data.tasks=[12]", ValueError, "task must be an int in \\[0, 10\\)"),
        ("closed_loop.replan=8", ValueError, "replan=8 exceeds the policy's horizon H=4"),
    ],
)
def test_bad_config_fails_before_any_work(override, error, needle):
    with pytest.raises(error, match=needle):
        recipe.validate(config(override))


def test_dataset_of_another_image_size_is_refused(ci_run):
    from torchrl_flowvla.data.tabletop_dataset import TabletopDemos

    demos = TabletopDemos(ci_run / "data")
    with pytest.raises(
        DatasetError, match="image_size=64, the config asks for data.image_size=128"
    ):
        recipe.check_dataset(demos, config("data.image_size=128"))
    with pytest.raises(DatasetError, match="action_dim=4, the config asks for data.action_dim=7"):
        recipe.check_dataset(demos, config("data.action_dim=7"))
    with pytest.raises(DatasetError, match="holds 4 demos per task.*data.n_per_task=100"):
        recipe.check_dataset(demos, config("data.n_per_task=100"))


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    from torchrl_flowvla.training.config import TrainerConfig
    from torchrl_flowvla.training.trainer import Trainer

    trainer = Trainer(
        torch.nn.Linear(1, 1),
        torch.nn.Linear(1, 1).parameters(),
        None,
        TrainerConfig(steps=2, warmup_steps=1),
        out_dir=tmp_path,
        progress=False,
    )
    with pytest.raises(CheckpointError, match="resume=true but .* holds no checkpoint"):
        trainer.resume()


@pytest.mark.slow
def test_kill_9_and_resume_is_bit_identical(tmp_path):
    # a longer ci run killed with SIGKILL after its first checkpoint, then resumed
    common = ["preset=ci", "train.steps=400", "train.checkpoint_every=50", "logger=none"]
    full = run(*common, f"out_dir={tmp_path / 'full'}", timeout=900)
    assert full.returncode == 0, full.stderr[-2000:]
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, str(RECIPE), *common, f"out_dir={out}"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 600
    while time.time() < deadline and not list(out.glob("runs/*/checkpoints/ckpt-00000100.pt")):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    resumed = run(*common, f"out_dir={out}", timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "resuming from step" in resumed.stdout
    (a,) = (tmp_path / "full" / "runs").iterdir()
    (b,) = (out / "runs").iterdir()
    wa = torch.load(a / "policy.pt", weights_only=True)["state_dict"]
    wb = torch.load(b / "policy.pt", weights_only=True)["state_dict"]
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
