"""A closed-loop cell of a tabletop run: :func:`evaluate_cell` evaluates (or resumes) it
under ``<run>/closed_loop/<cell_key>/``, and its rows and summary lines.

A cell's per-query latency is measured once and kept beside its episodes
(``latency.json``), so a cached cell read again gives the same rows."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path

from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.latency import probe_observation, query_latency, torch_threads
from torchrl_flowvla.evaluation.tables import (
    paired_table,
    result_rows,
    schedule_table,
    write_report,
)
from torchrl_flowvla.experiments.tabletop.config import NAME, say
from torchrl_flowvla.experiments.tabletop.keys import cell_key
from torchrl_flowvla.experiments.tabletop.run import TrainedRun
from torchrl_flowvla.io import (
    atomic_write_bytes,
    result_row,
    write_json,
)

#: the cell file that keeps its per-query latency (median ms per fs)
LATENCY = "latency.json"


# -- a closed-loop cell ----------------------------------------------------------------------
@dataclasses.dataclass
class Cell:
    """One evaluated cell of a run: its folder, episodes and the latency of each fs."""

    config: EvalConfig
    ev_dir: Path
    episodes: list[dict]
    latency: dict[int, float]


def evaluate_cell(
    run: TrainedRun, config: EvalConfig, label: Mapping, *, key_label: bool = False
) -> Cell:
    """Closed-loop success of ``run``'s EMA policy at each fs of ``config``, paired on the
    same init states and decoding noise, resumed per episode under
    ``<run>/closed_loop/<cell_key>/``; then its report and the per-query latency of each fs
    (batch 1, one thread; measured once, see :data:`LATENCY`). ``key_label`` puts ``label``
    in the cell's key (a study's cells)."""
    ev_dir = run.run_dir / "closed_loop" / cell_key(config, label if key_label else None)
    say(f"closed-loop evaluation -> {ev_dir}")
    evaluator = Evaluator(run.policy, config, ev_dir, label=dict(label))
    before = len(evaluator.finished())
    episodes = evaluator.run()
    ran = max(0, len(episodes) - before)
    if ran or not (ev_dir / "summary.md").exists():  # a run killed before its report
        write_report(
            episodes,
            ev_dir,
            title=f"{NAME} closed loop: {run.schedule}",
            experiment=NAME,
        )
    return Cell(config, ev_dir, episodes, cell_latency(run, config, ev_dir))


def cell_latency(run: TrainedRun, config: EvalConfig, ev_dir: Path) -> dict[int, float]:
    """The median per-query latency (ms, batch 1, one thread) of each of ``config.fs``:
    read from the cell's :data:`LATENCY` when it holds them all, else from the rows of the
    run's ``results.json`` (cells written before the file existed), else measured; kept in
    :data:`LATENCY` either way."""
    path = ev_dir / LATENCY
    known: dict[int, float] = {}
    if path.exists():
        known = {int(k): float(v) for k, v in json.loads(path.read_text())["median_ms"].items()}
    if not set(config.fs) <= set(known):
        known = {
            int(r["fs"]): float(r["value"])
            for r in run.results.get("rows", [])
            if r.get("metric") == "query_latency_ms" and r.get("r") == config.replan
        }
    if not set(config.fs) <= set(known):
        probe = probe_observation(run.policy, *config.jobs()[0][:2]).to(run.run.device)
        with torch_threads(1):  # as the evaluator queries
            known = {fs: query_latency(run.policy, probe, fs) for fs in config.fs}
    latency = {fs: known[fs] for fs in config.fs}
    if not path.exists():
        write_json(path, {"median_ms": {str(fs): ms for fs, ms in latency.items()},
                          "batch": 1, "threads": 1})  # fmt: skip
    return latency


def cell_rows(run: TrainedRun, cell: Cell) -> list[dict]:
    """The cell's result rows: success per (suite, fs) and the latency of each fs."""
    rows = result_rows(cell.episodes, experiment=NAME)
    rows += [
        result_row(
            NAME,
            "query_latency_ms",
            ms,
            schedule=run.schedule,
            fs=fs,
            r=cell.config.replan,
            H=run.policy.config.H,
            seed=cell.config.seed,
        )
        for fs, ms in cell.latency.items()
    ]
    return rows


def copy_success_video(ev_dir: Path, out_dir: Path) -> Path | None:
    """Copies one recorded successful episode (fs=1 first) to ``out_dir/success.mp4``."""
    videos = sorted(
        (ev_dir / "videos").glob("*.mp4"), key=lambda p: ("_fs1." not in p.name, p.name)
    )
    done = {}
    if (ev_dir / "episodes.jsonl").exists():
        for line in (ev_dir / "episodes.jsonl").read_text().splitlines():
            r = json.loads(line)
            done[f"{r['suite']}_t{r['task']}_i{r['init_index']}_fs{r['fs']}.mp4"] = r["success"]
    for video in videos:
        if done.get(video.name):
            target = out_dir / "success.mp4"
            atomic_write_bytes(target, video.read_bytes())
            return target
    return None


def cell_lines(run: TrainedRun, cell: Cell, video: Path | None) -> list[str]:
    """The cell's part of the run's ``summary.md``."""
    config, latency = cell.config, cell.latency
    inits = (
        f"0..{config.init_states - 1}"
        if config.init_indices is None
        else ", ".join(str(i) for i in config.init_indices)
    )
    where = (
        "LIBERO's own init states of each task"
        if config.libero
        else "the evaluation set, never a demo's"
    )
    lines = [
        f"## Closed loop: {len(config.jobs())} episodes per fs (init states "
        f"{inits} of {where}), r="
        f"{config.replan}, H={run.policy.config.H}",
        "",
        "Success (%), Wilson 95% half-width:",
        "",
        schedule_table(cell.episodes),
        "",
    ]
    if len(config.fs) > 1:
        fss = sorted(config.fs)
        lines += [
            f"Paired fs={fss[0]} against fs={fss[-1]} (same init states and noise):",
            "",
            paired_table(cell.episodes, fss[0], fss[-1]),
            "",
        ]
    lines += [
        "Per-query latency (batch 1, one thread, median): "
        + ", ".join(f"fs={fs}: {ms:.1f} ms" for fs, ms in latency.items())
        + (
            f" (ratio fs={max(latency)}/fs={min(latency)}: "
            f"{latency[max(latency)] / latency[min(latency)]:.2f}x)"
            if len(latency) > 1
            else ""
        ),
        "",
        f"Video of one success: {video}"
        if video
        else "No recorded episode succeeded "
        "(closed_loop.videos sets how many are recorded per task).",
        "",
        f"Per-episode rows and per-task rates: {cell.ev_dir}/episodes.jsonl, "
        f"{cell.ev_dir}/summary.md. Total wall time {run.run.elapsed:.0f} s.",
        "",
    ]
    return lines
