"""The training-seed table command (:mod:`torchrl_flowvla.evaluation.seeds` is the library):
one recipe over several training seeds, each fs's mean and range and the pooled paired
comparison.

    python -m torchrl_flowvla.seed_table runs=[OUT_DIR,OUT_DIR,...] [out=DIR]

(``python -m torchrl_flowvla.evaluation.seeds`` runs the same.)
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.evaluation.seeds import seed_rows, seed_table
from torchrl_flowvla.io import atomic_write_text, write_json

__all__ = ["CLI_OPTIONS", "main"]

#: the command line's ``key=value`` options and their defaults
CLI_OPTIONS = {"runs": [], "out": None}


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m torchrl_flowvla.seed_table runs=[DIR,DIR,...] [out=DIR]``: one
    tabletop_vla output folder per seed; ``out`` also writes summary.md and results.json."""
    opts = parse_options(sys.argv[1:] if argv is None else list(argv), CLI_OPTIONS)
    runs = opts["runs"]
    if isinstance(runs, str):
        runs = [runs]
    if not runs:
        raise SystemExit("runs=[DIR,DIR,...] is required: one tabletop_vla output folder per seed")
    report = seed_rows([str(r) for r in runs])
    text = seed_table(report)
    if opts["out"]:
        out = Path(opts["out"])
        write_json(out / "results.json", report)
        atomic_write_text(out / "summary.md", text + "\n")
    print(text)


if __name__ == "__main__":
    main()
