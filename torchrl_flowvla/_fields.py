"""The dict form of the package's frozen config dataclasses (a leaf: it imports nothing of
the package): ``to_dict`` for JSON, checkpoints and cache keys, and ``from_dict``, which
refuses a field the dataclass does not have, naming it."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import ClassVar

__all__ = ["DictFields"]


class DictFields:
    """Mixin of a frozen dataclass: :meth:`to_dict` (its tuple fields named in
    ``LIST_FIELDS`` as lists, the form JSON gives back) and :meth:`from_dict`."""

    LIST_FIELDS: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        for name in self.LIST_FIELDS:
            out[name] = list(out[name])
        return out

    @classmethod
    def from_dict(cls, data: Mapping):
        data = dict(data)
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"{cls.__name__} got unknown fields {unknown}")
        return cls(**data)
