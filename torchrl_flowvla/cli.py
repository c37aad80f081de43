"""What the package's command lines share: ``key=value`` options (Hydra's override grammar,
without a config tree): ``steps=2000``, ``suites=[object,spatial]``, ``checkpoint=PATH``.
The recipes take the same grammar through Hydra; the module CLIs, ``scripts/`` and
``benchmarks/`` through :func:`parse_options` or :func:`script_options`."""

from __future__ import annotations

import sys
import types
from collections.abc import Mapping, Sequence
from pathlib import Path

from omegaconf import OmegaConf

from torchrl_flowvla._checks import is_int, is_real

__all__ = ["REQUIRED", "parse_options", "script_options"]

#: the default of an option that has none: the command refuses to start without it
REQUIRED = "???"


def _merge(argv: Sequence[str], options: Mapping) -> dict:
    bad = [a.split("=")[0] for a in argv if "=" not in a or a.startswith("-")]
    if bad:  # a --flag or a bare word: not this dialect
        raise SystemExit(
            f"unknown option(s) {bad}: arguments are key=value; the options are {sorted(options)}"
        )
    given = OmegaConf.to_container(OmegaConf.from_cli(list(argv)), resolve=True)
    unknown = sorted(set(given) - set(options))
    if unknown:
        raise SystemExit(f"unknown option(s) {unknown}; the options are {sorted(options)}")
    return {**options, **given}


def parse_options(argv: list[str], options: Mapping) -> dict:
    """``key=value`` arguments over the defaults ``options``. An unknown key is refused by
    name; a ``checkpoint`` option, when there is one, is required and must exist."""
    opts = _merge(argv, options)
    if "checkpoint" in options:
        if not opts["checkpoint"]:
            raise SystemExit("checkpoint=PATH is required (a policy.pt written by a recipe)")
        if not Path(opts["checkpoint"]).exists():
            raise SystemExit(f"checkpoint={opts['checkpoint']} does not exist")
    return opts


def _typed(key: str, value, default):
    """``value`` checked against the type of ``default`` (a scalar given for a list option
    becomes a one-item list), naming the option."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = is_int(value)
    elif isinstance(default, float):
        ok = is_real(value)
        value = float(value) if ok else value
    elif isinstance(default, list | tuple):
        value = list(value) if isinstance(value, list | tuple) else [value]
        ok = True
    else:
        ok = True
    if not ok:
        raise SystemExit(f"{key} must be a {type(default).__name__}, got {value!r}")
    return value


def script_options(
    options: Mapping, doc: str | None = None, argv: Sequence[str] | None = None
) -> types.SimpleNamespace:
    """A script's ``key=value`` options over their defaults ``options``, as attributes.

    ``help`` (or ``-h``) prints ``doc`` and the options. An unknown key, a value of the
    wrong type (against its default's) and a missing :data:`REQUIRED` one are refused by
    name before any work."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in ("help", "-h", "--help"):
        print((doc or "").strip() + "\n\noptions (key=value):")
        for key, value in options.items():
            shown = "REQUIRED" if isinstance(value, str) and value == REQUIRED else repr(value)
            print(f"  {key}={shown}")
        raise SystemExit(0)
    opts = _merge(argv, options)
    missing = [k for k, v in opts.items() if isinstance(v, str) and v == REQUIRED]
    if missing:
        raise SystemExit(f"{', '.join(f'{k}=...' for k in missing)} is required")
    for key, default in options.items():
        if key in opts and opts[key] is not None and default not in (None, REQUIRED):
            opts[key] = _typed(key, opts[key], default)
    return types.SimpleNamespace(**opts)
