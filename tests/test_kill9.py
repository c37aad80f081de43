"""``kill -9`` at seeded random points of the demo writer and of an evaluation cell: after
every kill the same command resumes, and the final result equals an uninterrupted run's
(bit-identical demos; the same episode rows, none twice). The default suite kills each at
2 points; ``-m slow`` at 20."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

DEMO_CMD = [sys.executable, "-m", "torchrl_flowvla.data.tabletop_demos", "suites=[goal]",
            "tasks=[8]", "n=4", "workers=1"]  # fmt: skip


def kill_at(cmd: list[str], delays: list[float], env=None) -> int:
    """Starts ``cmd`` once per delay and ``kill -9``s it after that many seconds (or lets
    it finish first); then runs it to the end. Returns how many runs were killed."""
    killed = 0
    for delay in delays:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            killed += 1
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   env=env, timeout=600)  # fmt: skip
    return killed


def _delays(n: int, seed: int, low: float, high: float) -> list[float]:
    return [float(d) for d in np.random.default_rng(seed).uniform(low, high, n)]


def _same_demos(a, b) -> None:
    ma, mb = (json.loads((p / "manifest.json").read_text()) for p in (a, b))
    assert ma["episodes"] == mb["episodes"] and ma["committed_steps"] == mb["committed_steps"]
    assert ma.get("finalized") and mb.get("finalized")
    for path in sorted((b / "storage").rglob("*.memmap")):
        rel = path.relative_to(b)
        assert (a / rel).read_bytes() == path.read_bytes(), rel


@pytest.mark.parametrize("kills", [pytest.param(2), pytest.param(20, marks=pytest.mark.slow)])
def test_the_demo_writer_killed_at_random_points_resumes_bit_identical(tmp_path, kills):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    fresh = tmp_path / "fresh"
    t0 = time.monotonic()
    subprocess.run([*DEMO_CMD, f"out={fresh}"], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, env=env, timeout=600)  # fmt: skip
    full = time.monotonic() - t0  # start-up included: the kill points span the whole run
    out = tmp_path / "killed"
    killed = kill_at([*DEMO_CMD, f"out={out}"], _delays(kills, 0, 0.3, full), env)
    assert killed >= 1
    _same_demos(out, fresh)


def _tiny_checkpoint(path) -> None:
    import torch

    from torchrl_flowvla.components.encoders import WordTokenizer
    from torchrl_flowvla.envs import get_task
    from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy

    torch.manual_seed(0)
    vocab = WordTokenizer.build_vocab([get_task("goal", t).instruction for t in (0, 1)])
    cfg = FlowVLAConfig(d_model=16, depth=1, heads=2, mlp_dim=32, encoder_width=4,
                        tokens_per_camera=4, vocab=vocab)  # fmt: skip
    FlowVLAPolicy(cfg).save(path)


@pytest.mark.parametrize("kills", [pytest.param(2), pytest.param(20, marks=pytest.mark.slow)])
def test_an_evaluation_cell_killed_at_random_points_resumes_to_the_same_rows(tmp_path, kills):
    checkpoint = tmp_path / "policy.pt"
    _tiny_checkpoint(checkpoint)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}

    def cmd(out):
        return [sys.executable, "-m", "torchrl_flowvla.evaluate", f"checkpoint={checkpoint}",
                "suites=[goal]", "tasks=[0,1]", "init_states=4", "fs=[1,2]", "replan=5",
                "max_steps=25", "threads=1", "suite_version=2", f"out_dir={out}"]  # fmt: skip

    t0 = time.monotonic()
    subprocess.run(cmd(tmp_path / "fresh"), check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, env=env, timeout=600)  # fmt: skip
    full = time.monotonic() - t0
    killed = kill_at(cmd(tmp_path / "killed"), _delays(kills, 1, 0.3, full), env)
    assert killed >= 1

    def rows(out):
        return [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines() if x]

    a, b = rows(tmp_path / "killed"), rows(tmp_path / "fresh")
    key = lambda r: (r["fs"], r["suite"], r["task"], r["init_index"])  # noqa: E731
    assert len({key(r) for r in a}) == len(a) == len(b) == 16  # none twice, none missing
    strip = lambda r: {k: v for k, v in r.items() if k != "wall_s"}  # noqa: E731
    assert sorted(map(strip, a), key=key) == sorted(map(strip, b), key=key)
