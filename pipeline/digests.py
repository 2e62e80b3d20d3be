"""SHA-256 digests of what relume records as inputs and outputs: files, folders, texts and
arrays (hex strings)."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import BinaryIO

import numpy as np


def file_digest(path: str | os.PathLike, *,
                opener: Callable[[str | os.PathLike], BinaryIO] = lambda p: open(p, "rb")) -> str:
    """SHA-256 of a file's bytes; ``opener`` opens it for binary reading (e.g.
    :func:`pipeline.captures.open_regular`, which refuses FIFOs and oversized files)."""
    with opener(path) as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def files_digest(paths: Iterable[str | os.PathLike], *,
                 opener: Callable[[str | os.PathLike], BinaryIO] = lambda p: open(p, "rb")) -> str:
    """SHA-256 over the SHA-256 of each file's bytes, in the order given (a capture's
    content hash: sidecar first, then its frames)."""
    h = hashlib.sha256()
    for path in paths:
        h.update(bytes.fromhex(file_digest(path, opener=opener)))
    return h.hexdigest()


def tree_digest(folder: str | os.PathLike) -> str:
    """SHA-256 of a folder's tree (a field store): every entry's path relative to ``folder``,
    in sorted order, with the SHA-256 of a regular file's bytes, the target of a symbolic link
    (never followed) or the kind of anything else (a FIFO is never opened).

    Raises
    ------
    OSError
        A folder of the tree or a file cannot be read.
    """
    root = Path(folder)
    h = hashlib.sha256()

    def fail(exc: OSError) -> None:
        raise exc

    for top, folders, files in os.walk(root, onerror=fail):  # a linked folder is listed, not entered
        folders.sort()
        for name in sorted(folders + files):
            path = Path(top, name)
            if path.is_symlink():
                entry = b"link " + os.fsencode(os.readlink(path))
            elif path.is_dir():
                entry = b"folder"
            elif path.is_file():
                entry = b"file " + file_digest(path).encode()
            else:
                entry = b"special"
            h.update(os.fsencode(path.relative_to(root).as_posix()) + b"\0" + entry + b"\n")
    return h.hexdigest()


def text_digest(text: str) -> str:
    """SHA-256 of a text (UTF-8)."""
    return hashlib.sha256(text.encode()).hexdigest()


def array_digest(*arrays: np.ndarray | None) -> str:
    """SHA-256 of arrays' shapes, dtypes and bytes (``None`` hashes as absent)."""
    h = hashlib.sha256()
    for a in arrays:
        if a is None:
            h.update(b"none;")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()
