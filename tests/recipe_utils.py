"""A recipe's experiment module and its composed Hydra config, in-process (no subprocess)."""

from __future__ import annotations

import importlib
from pathlib import Path

from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]


#: the experiment modules of the recipes whose module is not the recipe's name
MODULES = {
    "tabletop_vla": "tabletop.main",
    "tabletop_schedules": "tabletop.schedules",
    "tabletop_studies": "tabletop.studies.main",
}


def load_recipe(name: str):
    """The experiment module behind ``recipes/<name>/`` (what its script imports)."""
    return importlib.import_module(f"torchrl_flowvla.experiments.{MODULES.get(name, name)}")


def recipe_config(name: str, *overrides: str, preset: str = "ci"):
    """The recipe's composed config for ``preset`` plus ``overrides`` (Hydra's own compose)."""
    from torchrl_flowvla.experiments.tabletop import conf_dir

    conf = conf_dir(name)  # every recipe's config lives in the package
    with initialize_config_dir(str(conf), version_base="1.3"):
        return compose("config", overrides=[f"preset={preset}", "out_dir=/tmp/unused", *overrides])


def run_recipe(script: str, *overrides: str, cwd=ROOT, timeout: int = 900):
    """``python recipes/<script> OVERRIDES`` as a user runs it (the CLI end to end)."""
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / script), *overrides],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
