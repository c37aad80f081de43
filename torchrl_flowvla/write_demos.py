"""The expert demo writer's command (:mod:`torchrl_flowvla.data.tabletop_demos` is the
library, and ``python -m torchrl_flowvla.data.tabletop_demos`` runs this, as the docs
write it; ``flowvla-demos`` too).

    python -m torchrl_flowvla.data.tabletop_demos out=DIR n=50 [suites=[goal] tasks=0-9 \\
        image_size=64 expert_seed=0 workers=2 dart_noise=0.0 suite_version=2]
    python -m torchrl_flowvla.data.tabletop_demos seal=PATH
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.data.tabletop_dataset import MANIFEST_CHECKSUM, seal_manifest
from torchrl_flowvla.data.tabletop_demos import write_demos
from torchrl_flowvla.envs import SUITES
from torchrl_flowvla.envs.suites import SUITE_VERSION

__all__ = ["CLI_OPTIONS", "main"]

#: the command line's ``key=value`` options and their defaults (the package's one dialect)
CLI_OPTIONS = {
    "out": None,  # the dataset directory (resumed if present)
    "seal": None,  # verify a finished pre-checksum dataset, then add its manifest checksum
    "suites": list(SUITES),  # a list ([goal,object]) or a comma-separated string
    "tasks": "0-9",  # task indices: a list ([0,3,5]), a range string (0-9) or 0,3,5
    "n": 50,  # demos per task
    "image_size": 64,
    "expert_seed": 0,
    "workers": 2,
    "dart_noise": 0.0,  # DART: execute the expert's action plus this noise std (0: plain)
    "suite_version": SUITE_VERSION,  # the benchmark version of the tasks (1 or 2)
}


def _index_list(value) -> list[int]:
    if is_int(value):
        return [int(value)]
    if isinstance(value, list | tuple):
        return [int(v) for v in value]
    text = str(value)
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",") if v]


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m torchrl_flowvla.data.tabletop_demos out=DIR n=50 [suites=[goal]
    tasks=0-9 image_size=64 expert_seed=0 workers=2 dart_noise=0.0 suite_version=2]``, or
    ``seal=PATH``."""
    opts = parse_options(list(sys.argv[1:] if argv is None else argv), CLI_OPTIONS)
    if opts["seal"] is not None:
        manifest = seal_manifest(opts["seal"])
        print(f"verified and sealed {opts['seal']}: {manifest[MANIFEST_CHECKSUM]}")
        return
    if opts["out"] is None:
        raise SystemExit("out=DIR is required (or seal=PATH)")
    try:
        tasks = _index_list(opts["tasks"])
    except ValueError:
        raise SystemExit(
            f"tasks must be a list, a range (0-9) or 0,3,5, got {opts['tasks']!r}"
        ) from None
    suites = opts["suites"]
    suites = [s for s in suites.split(",") if s] if isinstance(suites, str) else list(suites)
    manifest = write_demos(
        opts["out"],
        suites=suites,
        tasks=tasks,
        n_per_task=opts["n"],
        image_size=opts["image_size"],
        expert_seed=opts["expert_seed"],
        num_workers=opts["workers"],
        dart_noise=opts["dart_noise"],
        suite_version=opts["suite_version"],
    )
    print(
        f"{len(manifest['episodes'])} episodes, {manifest['committed_steps']} steps, "
        f"{len(manifest['failed'])} expert failures, "
        f"{manifest.get('last_run_seconds', 0):.0f} s -> {opts['out']}"
    )
    md = Path(opts["out"]) / "expert_success.md"
    if md.exists():
        print(md.read_text())


if __name__ == "__main__":
    main()
