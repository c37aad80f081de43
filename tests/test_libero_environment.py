"""Runs the real-LIBERO tests (tests/test_libero.py) in the LIBERO environment,
``.venv-libero`` (scripts/setup_libero.sh; ``mujoco<4``, which the tabletop suites' dm_control
cannot share). Skipped where that environment was not built."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYTHON = ROOT / ".venv-libero" / "bin" / "python"


@pytest.mark.skipif(
    not PYTHON.exists(), reason="no .venv-libero: bash scripts/setup.sh --with-libero"
)
def test_real_libero_suite_passes_in_its_environment():
    done = subprocess.run(
        [str(PYTHON), "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_libero.py"],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    tail = done.stdout[-3000:] + done.stderr[-2000:]
    assert done.returncode == 0, tail
    assert "7 passed" in done.stdout, tail
