"""The subpackages' curated surfaces: every name in ``__all__`` resolves to the object its
defining module holds, and importing ``data`` or ``evaluation`` loads no MuJoCo and no
optional dataset package (their names load on first use)."""

from __future__ import annotations

import importlib
import os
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


def _run_without_mujoco_gl(code: str) -> str:
    """``code`` in a fresh interpreter with ``MUJOCO_GL`` unset; its stdout."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_importing_the_package_sets_no_environment_variable():
    code = (
        "import os; before = dict(os.environ)\n"
        "import torchrl_flowvla, torchrl_flowvla.envs, torchrl_flowvla.policies\n"
        "print(sorted(set(os.environ.items()) ^ set(before.items())))"
    )
    assert _run_without_mujoco_gl(code).strip() == "[]"


def test_the_envs_render_headless_whatever_mujoco_chose_on_import():
    """With ``MUJOCO_GL`` unset, importing torchrl first makes MuJoCo pick GLFW (a display);
    the tabletop env still renders, on the EGL renderer it chooses itself, and a bad
    ``MUJOCO_GL`` is refused by name."""
    code = (
        "import torchrl.envs, mujoco\n"
        "from mujoco.rendering.classic import gl_context\n"
        "chosen = gl_context.GLContext\n"
        "from torchrl_flowvla.envs import make_env\n"
        "env = make_env('goal', 0, image_size=32)\n"
        "td = env.reset()\n"
        "image = td['observation', 'image'].float()\n"
        "print(chosen.__module__, gl_context.GLContext is chosen, image.std().item() > 1)"
    )
    assert _run_without_mujoco_gl(code).split() == ["mujoco.glfw", "True", "True"]


def test_a_bad_mujoco_gl_is_refused_by_name(monkeypatch):
    from torchrl_flowvla.envs.rendering import gl_backend

    monkeypatch.setenv("MUJOCO_GL", "vulkan")
    with pytest.raises(ValueError, match="MUJOCO_GL must be one of .* got 'vulkan'"):
        gl_backend()
    monkeypatch.delenv("MUJOCO_GL")
    assert gl_backend() == "egl"


def test_the_integrations_surface_loads_each_bridge_on_first_use():
    code = (
        "import sys, torchrl_flowvla.integrations as i\n"
        "print(sorted(m for m in ('websockets', 'msgpack', 'vla_eval') if m in sys.modules))\n"
        "print(' '.join(i.__all__))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    loaded, names = done.stdout.splitlines()
    assert loaded == "[]" and {"PolicyServer", "FlowVLAModelServer"} <= set(names.split())
    pytest.importorskip("msgpack")
    pytest.importorskip("websockets")
    import torchrl_flowvla.integrations as integrations

    assert integrations.PolicyAdapter.__module__ == "torchrl_flowvla.integrations.openpi"
