"""The vla-eval model server under load, measured (docs/reliability.md's vla-eval rows).

Starts ``python -m torchrl_flowvla.integrations.vla_eval`` in its own process on a free
loopback port (a small untrained policy unless ``checkpoint=``, ``replan=1``: each
observation is one query), then, in one run:

1. soak: ``clients`` concurrent sessions, ``requests`` observations in all, every action
   checked against its own observation's (each carries its own noise): lost or misrouted
   replies, p50 / p99 / max, replies per second, the server's resident memory at the
   start, after the first 10% and at the end;
2. quiet against chaos, interleaved: ``rounds`` rounds, each one vla-eval session's
   ``quiet`` queries alone, then its ``quiet`` queries beside 20 idle sessions, 20 stalled
   half frames, 20 sessions that drop the socket before their action and 200 connections
   opened and dropped. The p99 of each side is pooled over its rounds: alternating the two
   puts both under the same background load (on a shared 2-core machine one block's p99
   alone swings 2-3x). Then the server's memory, and whether it still serves. The soak
   before is the warm-up (a fresh server's first hundreds of queries are slower).

    python benchmarks/vla_eval_soak.py [clients=8 requests=20000 quiet=250 rounds=4 out=PATH]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.envs import suite_tasks
from torchrl_flowvla.integrations.loadtest import (
    chaos_line,
    chaos_report,
    percentiles,
    report_lines,
    rss_bytes,
    served_checkpoint,
)
from torchrl_flowvla.integrations.vla_eval import FlowVLAModelServer, flatten_observation
from torchrl_flowvla.integrations.vla_eval_load import (
    observation_pool,
    serve_vla_eval_process,
    vla_eval_misbehave,
    vla_eval_soak,
)
from torchrl_flowvla.io import write_json
from torchrl_flowvla.training.records import environment_record


def pooled(reports: list[dict]) -> dict:
    """Several one-session reports as one: counts summed, percentiles of every latency, and
    each block's p99."""
    ms = [x for r in reports for x in r["latencies_ms"]]
    return {
        "requests": sum(r["requests"] for r in reports),
        "replies": sum(r["replies"] for r in reports),
        "wrong_or_missing": sum(r["wrong_or_missing"] for r in reports),
        **percentiles([x / 1000 for x in ms]),
        "block_p99_ms": [r["p99_ms"] for r in reports],
    }


def main() -> None:
    args = script_options(
        {
            "checkpoint": None,
            "clients": 8,
            "requests": 20000,
            "quiet": 250,
            "rounds": 4,
            "out": None,
        },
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
            load = vla_eval_soak(url, pool, expected, clients=args.clients,
                                 requests=args.requests, pid=proc.pid)  # fmt: skip
            blocks: dict[str, list[dict]] = {"quiet": [], "chaos": []}
            for _ in range(args.rounds):
                blocks["quiet"].append(vla_eval_soak(url, pool[:1], expected[:1], clients=1,
                                                     requests=args.quiet, raw=True))  # fmt: skip
                blocks["chaos"].append(vla_eval_misbehave(url, pool[0], expected[0],
                                                          requests=args.quiet, raw=True))  # fmt: skip
            quiet, chaos = (pooled(blocks[k]) for k in ("quiet", "chaos"))
            time.sleep(1.0)
            rss_after = rss_bytes(proc.pid)
            again = vla_eval_soak(url, pool, expected, clients=1, requests=50)
    report = {
        **chaos_report(quiet, load, chaos, rss_after, again),
        "rounds": args.rounds,
        **environment_record(),
    }
    print("\n".join(report_lines(quiet, load)))
    print(chaos_line(report, "good session", rounds=args.rounds))
    if args.out:
        write_json(args.out, report)


if __name__ == "__main__":
    main()
