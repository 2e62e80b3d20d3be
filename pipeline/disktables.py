"""A fit's per-frame sky tables in files, mapped read-only (issue 17).

:class:`DiskTables` is the :class:`stages.tables.TableSpace` of every fit run by
:mod:`pipeline.fitting`: each table is one ``.npy`` file in a folder beside the field
store, read through a read-only memory map, so a fit's anonymous memory does not grow
with its frames; the pages the numerics touch are the operating system's page cache,
shared by every worker on the machine and given back under memory pressure.

A table with the frames along an inner axis (the kernels' corner-major summed-area
tables, the smooth model's texel powers, frames last) cannot be written frame by frame
without touching every page of it for every frame, so it is written in two steps: the
frames in slot order into a spill file, then moved into place a block of rows at a time
(both with plain reads and writes, never through a map). Mapped tables pickle as their
path (a Dask worker opens the file itself: nothing large travels).

The pages a process touches through a map stay in its resident set until it unmaps them,
and a fit touches a table whole when it derives another from it (the texel luminance
from the texel powers) or gathers windows of it tile after tile: :func:`release_resident`
drops them from the process's resident set (they stay in the page cache, so the next
touch maps them again without reading the disk); the orchestration calls it after each
pass and each block of tiles, so a fit's resident memory does not grow with its frames.
"""

from __future__ import annotations

import mmap
import os
import shutil
import weakref
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from stages.tables import TableSpace, check_slots, counted, table_shape

#: Bytes moved per step of the out-of-place transposition (and written between two
#: releases of the resident pages while a table is derived row by row).
MOVE_BYTES = 64 * 2 ** 20


#: Every whole table this process has mapped, by id (views share their mapping).
_MAPPED: "weakref.WeakValueDictionary[int, MappedTable]" = weakref.WeakValueDictionary()


class MappedTable(np.memmap):
    """A read-only memory-mapped ``.npy`` table; pickles as its path when whole (a view
    pickles as its values, like any array)."""

    def __reduce__(self):
        if isinstance(self.base, mmap.mmap) and self.filename is not None:
            return open_table, (self.filename,)
        return np.asarray(self).__reduce__()


def open_table(path: str | os.PathLike) -> np.ndarray:
    """The ``.npy`` file at ``path`` as a read-only :class:`MappedTable` (an empty table
    as an empty array: an empty file cannot be mapped)."""
    with open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read(fh)
        offset = fh.tell()
    if fortran:
        raise ValueError(f"{path}: a Fortran-ordered table; tables are C-ordered")
    if int(np.prod(shape)) == 0:
        return np.empty(shape, dtype)
    table = MappedTable(path, dtype=dtype, mode="r", offset=offset, shape=shape)
    _MAPPED[id(table)] = table
    return table


def release_resident() -> int:
    """Drop this process's resident pages of every mapped table (``MADV_DONTNEED`` on a
    read-only file map: the data stay in the page cache and every array stays valid).

    Returns
    -------
    The number of maps released.
    """
    count = 0
    for table in list(_MAPPED.values()):
        mapping = getattr(table, "_mmap", None)
        if isinstance(mapping, mmap.mmap) and not mapping.closed:
            mapping.madvise(mmap.MADV_DONTNEED)
            count += 1
    return count


def _header(fh, shape: tuple[int, ...], dtype: np.dtype) -> int:
    """Write a ``.npy`` header for a C-ordered ``shape`` table; the data's offset."""
    np.lib.format.write_array_header_2_0(
        fh, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape})
    return fh.tell()


class DiskTables(TableSpace):
    """Tables as ``.npy`` files in ``folder`` (created; :meth:`remove` deletes it)."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        if self.folder.exists():
            shutil.rmtree(self.folder)      # a previous fit's tables: rebuilt, never trusted
        self.folder.mkdir(parents=True)

    def remove(self) -> None:
        """Delete the folder (maps already open stay valid until closed)."""
        shutil.rmtree(self.folder, ignore_errors=True)

    def frames(self, name: str, frames: Iterable[np.ndarray], n: int, shape: tuple[int, ...],
               axis: int, dtype, slots: np.ndarray | None = None) -> np.ndarray:
        dtype = np.dtype(dtype)
        slots = check_slots(n, slots)
        shape = tuple(int(s) for s in shape)
        frame_bytes = int(np.prod(shape)) * dtype.itemsize
        path = self.folder / f"{name}.npy"
        spill = path if axis == 0 else self.folder / f"{name}.spill"
        with open(spill, "wb") as fh:
            start = _header(fh, table_shape(shape, n, 0), dtype) if axis == 0 else 0
            for i, frame in enumerate(counted(frames, n, shape, name)):
                os.pwrite(fh.fileno(), np.ascontiguousarray(frame, dtype).data,
                          start + int(slots[i]) * frame_bytes)
            fh.truncate(start + n * frame_bytes)
        if axis:
            _move_frames(spill, path, n, shape, axis, dtype)
            spill.unlink()
        return open_table(path)

    def rows(self, name: str, rows: Iterable[np.ndarray], shape: tuple[int, ...], dtype
             ) -> np.ndarray:
        dtype = np.dtype(dtype)
        shape = tuple(int(s) for s in shape)
        path = self.folder / f"{name}.npy"
        written = 0
        with open(path, "wb") as fh:
            _header(fh, shape, dtype)
            for row in counted(rows, shape[0], shape[1:], name):
                fh.write(np.ascontiguousarray(row, dtype).data)
                written += row.nbytes
                if written >= MOVE_BYTES:   # rows derived from a mapped table touch it whole
                    release_resident()
                    written = 0
        return open_table(path)


def _move_frames(spill: Path, path: Path, n: int, shape: tuple[int, ...], axis: int,
                 dtype: np.dtype) -> None:
    """Write ``path``, the ``(*shape[:axis], n, *shape[axis:])`` table of the ``n`` frames
    of ``shape`` stored one after another in ``spill``: a block of ``shape[0]`` rows at a
    time, each read as one piece of every frame."""
    row_items = int(np.prod(shape[1:]))
    row_bytes = row_items * dtype.itemsize
    frame_bytes = shape[0] * row_bytes
    step = max(1, MOVE_BYTES // max(n * row_bytes, 1))
    with open(spill, "rb") as src, open(path, "wb") as out:
        _header(out, table_shape(shape, n, axis), dtype)
        block = np.empty((n, step * row_items), dtype)
        for r0 in range(0, shape[0], step):
            rows = min(step, shape[0] - r0)
            piece = block[:, :rows * row_items]
            for j in range(n):
                got = os.preadv(src.fileno(), [piece[j].data], j * frame_bytes + r0 * row_bytes)
                if got != rows * row_bytes:
                    raise OSError(f"{spill}: short read of frame {j} ({got} of {rows * row_bytes} bytes)")
            moved = np.moveaxis(piece.reshape((n, rows) + shape[1:]), 0, axis)
            out.write(np.ascontiguousarray(moved).data)
