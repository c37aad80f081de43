"""Kept for old imports: the writers live in :mod:`torchrl_flowvla.io`."""

from torchrl_flowvla.io import (  # noqa: F401
    atomic_write_bytes,
    atomic_write_text,
    result_row,
    save_figure,
    write_json,
)
