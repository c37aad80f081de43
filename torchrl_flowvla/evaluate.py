"""Closed-loop evaluation of a saved FlowVLAPolicy on the tabletop suites.

    python -m torchrl_flowvla.evaluate checkpoint=PATH suites=[goal] fs=[1,10] replan=10 \\
        workers=2 videos=2 out_dir=runs/eval

Writes ``episodes.jsonl`` (one row per episode, as it finishes), ``summary.md`` (success
per fs and suite with Wilson intervals, the paired fs comparison with McNemar p-values,
per-task rates), ``results.json`` and ``figure_success.png`` into ``out_dir``. Run it again
to resume a killed evaluation; a different config in the same ``out_dir`` is refused
unless ``overwrite=true``.

``checkpoint`` is a ``policy.pt`` or a Trainer checkpoint (``checkpoints/ckpt-*.pt``, its EMA
weights), so success can be read against training steps.

Options (``key=value``): checkpoint (required), suites, tasks, init_states, init_indices,
fs, replan, seed, workers, videos, max_steps, perturbation (a probe of
``torchrl_flowvla.envs.PERTURBATIONS``, or ``varied``: the distribution-shift set), mask
(condition components masked at every query, e.g. ``mask=[state]``), out_dir, overwrite, schedule (a label for the
tables; read from the run's results.json beside the checkpoint when absent), device,
threads (torch threads of this process; 1 by default during the episodes), backend
(auto | collector | batched, see docs/evaluation.md), skip_renders (true: render the cameras
only on the policy's query steps and every step of a video episode; the same episodes),
chunk_steps (true: execute each query's ``replan`` actions in one TorchRL step, TorchRL's
``MultiAction``; the same episodes), suite_version (the benchmark's version:
by default the one the checkpoint's run was trained on, read from its results.json).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import torch

from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.envs.suites import resolve_suite_version
from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.tables import write_report
from torchrl_flowvla.policies.checkpoint import load_policy

#: the EvalConfig fields, each a ``key=value`` option with the dataclass's default
EVAL_FIELDS = tuple(f.name for f in dataclasses.fields(EvalConfig))
OPTIONS = {
    "checkpoint": None,
    **{
        f.name: list(f.default) if isinstance(f.default, tuple) else f.default
        for f in dataclasses.fields(EvalConfig)
    },
    # null: the version of the demos the run beside the checkpoint was trained on (its
    # results.json; 1 when it names none), else envs.suites.SUITE_VERSION
    "suite_version": None,
    "out_dir": "runs/evaluate",
    "overwrite": False,
    "schedule": None,
    "device": "cpu",
    "threads": None,
    "backend": "auto",
    "skip_renders": True,
    "chunk_steps": True,
}


def parse(argv: list[str]) -> dict:
    """``key=value`` arguments over :data:`OPTIONS`; an unknown key is refused by name."""
    return parse_options(argv, OPTIONS)


def _run_results(checkpoint: Path) -> dict | None:
    """The ``results.json`` of the recipe's run beside ``checkpoint``, if any."""
    for results in (checkpoint.parent / "results.json", checkpoint.parent.parent / "results.json"):
        if results.exists():
            return json.loads(results.read_text())
    return None


def schedule_label(checkpoint: Path) -> str | None:
    """The time schedule recorded by the recipe that trained ``checkpoint``, if any."""
    return (_run_results(checkpoint) or {}).get("schedule")


def trained_suite_version(checkpoint: Path) -> int | None:
    """The suite version of the demos the run beside ``checkpoint`` was trained on (1 when
    its results.json names none: every run before version 2), or None without a run."""
    results = _run_results(checkpoint)
    return None if results is None else int(results.get("suite_version", 1))


def main(argv: list[str] | None = None) -> list[dict]:
    opts = parse(sys.argv[1:] if argv is None else argv)
    if opts["threads"]:
        torch.set_num_threads(int(opts["threads"]))
    checkpoint = Path(opts["checkpoint"])
    opts["suite_version"] = resolve_suite_version(
        opts["suite_version"], trained_suite_version(checkpoint)
    )
    config = EvalConfig(**{k: opts[k] for k in EVAL_FIELDS})
    policy = load_policy(checkpoint, opts["device"])
    schedule = opts["schedule"] or schedule_label(checkpoint) or policy.config.schedule
    evaluator = Evaluator(
        policy,
        config,
        opts["out_dir"],
        label={"schedule": schedule},
        overwrite=opts["overwrite"],
        backend=opts["backend"],
        threads=int(opts["threads"] or 1),
        skip_renders=bool(opts["skip_renders"]),
        chunk_steps=bool(opts["chunk_steps"]),
    )
    rows = evaluator.run()
    summary = write_report(
        rows,
        opts["out_dir"],
        title=f"closed-loop evaluation of {checkpoint}",
        notes=f"r={config.replan}, H={policy.config.H}, seed={config.seed}, "
        f"{len(evaluator.jobs)} jobs per fs.",
    )
    print(summary.read_text())
    return rows


if __name__ == "__main__":
    try:
        main()
    except ValueError as err:  # a bad option, suite, task, checkpoint (SchemaError) or out_dir
        raise SystemExit(f"error: {err}") from None
