"""The decoder diagnostic of a saved policy (:mod:`torchrl_flowvla.evaluation.decoder`).

    python -m torchrl_flowvla.diagnose_decoder checkpoint=RUN/policy.pt data=DEMOS \\
        fs=[1,2,3,5,10] noise_scales=[0,0.5,1] draws=16 samples=256

The held-out observations are the recipe's: the episodes ``split_episodes(data, holdout,
seed=split_seed)`` holds out (of ``suites``/``tasks``, every task of ``data`` by default),
``samples`` chunks drawn from them with the loader seeded by ``sample_seed`` (the recipe's
held-out profile uses ``train.seed + 99``). Writes ``decoder.json`` (the rows, the options,
the thread count and versions) and ``decoder.png`` into ``out`` (default: ``decoder/``
beside the checkpoint) and prints the table.
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.data.chunk_loader import split_episodes
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.evaluation.decoder import (
    check_diagnostic_options,
    decoder_diagnostic,
    plot_decoder_diagnostic,
)
from torchrl_flowvla.evaluation.latency import torch_threads
from torchrl_flowvla.io import write_json
from torchrl_flowvla.policies.checkpoint import load_policy
from torchrl_flowvla.training.records import environment_record

OPTIONS = {
    "checkpoint": None,
    "data": None,  # the tabletop demos whose held-out episodes are the observations
    "suites": None,  # with tasks: the held-out tasks (null: every task of data)
    "tasks": None,
    "holdout": 0.1,
    "split_seed": 0,
    "samples": 256,
    "sample_seed": 99,
    "fs": [1, 2, 3, 5, 10],
    "noise_scales": [0.0, 0.5, 1.0],
    "draws": 16,
    "seed": 0,
    "out": None,
    "threads": 1,
    "device": "cpu",
}


def table(rows: list[dict]) -> str:
    """The diagnostic's rows as a markdown table."""
    head = "| fs | noise scale | spread | draw error | mean error | jitter (expert) |"
    return "\n".join(
        [head, "|---|---|---|---|---|---|"]
        + [
            f"| {r['fs']} | {r['noise_scale']:g} | {r['spread']:.4f} | {r['draw_error']:.4f} | "
            f"{r['mean_error']:.4f} | {r['jitter']:.5f} ({r['expert_jitter']:.5f}) |"
            for r in rows
        ]
    )


def main(argv: list[str] | None = None) -> list[dict]:
    opts = parse_options(sys.argv[1:] if argv is None else list(argv), OPTIONS)
    if not opts["data"] or not (Path(opts["data"]) / "manifest.json").exists():
        raise SystemExit(f"data=DIR must name a tabletop demo dataset, got {opts['data']!r}")
    if (opts["suites"] is None) != (opts["tasks"] is None):
        raise SystemExit("suites and tasks go together (both null: every task of data)")
    try:
        check_diagnostic_options(opts["fs"], opts["noise_scales"], opts["draws"])
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    checkpoint = Path(opts["checkpoint"])
    out = Path(opts["out"]) if opts["out"] else checkpoint.parent / "decoder"
    policy = load_policy(checkpoint, opts["device"])
    demos = TabletopDemos(opts["data"])
    tasks = None
    if opts["suites"] is not None:
        tasks = [(str(s), int(t)) for s in opts["suites"] for t in opts["tasks"]]
    _, held = split_episodes(
        demos, float(opts["holdout"]), seed=int(opts["split_seed"]), tasks=tasks
    )
    heldout = demos.chunk_loader(
        policy.config.H, int(opts["samples"]), seed=int(opts["sample_seed"]), episodes=held
    ).sample()
    with torch_threads(int(opts["threads"])):
        rows = decoder_diagnostic(
            policy,
            heldout.to(opts["device"]),
            fs=opts["fs"],
            noise_scales=opts["noise_scales"],
            draws=int(opts["draws"]),
            seed=int(opts["seed"]),
        )
        record = environment_record()  # the thread count the rows were computed at
    write_json(
        out / "decoder.json",
        {
            "checkpoint": str(checkpoint),
            "options": {k: v for k, v in opts.items() if k not in ("checkpoint", "out")},
            "heldout_episodes": len(held),
            **record,
            "rows": rows,
        },
    )
    plot_decoder_diagnostic(rows, out / "decoder.png", f"decoder diagnostic: {checkpoint}")
    print(table(rows))
    print(f"-> {out / 'decoder.json'}, {out / 'decoder.png'}")
    return rows


if __name__ == "__main__":
    main()
