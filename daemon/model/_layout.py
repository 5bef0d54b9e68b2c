"""Named layouts of the flat vectors that the compiled kernels take.

The kernels take their data packed into a few flat arrays (each dispatched argument costs
time), and read it back by offset. A :class:`Layout` declares such a vector once, as an
ordered list of named fields with their sizes; the offsets the kernels use are read from
it by name (``FX["pp"]``), the packer writes by name (:meth:`Layout.pack`), and a test
reads every field back by name. A new field therefore moves every later offset with it,
and no offset is computed by hand.

The offsets are plain ``int`` module constants where the kernels use them: numba freezes
global integers into the compiled code, so a named offset costs nothing at run time.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray

__all__ = ["Layout", "LayoutError"]


class LayoutError(ValueError):
    """Values handed to :meth:`Layout.pack` do not match the layout's fields."""


class Layout:
    """An ordered list of named fields of a flat vector, each ``size`` entries long."""

    def __init__(self, *fields: tuple[str, int]) -> None:
        self.fields: tuple[tuple[str, int], ...] = tuple(fields)
        self._offsets: dict[str, int] = {}
        at = 0
        for name, size in self.fields:
            if name in self._offsets:
                raise LayoutError(f"field {name!r} is declared twice")
            if size < 1:
                raise LayoutError(f"field {name!r} has size {size}; a field needs size >= 1")
            self._offsets[name] = at
            at += size
        #: number of entries of the whole vector
        self.size = at

    @property
    def names(self) -> tuple[str, ...]:
        """The field names in vector order."""
        return tuple(name for name, _ in self.fields)

    def __getitem__(self, name: str) -> int:
        """The offset of field ``name``."""
        return self._offsets[name]

    def span(self, name: str) -> slice:
        """The entries of field ``name``."""
        at = self._offsets[name]
        return slice(at, at + dict(self.fields)[name])

    def pack(self, values: Mapping[str, Any], dtype: DTypeLike = np.float64) -> NDArray[Any]:
        """One vector holding each field's value (scalar or array of the field's size)."""
        missing = [n for n in self.names if n not in values]
        extra = [n for n in values if n not in self._offsets]
        if missing or extra:
            raise LayoutError(f"fields missing: {missing}, not in the layout: {extra}")
        out = np.empty(self.size, dtype=dtype)
        for name, size in self.fields:
            flat = np.asarray(values[name], dtype=dtype).reshape(-1)
            if flat.shape[0] != size:
                raise LayoutError(f"field {name!r} takes {size} values, got {flat.shape[0]}")
            out[self.span(name)] = flat
        return out

    def unpack(self, vec: ArrayLike) -> dict[str, NDArray[Any]]:
        """The fields of ``vec`` (at least :attr:`size` long) by name, each a flat array."""
        arr = np.asarray(vec)
        if arr.shape[0] < self.size:
            raise LayoutError(f"vector of {arr.shape[0]} entries, the layout needs {self.size}")
        return {name: arr[self.span(name)] for name in self.names}
