"""The competence-lever table command (:mod:`torchrl_flowvla.evaluation.levers` is the
library): each pilot row against the baseline row on the same episodes.

    python -m torchrl_flowvla.lever_table root=results/tabletop_levers/dev [baseline=base] [fs=K]

(``python -m torchrl_flowvla.evaluation.levers`` runs the same.) Writes
``<root>/summary.md`` and ``<root>/results.json`` (``_fs{K}`` with ``fs``), atomically.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.evaluation.levers import lever_rows, lever_table
from torchrl_flowvla.io import atomic_write_text, write_json
from torchrl_flowvla.training.records import environment_record

__all__ = ["CLI_OPTIONS", "main"]

#: the command line's ``key=value`` options and their defaults
CLI_OPTIONS = {"root": None, "baseline": "base", "fs": None}


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m torchrl_flowvla.lever_table root=DIR [baseline=base]``: ``root``
    the pilot root (one tabletop_vla out_dir per row), ``baseline`` the row the others pair
    against."""
    opts = parse_options(sys.argv[1:] if argv is None else list(argv), CLI_OPTIONS)
    if not opts["root"]:
        raise SystemExit("root=DIR is required (the pilot root: one tabletop_vla out_dir per row)")
    root, baseline = Path(opts["root"]), str(opts["baseline"])
    fs = opts["fs"]
    if fs is not None and not is_int(fs):
        raise SystemExit(f"fs must be an integer (the Euler steps of the episodes), got {fs!r}")
    rows = lever_rows(root, baseline=baseline, fs=fs)
    table = lever_table(rows)
    n = rows[0]["n"]
    text = "\n".join(
        [
            f"# Competence levers: {root}" + ("" if fs is None else f", fs={fs}"),
            "",
            f"Each row against `{baseline}` on the same {n} episodes (paired: same tasks, "
            "init states and decoding noise); exact McNemar on the discordant episodes.",
            "",
            table,
            "",
        ]
    )
    tail = "" if fs is None else f"_fs{fs}"
    write_json(root / f"results{tail}.json", {"rows": rows, "reader": environment_record()})
    atomic_write_text(root / f"summary{tail}.md", text)
    print(text)


if __name__ == "__main__":
    main()
