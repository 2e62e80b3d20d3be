"""Atomic writes: a temporary name in the same folder, then a rename.

A reader never sees half a file (or half a folder) under the final name, and a killed
writer leaves only a temporary ``.<stem>.tmp<pid><suffix>`` behind, which
:meth:`pipeline.workdir.WorkDir.remove_stale_temporaries` recognises. The suffix is
kept so that format-sniffing writers (OpenImageIO, FFmpeg) see the right extension.

Every writer in relume goes through this module: one file (:func:`atomic_path`,
:func:`atomic_write_bytes`, :func:`atomic_write_text`), several files committed together
in order (:func:`atomic_paths`), or a whole folder (:func:`atomic_directory`);
:func:`prepare_destination` makes an output's folder, or says why it cannot.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from pipeline.errors import ImageFileError


def temporary_name(dest: Path) -> Path:
    """The temporary path a write of ``dest`` goes through."""
    return dest.with_name(f".{dest.stem}.tmp{os.getpid()}{dest.suffix}")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write; on success it is renamed onto ``path``.

    On any exception the temporary is removed and the exception propagates; the
    file under ``path`` (if any) is untouched. Parent folders are created.
    """
    with atomic_paths([path]) as (tmp,):
        yield tmp


@contextmanager
def atomic_paths(paths: Sequence[str | os.PathLike]) -> Iterator[list[Path]]:
    """Yield temporary paths for several files; on success they are renamed in order.

    The last file renamed is the commit marker (e.g. a bracket's sidecar, after its
    frames). On any exception every temporary, and every file this call already renamed
    into place, is removed, so the set appears whole or not at all.
    """
    dests = [Path(p) for p in paths]
    temps = [temporary_name(d) for d in dests]
    for dest in dests:
        dest.parent.mkdir(parents=True, exist_ok=True)
    done: list[Path] = []
    try:
        yield temps
        for tmp, dest in zip(temps, dests):
            os.replace(tmp, dest)
            done.append(dest)
    except BaseException:
        for path in (*temps, *done):
            path.unlink(missing_ok=True)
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


@contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder to fill; on success it replaces the folder ``path``.

    A folder already at ``path`` is first renamed aside (``.<name>.tmp<pid>.old``) and
    removed after the new one is in place, so ``path`` never holds a mix of both. On any
    exception the temporary folder is removed and ``path`` is untouched.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp{os.getpid()}")
    old = tmp.with_name(f"{tmp.name}.old")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        yield tmp
        if dest.exists():
            os.replace(dest, old)
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)


def prepare_destination(path: str | os.PathLike) -> Path:
    """Create the folder of an output file, or raise :class:`ImageFileError` naming it."""
    dest = Path(path)
    blocker = next((p for p in dest.parents if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        raise ImageFileError(f"{dest}: cannot create the output folder, {blocker} is a file")
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ImageFileError(f"{dest}: cannot create the output folder ({exc.strerror or exc})") from exc
    if not os.access(dest.parent, os.W_OK):
        raise ImageFileError(f"{dest}: output folder {dest.parent} is not writable")
    return dest
