"""One command that rebuilds the paper: every recipe in dependency order, each resuming what
it has cached, then ``PAPER.md``, our result beside the paper's for each of its tables and
figures, with a line per claim (holds / does not hold / not testable here, and why).

    python -m torchrl_flowvla.reproduce preset=cpu data_path=data/tabletop root=results
    python -m torchrl_flowvla.reproduce preset=ci root=/tmp/paper_ci        # minutes
    python -m torchrl_flowvla.reproduce preset=cpu report_only=true         # PAPER.md only

Options (``key=value``): preset (ci | cpu | paper), root (every recipe writes
``<root>/<name>/<preset>``), data_path (the tabletop demos; written when missing; ignored at
the ci preset, whose recipes write their own), device, steps (a subset of :data:`STEPS`, in
their order), keep_going (go on past a failed step, and report it), report_only.

Every step's wall time is recorded in ``<root>/reproduce_<preset>.json`` (atomically, as
each finishes); cached steps cost seconds. The recipes live in the source checkout
(``recipes/``), which this module runs from.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.io import write_json

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
STUDIES = ("conditions", "horizon", "replan", "padded", "robustness", "shift_sweep", "profiles")
#: the steps, in dependency order: the studies reuse the schedule study's policies, and
#: profiles reads every other result
STEPS = (
    "toy_ring",
    "mnist_image_to_text",
    "class_to_image",
    "tabletop_vla",
    "tabletop_schedules",
    *(f"tabletop_{s}" for s in STUDIES),
)
PRESETS = ("ci", "cpu", "paper")
OPTIONS = {
    "preset": "cpu",
    "root": "results",
    "data_path": "data/tabletop",
    "device": "cpu",
    "steps": None,
    "keep_going": False,
    "report_only": False,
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
    if not RECIPES.is_dir():
        raise ValueError(
            f"no recipes/ beside the package ({RECIPES}): reproduce runs from a source "
            "checkout (git clone, then pip install -e .)"
        )
    return opts


def out_dir(opts: dict, name: str) -> Path:
    return Path(opts["root"]) / name / opts["preset"]


def command(opts: dict, step: str) -> list[str]:
    """The recipe invocation of ``step`` at the preset."""
    p, root, py = opts["preset"], opts["root"], sys.executable
    data = [] if p == "ci" else [f"data_path={opts['data_path']}"]
    device = f"device={opts['device']}"
    if step.startswith("tabletop_") and step.removeprefix("tabletop_") in STUDIES:
        study = step.removeprefix("tabletop_")
        return [
            py,
            str(RECIPES / "tabletop_studies" / "run.py"),
            f"study={study}",
            f"preset={p}",
            f"root={root}",
            device,
            *data,
        ]
    if step == "tabletop_schedules":
        return [
            py,
            str(RECIPES / step / "run.py"),
            f"preset={p}",
            f"out_dir={out_dir(opts, step)}",
            device,
            *data,
        ]
    extra = []
    if step == "tabletop_vla" and p != "ci":
        extra = [f"data.path={opts['data_path']}"]
    return [
        py,
        str(RECIPES / step / "train.py"),
        f"preset={p}",
        f"out_dir={out_dir(opts, step)}",
        device,
        *extra,
    ]


def run_steps(opts: dict) -> dict:
    record_path = Path(opts["root"]) / f"reproduce_{opts['preset']}.json"
    record = json.loads(record_path.read_text()) if record_path.exists() else {}
    for step in opts["steps"]:
        cmd = command(opts, step)
        print(f"[reproduce] {step}: {' '.join(cmd[1:])}", flush=True)
        start = time.time()
        code = subprocess.call(cmd)
        wall = time.time() - start
        record[step] = {
            "wall_s": round(wall, 1),
            "exit": code,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        write_json(record_path, record)
        print(f"[reproduce] {step}: exit {code} after {wall:.0f} s", flush=True)
        if code != 0 and not opts["keep_going"]:
            raise SystemExit(
                f"step {step} failed (exit {code}); rerun to resume (cached work is kept)"
            )
    return record


def main(argv: list[str] | None = None) -> Path:
    opts = parse(sys.argv[1:] if argv is None else argv)
    Path(opts["root"]).mkdir(parents=True, exist_ok=True)
    if not opts["report_only"]:
        run_steps(opts)
    from torchrl_flowvla.paper_report import write_paper

    path = write_paper(opts["root"], opts["preset"])
    print(f"[reproduce] wrote {path}")
    return path


if __name__ == "__main__":
    try:
        main()
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
