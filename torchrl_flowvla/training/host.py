"""glibc's allocator, set for a training process's CPU tensors.

PyTorch's CPU allocator takes every tensor from ``malloc`` and gives it back on free. glibc
serves a block above its mmap threshold (128 KiB at start, raised as such blocks are freed)
with a fresh ``mmap``, and returns the top of its heap to the kernel once more than its trim
threshold is free there. A training step allocates and frees tensors of a few megabytes
(the cpu preset's attention scores are 3.3 MB in fp32) in an order that keeps defeating
both: on one machine a cpu-preset step took thousands of minor page faults (2,900 in fp32,
5,500 in bf16), each a page the kernel zeroed again, and with both thresholds fixed high
(tens of faults) an fp32 step ran 1.04x and a bf16 step 1.14x faster
(``benchmarks/malloc_speed.py``; benchmarks/README.md). Where a block comes from never
changes what is computed: the losses are bit-identical either way.

:func:`tune_malloc` fixes both thresholds through ``mallopt``;
:meth:`~torchrl_flowvla.training.Trainer.fit` calls it first (``TrainerConfig.tune_malloc``,
on by default). It is a no-op off glibc and where the user has set glibc's malloc tunables
(``GLIBC_TUNABLES=glibc.malloc.*`` or the ``MALLOC_*_`` variables): theirs win. The cost is
memory: freed heap up to the trim threshold stays with the process.
"""

from __future__ import annotations

import ctypes
import os
import sys

from torchrl_flowvla._checks import is_int

__all__ = ["tune_malloc"]

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_INT_MAX = 2**31 - 1  # mallopt takes a C int

_tuned: tuple[int, int] | None = None


def _user_set_malloc() -> bool:
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    return "glibc.malloc." in tunables or any(
        name.startswith("MALLOC_") and name.endswith("_") for name in os.environ
    )


def tune_malloc(mmap_threshold: int = 256 * 2**20, trim_threshold: int = 2**30) -> bool:
    """Fixes glibc's mmap threshold (blocks below it come from the heap) and trim threshold
    (free heap kept before any is returned), in bytes. Returns True when both were set (now
    or by an earlier call), False off glibc or where the user set glibc's malloc tunables."""
    global _tuned
    for name, value in (("mmap_threshold", mmap_threshold), ("trim_threshold", trim_threshold)):
        if not is_int(value) or not 0 < value <= _INT_MAX:
            raise ValueError(f"{name} must be an integer in [1, {_INT_MAX}], got {value!r}")
    if not sys.platform.startswith("linux") or _user_set_malloc():
        return False
    if _tuned == (mmap_threshold, trim_threshold):
        return True
    libc = ctypes.CDLL(None)
    if not hasattr(libc, "gnu_get_libc_version") or not hasattr(libc, "mallopt"):
        return False  # musl and others: their allocators have no such thresholds
    ok = libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1
    ok = libc.mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1 and ok
    if ok:
        _tuned = (mmap_threshold, trim_threshold)
    return ok
