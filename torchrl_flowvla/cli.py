"""What the package's command lines share: ``key=value`` options."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from omegaconf import OmegaConf

__all__ = ["parse_options"]


def parse_options(argv: list[str], options: Mapping) -> dict:
    """``key=value`` arguments over the defaults ``options``. An unknown key is refused by
    name; a ``checkpoint`` option, when there is one, is required and must exist."""
    given = OmegaConf.to_container(OmegaConf.from_cli(argv), resolve=True)
    unknown = sorted(set(given) - set(options))
    if unknown:
        raise SystemExit(f"unknown option(s) {unknown}; the options are {sorted(options)}")
    opts = {**options, **given}
    if "checkpoint" in options:
        if not opts["checkpoint"]:
            raise SystemExit("checkpoint=PATH is required (a policy.pt written by a recipe)")
        if not Path(opts["checkpoint"]).exists():
            raise SystemExit(f"checkpoint={opts['checkpoint']} does not exist")
    return opts
