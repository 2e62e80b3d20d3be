"""Where a fit's per-frame sky tables live (issue 17).

A model keeps tables of the training skies that grow with the frames (the smooth model's
texel powers, the kernels' summed-area tables): about 1-3 MB per 512x256 map, so
thousands of frames do not fit in memory. The tables are built through a
:class:`TableSpace`: :class:`MemoryTables` (here) holds them as arrays, and the fit's
orchestration passes one that keeps them in files on disk, mapped read-only
(:mod:`pipeline.disktables`), which the model's numerics read as arrays all the same.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from stages.errors import InputError


class TableSpace:
    """Builds the tables of a fit. Subclasses decide where the arrays live."""

    def frames(self, name: str, frames: Iterable[np.ndarray], n: int, shape: tuple[int, ...],
               axis: int, dtype, slots: np.ndarray | None = None) -> np.ndarray:
        """A table of ``n`` frames given one at a time, the frames along ``axis``.

        Parameters
        ----------
        name : the table's name (a file name where tables live on disk).
        frames : n arrays of shape ``shape``.
        shape : ``s``, each frame's shape.
        axis : where the frame axis goes: the result is ``(*s[:axis], n, *s[axis:])``.
        dtype : the table's dtype.
        slots : (n,) int, a permutation: frame i goes to index ``slots[i]`` (default i).

        Returns
        -------
        The table, read-only where it lives on disk.
        """
        raise NotImplementedError

    def rows(self, name: str, rows: Iterable[np.ndarray], shape: tuple[int, ...], dtype
             ) -> np.ndarray:
        """A table of ``shape`` given one index of its first axis at a time (``shape[1:]``
        arrays), e.g. a table derived from another row by row."""
        raise NotImplementedError


def check_slots(n: int, slots: np.ndarray | None) -> np.ndarray:
    """(n,) int64 the slot of each frame (default 0 .. n - 1), checked to be a permutation."""
    if slots is None:
        return np.arange(n)
    slots = np.asarray(slots, np.int64)
    if slots.shape != (n,) or not np.array_equal(np.sort(slots), np.arange(n)):
        raise InputError(f"slots: expected a permutation of {n} frames, got shape {slots.shape}")
    return slots


def table_shape(shape: tuple[int, ...], n: int, axis: int) -> tuple[int, ...]:
    """``(*shape[:axis], n, *shape[axis:])``."""
    if not 0 <= axis <= len(shape):
        raise InputError(f"axis: {axis} is outside frames of {len(shape)} dimensions")
    return tuple(shape[:axis]) + (n,) + tuple(shape[axis:])


def counted(frames: Iterable[np.ndarray], n: int, shape: tuple[int, ...], what: str):
    """The frames as arrays, refusing more or fewer than ``n`` or another shape than
    ``shape`` (an :class:`InputError` naming ``what`` and the frame)."""
    count = 0
    for i, frame in enumerate(frames):
        if i >= n:
            raise InputError(f"{what}: more than the {n} expected")
        frame = np.asarray(frame)
        if frame.shape != tuple(shape):
            raise InputError(f"{what}[{i}]: expected shape {tuple(shape)}, got {frame.shape}")
        count += 1
        yield frame
    if count != n:
        raise InputError(f"{what}: {count} given, expected {n}")


class MemoryTables(TableSpace):
    """Tables as arrays in memory (in-memory fits, tests)."""

    def frames(self, name: str, frames: Iterable[np.ndarray], n: int, shape: tuple[int, ...],
               axis: int, dtype, slots: np.ndarray | None = None) -> np.ndarray:
        slots = check_slots(n, slots)
        out = np.empty(table_shape(shape, n, axis), dtype)
        for i, frame in enumerate(counted(frames, n, shape, name)):
            out[(slice(None),) * axis + (slots[i],)] = frame
        return out

    def rows(self, name: str, rows: Iterable[np.ndarray], shape: tuple[int, ...], dtype
             ) -> np.ndarray:
        out = np.empty(shape, dtype)
        for r, row in enumerate(counted(rows, shape[0], shape[1:], name)):
            out[r] = row
        return out


MEMORY = MemoryTables()
