"""The contact-sheet command (:mod:`torchrl_flowvla.envs.sheets` is the library): both
cameras for one init state of every task, one sheet per probe, and the varied set.

    python -m torchrl_flowvla.contact_sheets [out=sheets image_size=64]

(``python -m torchrl_flowvla.envs.sheets`` runs the same.)
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.envs.perturbations import PERTURBATIONS
from torchrl_flowvla.envs.sheets import probe_sheet, task_sheet, varied_sheet

__all__ = ["CLI_OPTIONS", "main"]

#: the command line's ``key=value`` options and their defaults
CLI_OPTIONS = {"out": "sheets", "image_size": 64}


def main(argv=None) -> None:
    """``python -m torchrl_flowvla.contact_sheets [out=sheets image_size=64]``."""
    opts = parse_options(sys.argv[1:] if argv is None else list(argv), CLI_OPTIONS)
    out, size = Path(opts["out"]), int(opts["image_size"])
    print(task_sheet(out, size))
    for name in PERTURBATIONS:
        print(probe_sheet(out, name, size))
    print(varied_sheet(out, size))


if __name__ == "__main__":
    main()
