"""Atomic file writes: a temporary name in the same folder, then a rename.

A reader never sees half a file under the final name, and a killed writer leaves
only a temporary ``.<stem>.tmp<pid><suffix>`` behind, which
:meth:`pipeline.workdir.WorkDir.remove_stale_temporaries` recognises. The suffix is
kept so that format-sniffing writers (OpenImageIO, FFmpeg) see the right extension.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def temporary_name(dest: Path) -> Path:
    """The temporary path a write of ``dest`` goes through."""
    return dest.with_name(f".{dest.stem}.tmp{os.getpid()}{dest.suffix}")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is renamed onto ``path``.

    On any exception the temporary is removed and the exception propagates; the
    file under ``path`` (if any) is untouched. Parent folders are created.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(dest)
    try:
        yield tmp
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, fsynced before the rename."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically, fsynced before the rename."""
    return atomic_write_bytes(path, text.encode("utf-8"))
