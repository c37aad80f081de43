"""``tune_malloc``: glibc's thresholds fixed (a step's large tensors come from the heap, not
fresh mmaps whose pages fault in again), bad values refused by name, the user's own malloc
settings left alone, and the Trainer calling it unless told not to."""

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


_MMAPPED = """
import ctypes, sys, torch
from torchrl_flowvla.training.host import tune_malloc

class Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Mallinfo2
if sys.argv[1] == "tuned":
    assert tune_malloc()
before = libc.mallinfo2().hblkhd  # bytes in mmapped blocks
block = torch.empty(16 * 2**20)  # a 64 MB tensor, alive
print(libc.mallinfo2().hblkhd - before)
"""


@pytest.mark.skipif(
    not GLIBC or not hasattr(ctypes.CDLL(None), "mallinfo2"), reason="glibc >= 2.33 only"
)
def test_a_tuned_process_takes_large_tensors_from_its_heap_not_fresh_mmaps():
    """glibc as it starts maps every block over its mmap threshold afresh (the threshold
    rises as blocks are freed, but never past 32 MB), so each such tensor's pages fault in
    again; tuned, blocks up to 256 MiB come from the heap. Each case in a fresh process."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env.pop("GLIBC_TUNABLES", None)
    mapped = {}
    for mode in ("default", "tuned"):
        out = subprocess.run(
            [sys.executable, "-c", _MMAPPED, mode], env=env, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        mapped[mode] = int(out.stdout.split()[-1])
    assert mapped["default"] >= 64 * 2**20 and mapped["tuned"] == 0, mapped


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
