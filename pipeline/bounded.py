"""Bounded reads of files relume did not write itself: bracket sidecars, configs, downloaded
field stores.

Every read here is limited before it starts: regular files only (a FIFO or ``/dev/zero`` is
refused on the open descriptor, never read), a size limit on the file, a nesting limit on
JSON, number literals of at most :data:`MAX_NUMBER_CHARS` characters (a 5,000-digit
integer would raise the interpreter's int-conversion limit), and for a numpy ``.npz`` file the declared dtype, shape and uncompressed size of each
member checked against what the caller expects before any member is decompressed. Each
function raises the error type its caller names (the file's kind: :class:`ImageFileError`
for captures, :class:`FieldFormatError` for field stores), with the file in the message.
"""

from __future__ import annotations

import json
import math
import os
import stat
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from stages.errors import RelumeError

#: Longest number literal accepted (characters): a float64 needs at most 24, so a longer one
#: is no measurement, only a way to make the parser work hard.
MAX_NUMBER_CHARS = 40
#: Declared (dtype, shape) of each member of an ``.npz`` file, by array name.
NpzDeclared = dict[str, tuple[np.dtype, tuple[int, ...]]]
#: Bytes of an ``.npy`` member's header read before its shape is known (numpy's own limit).
MAX_NPY_HEADER_BYTES = 10000


def _kind(mode: int) -> str:
    """What a file of ``mode`` is, in words."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "a special file"


def open_regular(path: str | os.PathLike, max_bytes: int, error: type[RelumeError], *,
                 follow_links: bool = True) -> BinaryIO:
    """Open a regular file of at most ``max_bytes`` for binary reading, never blocking.

    The file is opened non-blocking and checked on the open descriptor (no race with a
    file swapped after a check), so a FIFO or a device is refused, not read.

    Parameters
    ----------
    path : the file.
    max_bytes : largest size accepted.
    error : the exception raised, naming ``path``.
    follow_links : with False a symbolic link is refused instead of followed.

    Raises
    ------
    error
        Missing, not a regular file, a link (``follow_links=False``) or too large.
    """
    p = Path(path)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    if not follow_links:
        flags |= os.O_NOFOLLOW
    try:
        fd = os.open(p, flags)
    except OSError as exc:
        raise error(f"{p}: cannot open ({exc.strerror})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_size > max_bytes:
        os.close(fd)
        what = _kind(st.st_mode) if not stat.S_ISREG(st.st_mode) else f"{st.st_size} bytes"
        raise error(f"{p}: {what}, expected a regular file of at most {max_bytes} bytes")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def json_depth(data: Any, limit: int) -> int:
    """Nesting depth of parsed JSON, counted up to ``limit + 1`` (iterative: no recursion)."""
    deepest, stack = 0, [(data, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, (dict, list)):
            deepest = max(deepest, depth)
            if depth > limit:
                return depth
            stack.extend((v, depth + 1) for v in (value.values() if isinstance(value, dict) else value))
    return deepest


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def number_text(text: str) -> str:
    """``text``, a number literal, if it is at most :data:`MAX_NUMBER_CHARS` long.

    Raises
    ------
    ValueError
        For a longer literal, naming its length.
    """
    if len(text) > MAX_NUMBER_CHARS:
        raise ValueError(f"a number of {len(text)} characters (at most {MAX_NUMBER_CHARS} expected)")
    return text


def parse_json(text: str | bytes, max_depth: int, error: type[RelumeError], where: str) -> Any:
    """Parse standard JSON (no ``NaN`` or ``Infinity``) of at most ``max_depth`` levels of
    nesting and number literals of at most :data:`MAX_NUMBER_CHARS` characters; ``where``
    (a file, an array of a file) names it in the message.

    Raises
    ------
    error
        Not UTF-8 JSON, a number too long, or nested too deeply.
    """
    try:
        data = json.loads(text, parse_constant=_no_constant,
                          parse_int=lambda t: int(number_text(t)),
                          parse_float=lambda t: float(number_text(t)))
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is a ValueError
        raise error(f"{where}: unreadable or not JSON ({exc})") from None
    except RecursionError:
        data, depth = None, max_depth + 1
    else:
        depth = json_depth(data, max_depth)
    if depth > max_depth:
        raise error(f"{where}: JSON nested deeper than {max_depth} levels")
    return data


def read_json(path: str | os.PathLike, max_bytes: int, max_depth: int, error: type[RelumeError], *,
              follow_links: bool = True) -> Any:
    """Parse a JSON file of at most ``max_bytes`` (:func:`open_regular`) with
    :func:`parse_json`.

    Raises
    ------
    error
        Not a regular file of at most ``max_bytes``, not JSON, or nested too deeply.
    """
    with open_regular(path, max_bytes, error, follow_links=follow_links) as fh:
        raw = fh.read(max_bytes + 1)
    return parse_json(raw, max_depth, error, str(path))


def _member_header(z: zipfile.ZipFile, info: zipfile.ZipInfo) -> tuple[np.dtype, tuple[int, ...], int]:
    """``(dtype, shape, header bytes)`` of an ``.npy`` member, reading only its header."""
    with z.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)
        shape, _, dtype = read(fh, max_header_size=MAX_NPY_HEADER_BYTES)
        return dtype, tuple(int(n) for n in shape), fh.tell()


def read_npz(path: str | os.PathLike, max_bytes: int, check: Callable[[NpzDeclared], None],
             error: type[RelumeError], *, names: tuple[str, ...] | None = None,
             follow_links: bool = True) -> dict[str, np.ndarray]:
    """Arrays of a numpy ``.npz`` file, each checked before it is decompressed.

    Steps: the file must be regular and at most ``max_bytes`` (:func:`open_regular`); every
    zip member must be a ``NAME.npy`` array, named once, of no object dtype, whose size in
    the zip directory is exactly its ``.npy`` header plus its declared shape's bytes (so
    decompressing it yields no more than that); ``check`` then sees every member's declared
    dtype and shape and raises ``error`` where they differ from what the caller expects;
    only then are the arrays (all, or ``names``) read, never unpickling.

    Raises
    ------
    error
        Any of the above, or a truncated or corrupt file.
    """
    with open_regular(path, max_bytes, error, follow_links=follow_links) as fh:
        try:
            with zipfile.ZipFile(fh) as z:
                declared = _declared(path, z, max_bytes, error)
                check(declared)
                return {name: _read_member(z, name) for name in (names or tuple(declared))}
        except RelumeError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            raise error(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None


def _declared(path: str | os.PathLike, z: zipfile.ZipFile, max_bytes: int,
              error: type[RelumeError]) -> NpzDeclared:
    """Every member's declared (dtype, shape), its directory entry checked against them."""
    declared: NpzDeclared = {}
    infos = z.infolist()
    total = sum(info.file_size for info in infos)
    if total > max_bytes:
        raise error(f"{path}: members expand to {total} bytes, more than the {max_bytes} expected")
    for info in infos:
        name = info.filename[:-4] if info.filename.endswith(".npy") else ""
        if not name or name in declared:
            raise error(f"{path}: member {info.filename!r} is not a numpy array named once")
        dtype, shape, header = _member_header(z, info)
        if dtype.hasobject:
            raise error(f"{path}: array {name!r} holds Python objects (needs pickle)")
        nbytes = math.prod(shape) * dtype.itemsize
        if info.file_size != header + nbytes:
            raise error(f"{path}: array {name!r} declares {info.file_size} bytes in the zip directory, "
                        f"its shape {shape} {dtype} needs {header} + {nbytes}")
        declared[name] = (dtype, shape)
    return declared


def _read_member(z: zipfile.ZipFile, name: str) -> np.ndarray:
    with z.open(f"{name}.npy") as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)
