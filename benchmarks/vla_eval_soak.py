"""The vla-eval model server under load, measured (docs/reliability.md's vla-eval rows).

Starts ``python -m torchrl_flowvla.integrations.vla_eval`` in its own process on a free
loopback port (a small untrained policy unless ``checkpoint=``, ``replan=1``: each
observation is one query), then, in one run:

1. quiet: one vla-eval session alone, ``quiet`` observations: its p50 / p99 / max;
2. soak: ``clients`` concurrent sessions, ``requests`` observations in all, every action
   checked against its own observation's (each carries its own noise): lost or misrouted
   replies, p50 / p99 / max, replies per second, the server's resident memory at the
   start, after the first 10% and at the end.

    python benchmarks/vla_eval_soak.py [clients=8 requests=20000 quiet=500 out=PATH]
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.envs import suite_tasks
from torchrl_flowvla.integrations.loadtest import report_lines, served_checkpoint
from torchrl_flowvla.integrations.vla_eval import FlowVLAModelServer, flatten_observation
from torchrl_flowvla.integrations.vla_eval_load import (
    observation_pool,
    serve_vla_eval_process,
    vla_eval_soak,
)
from torchrl_flowvla.training.recipe import environment_record


def main() -> None:
    args = script_options(
        {"checkpoint": None, "clients": 8, "requests": 20000, "quiet": 500, "out": None},
        __doc__,
    )
    tasks = [t.instruction for t in suite_tasks("goal")]
    with tempfile.TemporaryDirectory() as tmp:
        policy, checkpoint = served_checkpoint(args.checkpoint, Path(tmp), tasks)
        cfg = policy.config
        pool = observation_pool(16, image_size=cfg.image_size, H=cfg.H,
                                width=cfg.model_action_dim, task=tasks[0])  # fmt: skip
        server = FlowVLAModelServer(policy=policy, fs=1, replan=1)
        expected = [server.adapter.infer(flatten_observation(o))["actions"][0] for o in pool]
        with serve_vla_eval_process(checkpoint) as (proc, url):
            quiet = vla_eval_soak(url, pool, expected, clients=1, requests=args.quiet)
            load = vla_eval_soak(url, pool, expected, clients=args.clients,
                                 requests=args.requests, pid=proc.pid)  # fmt: skip
    report = {
        "quiet": quiet, "soak": load,
        "rss_growth_after_warmup": load["rss_end"] / load["rss_warm"] - 1,
        **environment_record(),
    }  # fmt: skip
    print("\n".join(report_lines(quiet, load)))
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
