"""Load a recipe's module and compose its Hydra config in-process (no subprocess)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]


def load_recipe(name: str, script: str = "train.py"):
    """``recipes/<name>/<script>`` as a module (under a unique name)."""
    path = ROOT / "recipes" / name / script
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def recipe_config(name: str, *overrides: str, preset: str = "ci"):
    """The recipe's composed config for ``preset`` plus ``overrides`` (Hydra's own compose)."""
    conf = ROOT / "recipes" / name / "conf"
    if not conf.exists():  # the tabletop pipeline's configs live in the package
        from torchrl_flowvla.experiments.tabletop import conf_dir

        conf = conf_dir(name)
    with initialize_config_dir(str(conf), version_base="1.3"):
        return compose("config", overrides=[f"preset={preset}", "out_dir=/tmp/unused", *overrides])
