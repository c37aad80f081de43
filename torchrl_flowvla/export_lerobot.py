"""The LeRobot export command (:mod:`torchrl_flowvla.data.lerobot_format` and
:mod:`~torchrl_flowvla.data.lerobot_v3` are the library): tabletop demos written in
LeRobot's v2.1 or v3.0 layout, sealed (:mod:`~torchrl_flowvla.data.export_seal`).

    python -m torchrl_flowvla.export_lerobot demos=DIR out=NEW_DIR [fps=10 version=v2.1|v3.0]

(``python -m torchrl_flowvla.data.lerobot_format`` runs the same.)
"""

from __future__ import annotations

import sys

from torchrl_flowvla.cli import parse_options
from torchrl_flowvla.data.lerobot_export import export_lerobot
from torchrl_flowvla.data.lerobot_format import LeRobotDemos
from torchrl_flowvla.data.lerobot_v3 import export_lerobot_v3
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos

__all__ = ["CLI_OPTIONS", "EXPORT_VERSIONS", "main"]

#: the command line's ``key=value`` options and their defaults
CLI_OPTIONS = {"demos": None, "out": None, "fps": 10, "version": "v2.1"}
#: v2.1: one parquet per episode, images in it; v3.0: many episodes per file, mp4 cameras
#: (AV1, LeRobot's settings)
EXPORT_VERSIONS = ("v2.1", "v3.0")


def main(argv: list[str] | None = None) -> None:
    """Export tabletop demos to LeRobot's format: ``python -m
    torchrl_flowvla.export_lerobot demos=DIR out=NEW_DIR [fps=10 version=v2.1|v3.0]``."""
    opts = parse_options(sys.argv[1:] if argv is None else list(argv), CLI_OPTIONS)
    if not opts["demos"] or not opts["out"]:
        raise SystemExit("demos=DIR (a tabletop dataset) and out=DIR (new) are required")
    version = str(opts["version"])
    if version not in EXPORT_VERSIONS:
        raise SystemExit(f"version must be one of {EXPORT_VERSIONS}, got {version!r}")
    demos = TabletopDemos(opts["demos"])
    if version == "v3.0":
        root = export_lerobot_v3(demos, opts["out"], fps=int(opts["fps"]))
    else:
        root = export_lerobot(demos, opts["out"], fps=int(opts["fps"]))
    print(f"wrote {root} ({LeRobotDemos(root).num_episodes} episodes)")


if __name__ == "__main__":
    main()
