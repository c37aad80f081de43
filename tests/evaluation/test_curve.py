"""The success-against-training-time curve: a run trained with train.keep_every keeps its
checkpoints at those steps, each is evaluated on the same episodes, and the flattening
point is the first within the tolerance of every later best."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_flowvla.evaluation.curve import flattens_at
from torchrl_flowvla.training_curve import main as curve_main

ROOT = Path(__file__).resolve().parents[2]


def test_flattens_at_the_first_point_near_every_later_best():
    pts = [{"step": s, "rate": r} for s, r in [(1, 0.1), (2, 0.5), (3, 0.58), (4, 0.6), (5, 0.55)]]
    assert flattens_at(pts, tolerance=5.0)["step"] == 3  # 58 is within 5 of 60
    assert flattens_at(pts, tolerance=15.0)["step"] == 2
    assert flattens_at(pts, tolerance=0.0)["step"] == 4


def test_kept_checkpoints_give_a_curve(tmp_path):
    done = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "tabletop_vla" / "train.py"), "preset=ci",
         f"out_dir={tmp_path}", "closed_loop=null", "train.keep_every=10", "threads=1"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    kept = sorted(p.name for p in (run_dir / "checkpoints").glob("ckpt-*.pt"))
    assert kept == ["ckpt-00000010.pt", "ckpt-00000020.pt", "ckpt-00000030.pt"]  # keep_last=2
    points = curve_main(
        [f"run={run_dir}", "suites=[goal]", "tasks=[6]", "init_states=1", "fs=[1]",
         "max_steps=5", "replan=4"]
    )  # fmt: skip
    assert [p["step"] for p in points] == [10, 20, 30] and all(p["n"] == 1 for p in points)
    saved = json.loads((run_dir / "curve" / "curve.json").read_text())
    assert len(saved["points"]) == 3 and (run_dir / "curve" / "curve.png").exists()
    with pytest.raises(FileNotFoundError, match="train.keep_every"):
        curve_main([f"run={tmp_path}", "suites=[goal]"])
