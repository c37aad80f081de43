"""Runs the real-LIBERO tests (tests/envs/test_libero.py) in the LIBERO environment,
``.venv-libero`` (scripts/setup_libero.sh; ``mujoco<4``, which the tabletop suites' dm_control
cannot share). Skipped where that environment was not built; a built one that cannot import
what the tests need fails with the module's name and the fix, before any LIBERO test runs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PYTHON = ROOT / ".venv-libero" / "bin" / "python"
NEEDS = ("torch", "torchrl", "tensordict", "torchrl_flowvla", "libero.libero", "robosuite")
PROBE = (
    "import importlib, sys\n"
    "for name in sys.argv[1:]:\n"
    "    try:\n"
    "        importlib.import_module(name)\n"
    "    except Exception as err:\n"
    "        print(name, type(err).__name__, err)\n"
    "        sys.exit(3)\n"
)


def missing_module(python: Path) -> str | None:
    """The first module of :data:`NEEDS` that ``python`` cannot import (with the error), or
    None when it imports them all."""
    done = subprocess.run(
        [str(python), "-c", PROBE, *NEEDS], capture_output=True, text=True, timeout=300
    )
    if done.returncode == 0:
        return None
    return (done.stdout + done.stderr).strip().splitlines()[-1]


def run_libero_suite(python: Path, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(python), "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/envs/test_libero.py"],
        cwd=cwd, capture_output=True, text=True, timeout=900,
    )  # fmt: skip


@pytest.mark.skipif(
    not PYTHON.exists(), reason="no .venv-libero: bash scripts/setup.sh --with-libero"
)
def test_real_libero_suite_passes_in_its_environment():
    missing = missing_module(PYTHON)
    if missing is not None:
        pytest.fail(
            f".venv-libero cannot import {missing}. It must see the packages of the "
            "interpreter that ran the setup; rebuild it with: bash scripts/setup_libero.sh "
            "(run by that interpreter: PYTHON=/path/to/python bash scripts/setup_libero.sh)",
            pytrace=False,
        )
    done = run_libero_suite(PYTHON)
    tail = done.stdout[-3000:] + done.stderr[-2000:]
    assert done.returncode == 0, tail
    assert "7 passed" in done.stdout, tail


@pytest.mark.slow
def test_setup_inside_a_fresh_venv_gives_a_working_libero_environment(tmp_path):
    """The way it failed: a fresh venv (no torch in it, none in its base's view either way),
    the setup run from inside it, then the LIBERO suite in the .venv-libero it built."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    repo = tmp_path / "repo"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(repo)], check=True, timeout=300)
    env = {
        **os.environ,
        "PATH": f"{venv / 'bin'}:{os.environ['PATH']}",
        "VIRTUAL_ENV": str(venv),
        "PYTHON": str(python),
    }
    done = subprocess.run(
        ["bash", "scripts/setup.sh", "--with-libero"],
        cwd=repo, env=env, capture_output=True, text=True, timeout=3600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    libero = repo / ".venv-libero" / "bin" / "python"
    assert missing_module(libero) is None
    done = run_libero_suite(libero, cwd=repo)
    assert done.returncode == 0 and "7 passed" in done.stdout, done.stdout[-3000:]


@pytest.mark.slow
@pytest.mark.skipif(
    not PYTHON.exists(), reason="no .venv-libero: bash scripts/setup.sh --with-libero"
)
def test_the_libero_preset_end_to_end_in_its_environment():
    """tests/envs/test_libero.py's slow end-to-end test (record real LIBERO, write v3.0, train
    the ``libero`` preset 20 steps, evaluate one episode, serve and query it), in
    ``.venv-libero``."""
    done = subprocess.run(
        [str(PYTHON), "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "slow",
         "tests/envs/test_libero.py"],
        cwd=ROOT, capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    assert done.returncode == 0 and "1 passed" in done.stdout, done.stdout[-3000:]
