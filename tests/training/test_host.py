"""``tune_malloc``: glibc's thresholds fixed (a step's few-MB tensors stop faulting in fresh
pages), bad values refused by name, the user's own malloc settings left alone."""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys

import pytest
from test_compile import Batches, make

from torchrl_flowvla.training import host
from torchrl_flowvla.training import trainer as trainer_module
from torchrl_flowvla.training.config import TrainerConfig
from torchrl_flowvla.training.trainer import Trainer

GLIBC = sys.platform.startswith("linux") and hasattr(ctypes.CDLL(None), "gnu_get_libc_version")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mmap_threshold": 0}, "mmap_threshold must be an integer in"),
        ({"trim_threshold": 2**31}, "trim_threshold must be an integer in"),
        ({"mmap_threshold": 1.5}, "got 1.5"),
    ],
)
def test_bad_thresholds_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        host.tune_malloc(**kwargs)


def test_the_users_own_malloc_settings_win(monkeypatch):
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.mmap_threshold=4096")
    assert host.tune_malloc() is False
    monkeypatch.delenv("GLIBC_TUNABLES")
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "1")
    assert host.tune_malloc() is False


_FAULTS = """
import resource, sys, torch
from torchrl_flowvla.training.host import tune_malloc
if sys.argv[1] == "tuned":
    assert tune_malloc()
sizes = [(1024, 1024), (1536, 1024), (1024, 1024), (2048, 1024)]  # 4-8 MB of floats
for shape in sizes:  # the heap's first touch
    torch.ones(shape)
before = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
for _ in range(10):
    for shape in sizes:
        torch.ones(shape)  # allocated, written, freed
print(resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before)
"""


@pytest.mark.skipif(not GLIBC, reason="glibc's allocator only")
def test_a_tuned_process_reuses_its_heap_for_few_megabyte_tensors():
    """Each in a fresh process (a test process's heap is fragmented by the tests before)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env.pop("GLIBC_TUNABLES", None)
    env["OMP_NUM_THREADS"] = "1"  # the fills on the measured thread
    faults = {}
    for mode in ("default", "tuned"):
        out = subprocess.run(
            [sys.executable, "-c", _FAULTS, mode], env=env, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        faults[mode] = int(out.stdout.split()[-1])
    # 10 rounds of 22 MB (about 5,600 pages): glibc as it starts faults thousands of them in
    # again (about 7,000 on this machine); tuned, the heap is reused
    assert faults["tuned"] < 100 and faults["default"] > 10 * faults["tuned"] + 1000, faults


def test_the_trainer_tunes_malloc_unless_told_not_to(monkeypatch):
    calls = []
    monkeypatch.setattr(trainer_module, "tune_malloc", lambda: calls.append(1))
    policy = make()
    for flag, expected in ((True, [1]), (False, [])):
        calls.clear()
        cfg = TrainerConfig(steps=1, warmup_steps=0, tune_malloc=flag, ema_decay=None)
        Trainer(policy.loss_module(), policy.parameters(), Batches(), cfg, progress=False).fit()
        assert calls == expected
    with pytest.raises(ValueError, match="tune_malloc must be true or false, got 1"):
        TrainerConfig(steps=1, warmup_steps=0, tune_malloc=1)
