"""The subpackages' curated surfaces: every name in ``__all__`` resolves to the object its
defining module holds, and importing ``data`` or ``evaluation`` loads no MuJoCo and no
optional dataset package (their names load on first use)."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest


@pytest.mark.parametrize("package", ["data", "evaluation", "envs", "components", "policies"])
def test_every_exported_name_resolves(package):
    module = importlib.import_module(f"torchrl_flowvla.{package}")
    assert module.__all__, package
    for name in module.__all__:
        assert getattr(module, name) is not None, (package, name)
    with pytest.raises(AttributeError, match="has no attribute 'not_a_name'"):
        module.not_a_name  # noqa: B018


def test_importing_data_and_evaluation_loads_nothing_heavy():
    code = (
        "import sys, torchrl_flowvla.data, torchrl_flowvla.evaluation\n"
        "print(sorted(m for m in ('mujoco', 'dm_control', 'datasets', 'av') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[]"
