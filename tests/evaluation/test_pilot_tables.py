"""The lever table and the training-seed table read finished tabletop_vla output folders:
the paired counts and p-values come out of the episode rows, and a row that has not
finished is left out (the lever table) or refused (the seed table)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from torchrl_flowvla.evaluation.levers import lever_rows, lever_table
from torchrl_flowvla.evaluation.seeds import seed_rows, seed_table


def fake_out_dir(path: Path, run: str, outcomes: dict, *, seed=0, threads=1, train_s=10.0):
    """A tabletop_vla output folder: results.json naming ``run``, its closed-loop cell with
    ``outcomes`` {fs: [bool per episode]} over spatial tasks 0-1, init states 40-.."""
    cell = path / "runs" / run / "closed_loop" / "abc"
    cell.mkdir(parents=True)
    rows = []
    for fs, wins in outcomes.items():
        for i, ok in enumerate(wins):
            rows.append(
                {"suite": "spatial", "task": i % 2, "init_index": 40 + i // 2, "seed": 0,
                 "fs": fs, "success": bool(ok)}
            )  # fmt: skip
    (cell / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (cell / "results.json").write_text("{}")
    results = {"run": run, "params": 1000, "steps": 100, "train_seconds": train_s,
               "threads": threads, "rows": [{"metric": "heldout_v_mse", "seed": seed}]}  # fmt: skip
    (path / "results.json").write_text(json.dumps(results))


def test_lever_rows_pair_each_row_against_the_baseline(tmp_path):
    base = [True] * 10 + [False] * 10
    better = [True] * 10 + [True] * 8 + [False] * 2  # 8 episodes only with the lever
    fake_out_dir(tmp_path / "base", "r0", {1: base})
    fake_out_dir(tmp_path / "film", "r1", {1: better}, train_s=12.5)
    (tmp_path / "unfinished").mkdir()  # a row still training: left out
    rows = lever_rows(tmp_path)
    assert [r["row"] for r in rows] == ["base", "film"]
    film = rows[1]
    assert film["success"] == pytest.approx(0.9) and film["paired_n"] == 20
    assert (film["only_row"], film["only_base"]) == (8, 0)
    assert film["p"] == pytest.approx(2 / 2**8)  # exact McNemar, two-sided
    table = lever_table(rows)
    assert "| film |" in table and "8 / 0" in table and "12" in table
    with pytest.raises(ValueError, match="baseline row 'none' has not finished"):
        lever_rows(tmp_path, baseline="none")


def test_lever_rows_of_cells_with_two_fs_pair_within_one_fs(tmp_path):
    fake_out_dir(tmp_path / "plain", "r0", {1: [True] * 4 + [False] * 4, 10: [False] * 8})
    fake_out_dir(tmp_path / "dart", "r1", {1: [True] * 8, 10: [True] * 2 + [False] * 6})
    one = lever_rows(tmp_path, baseline="plain", fs=1)
    assert one[0]["n"] == 8 and one[0]["success"] == pytest.approx(0.5)
    assert (one[1]["only_row"], one[1]["only_base"]) == (4, 0)
    ten = lever_rows(tmp_path, baseline="plain", fs=10)
    assert ten[1]["success"] == pytest.approx(0.25) and ten[1]["only_row"] == 2
    with pytest.raises(ValueError, match="ran no episode at fs=5"):
        lever_rows(tmp_path, baseline="plain", fs=5)


def test_seed_rows_pool_the_fs_comparison_within_each_seed(tmp_path):
    one = [True, True, False, False]
    ten = [True, False, False, False]
    for s in range(3):
        fake_out_dir(tmp_path / f"s{s}", f"run{s}", {1: one, 10: ten if s else one}, seed=s)
    report = seed_rows([tmp_path / f"s{s}" for s in range(3)])
    assert report["fs"][1] == {"mean": 0.5, "min": 0.5, "max": 0.5}
    assert report["fs"][10]["min"] == 0.25 and report["fs"][10]["max"] == 0.5
    p = report["paired"]
    assert p["n"] == 12 and (p["b01"], p["b10"]) == (2, 0)  # only at fs=1: seeds 1 and 2
    assert "Pooled over 3 seeds (12 paired episodes)" in seed_table(report)
    with pytest.raises(ValueError, match="two or more seeds"):
        seed_rows([tmp_path / "s0"])
