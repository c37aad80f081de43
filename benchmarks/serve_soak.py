"""The OpenPI-protocol server under load, measured (docs/reliability.md's soak rows).

Starts ``python -m torchrl_flowvla.serve`` in its own process on a free loopback port (a
small untrained policy unless ``checkpoint=``), then, in one run:

1. quiet: one well-behaved client alone, ``quiet`` requests: its p50 / p99 / max;
2. soak: ``clients`` concurrent clients, ``requests`` in all, every reply checked against
   its own request (each carries its own noise): lost or misrouted replies, p50 / p99 /
   max, replies per second, the server's resident memory at the start, after the first
   10% and at the end;
3. chaos: the well-behaved client again while idle connections, stalled half frames,
   clients that drop mid-reply and 200 connections opened and dropped run beside it: its
   p99 over its quiet p99, and the server's memory afterwards.

    python benchmarks/serve_soak.py [clients=8 requests=20000 quiet=500 threads=1 out=PATH]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.envs import suite_tasks
from torchrl_flowvla.integrations.loadtest import (
    chaos_line,
    chaos_report,
    misbehave,
    report_lines,
    request_pool,
    rss_bytes,
    serve_process,
    served_checkpoint,
    soak,
)
from torchrl_flowvla.integrations.openpi import PolicyAdapter
from torchrl_flowvla.io import write_json
from torchrl_flowvla.training.records import environment_record


def main() -> None:
    args = script_options(
        {
            "checkpoint": None,
            "clients": 8,
            "requests": 20000,
            "quiet": 500,
            "threads": 1,
            "out": None,
        },  # fmt: skip
        __doc__,
    )
    torch.set_num_threads(args.threads)
    prompts = [t.instruction for t in suite_tasks("goal")]
    with tempfile.TemporaryDirectory() as tmp:
        policy, checkpoint = served_checkpoint(args.checkpoint, Path(tmp), prompts)
        cfg = policy.config
        pool = request_pool(16, image_size=cfg.image_size, H=cfg.H, width=cfg.model_action_dim,
                            prompt=prompts[0])  # fmt: skip
        adapter = PolicyAdapter(policy, fs=1)
        expected = [adapter.infer(obs)["actions"] for obs in pool]
        with serve_process(checkpoint, threads=args.threads) as (proc, port):
            quiet = soak(port, pool, expected, clients=1, requests=args.quiet)
            load = soak(port, pool, expected, clients=args.clients, requests=args.requests,
                        pid=proc.pid)  # fmt: skip
            chaos = misbehave(port, pool[0], expected[0], requests=args.quiet)
            time.sleep(1.0)
            rss_after = rss_bytes(proc.pid)
            again = soak(port, pool, expected, clients=1, requests=50)
    report = {**chaos_report(quiet, load, chaos, rss_after, again), **environment_record()}
    print("\n".join(report_lines(quiet, load)))
    print(chaos_line(report, "good client"))
    if args.out:
        write_json(args.out, report)


if __name__ == "__main__":
    main()
