"""One command that rebuilds the paper: every recipe in dependency order, each resuming what
it has cached, then ``PAPER.md``, our result beside the paper's for each of its tables and
figures, with a line per claim (holds / does not hold / not testable here, and why).

    python -m torchrl_flowvla.reproduce preset=cpu data_path=data/tabletop root=results
    python -m torchrl_flowvla.reproduce preset=ci root=/tmp/paper_ci        # 2 min 42 s here
    python -m torchrl_flowvla.reproduce preset=cpu report_only=true         # PAPER.md only

Options (``key=value``): preset (ci | cpu | paper), root (every recipe writes
``<root>/<name>/<preset>``), data_path (the tabletop demos; written when missing; ignored at
the ci preset, whose recipes write their own), device, steps (a subset of :data:`STEPS`, in
their order), keep_going (go on past a failed step, and report it), report_only, jobs
(steps of a stage run at once, each at one torch thread; their output goes to
``<root>/logs/<step>.log``; default: 2 at the ci preset on a machine with two or more
cores, where the steps are small and single-threaded ones overlap well (the ci
reproduction took 2 min 42 s so on this 2-core CPU, beside a one-thread training; 291 s at
jobs=1); 1 otherwise, since the cpu studies already train two policies at once).

Every step's wall time is recorded in ``<root>/reproduce_<preset>.json`` (atomically, as
each finishes); cached steps cost seconds. Each step runs its experiment module's Hydra main in its own
process (``python -m torchrl_flowvla.experiments.<module>``, what ``recipes/<name>/`` runs):
an installed package reproduces without a source checkout.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.experiments.registry import STEPS, get, stages
from torchrl_flowvla.io import write_json
from torchrl_flowvla.paper_report import write_paper

STAGES = tuple(tuple(e.name for e in stage) for stage in stages())
PRESETS = ("ci", "cpu", "paper")
OPTIONS = {
    "preset": "cpu",
    "root": "results",
    "data_path": "data/tabletop",
    "device": "cpu",
    "steps": None,
    "keep_going": False,
    "report_only": False,
    "jobs": None,  # 2 at the ci preset (two or more cores), else 1
}


def parse(argv: list[str]) -> dict:
    opts = parse_options(argv, OPTIONS)
    if opts["preset"] not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {opts['preset']!r}")
    steps = opts["steps"]
    if steps is None:
        opts["steps"] = list(STEPS)
    else:
        steps = [steps] if isinstance(steps, str) else list(steps)
        bad = [s for s in steps if s not in STEPS]
        if bad or not steps:
            raise ValueError(
                f"steps names unknown steps {bad or '(none)'}; the steps are {list(STEPS)}"
            )
        opts["steps"] = [s for s in STEPS if s in steps]
    jobs = opts["jobs"]
    if jobs is None:
        jobs = opts["jobs"] = 2 if opts["preset"] == "ci" and (os.cpu_count() or 1) >= 2 else 1
    if not is_int(jobs) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    return opts


def out_dir(opts: dict, name: str) -> Path:
    return Path(opts["root"]) / name / opts["preset"]


def command(opts: dict, step: str) -> list[str]:
    """The invocation of ``step`` at the preset: its experiment module's Hydra main
    (``python -m torchrl_flowvla.experiments.<module>``; the same as ``recipes/<name>/``'s
    script), which writes its results to ``results.json``. Nothing reads its output."""
    p, root = opts["preset"], opts["root"]
    data = [] if p == "ci" else [f"data_path={opts['data_path']}"]
    device = f"device={opts['device']}"
    experiment = get(step)
    main = [sys.executable, "-m", f"torchrl_flowvla.experiments.{experiment.module}"]
    if experiment.kind == "study":
        return [*main, f"study={experiment.study}", f"preset={p}", f"root={root}", device, *data]
    if experiment.kind == "schedules":
        return [*main, f"preset={p}", f"out_dir={out_dir(opts, step)}", device, *data]
    extra = []
    if step == "tabletop_vla" and p != "ci":
        extra = [f"data.path={opts['data_path']}"]
    return [*main, f"preset={p}", f"out_dir={out_dir(opts, step)}", device, *extra]


def run_step(opts: dict, step: str) -> tuple[str, int, float]:
    """Runs one step (its output to this terminal, or to its log when steps run at once)."""
    cmd = command(opts, step)
    if opts["jobs"] > 1:
        cmd.append("threads=1")  # two steps at once on a 2-core CPU: one thread each
    print(f"[reproduce] {step}: {' '.join(cmd[1:])}", flush=True)
    start = time.time()
    if opts["jobs"] > 1:
        log = Path(opts["root"]) / "logs" / f"{step}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "w") as f:
            code = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
    else:
        code = subprocess.call(cmd)
    wall = time.time() - start
    print(f"[reproduce] {step}: exit {code} after {wall:.0f} s", flush=True)
    return step, code, wall


def run_steps(opts: dict) -> dict:
    record_path = Path(opts["root"]) / f"reproduce_{opts['preset']}.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    failed = []
    for stage in STAGES:
        steps = [s for s in stage if s in opts["steps"]]
        with ThreadPoolExecutor(max_workers=opts["jobs"]) as pool:
            for step, code, wall in pool.map(lambda s: run_step(opts, s), steps):
                record[step] = {
                    "wall_s": round(wall, 1),
                    "exit": code,
                    "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
                }
                write_json(record_path, record)
                if code != 0:
                    failed.append(step)
        if failed and not opts["keep_going"]:
            raise SystemExit(
                f"steps {failed} failed; rerun to resume (cached work is kept)"
                + (f"; logs in {Path(opts['root']) / 'logs'}" if opts["jobs"] > 1 else "")
            )
    return record


def main(argv: list[str] | None = None) -> Path:
    opts = parse(sys.argv[1:] if argv is None else argv)
    Path(opts["root"]).mkdir(parents=True, exist_ok=True)
    if not opts["report_only"]:
        run_steps(opts)
    path = write_paper(opts["root"], opts["preset"])
    print(f"[reproduce] wrote {path}")
    return path


if __name__ == "__main__":
    try:
        main()
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
