"""Exclusive locks between relume processes (two overlapping cron runs, a run and a watch).

A lock is ``fcntl.flock`` on a file in the work directory's ``locks/`` folder. The
kernel releases it when the holder exits, also on ``kill -9``, so a crashed run
never leaves a stale lock behind. The file holds the holder's pid for humans.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterator
from pathlib import Path

from pipeline.errors import CatalogError

_POLL_S = 0.1


class LockBusy(CatalogError):
    """Another relume process holds the lock and did not release it in time."""


@contextlib.contextmanager
def exclusive_lock(path: str | os.PathLike, timeout_s: float) -> Iterator[Path]:
    """Hold an exclusive ``flock`` on ``path`` for the ``with`` block.

    Parameters
    ----------
    path : lock file (created if missing; never deleted, deleting would race).
    timeout_s : seconds to wait for another holder; 0 tries once.

    Raises
    ------
    LockBusy
        If the lock is still held after ``timeout_s``, naming the file and holder pid.
    """
    lock_path = Path(path)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = _read_holder(lock_path)
                    raise LockBusy(
                        f"{lock_path}: held by another relume process (pid {holder}) for more than "
                        f"{timeout_s:g} s; wait for it to finish or raise ingest.lock_timeout_s"
                    ) from None
                time.sleep(_POLL_S)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield lock_path
    finally:
        os.close(fd)  # closing the descriptor releases the flock


def _read_holder(path: Path) -> str:
    try:
        return path.read_text().strip() or "unknown"
    except (OSError, ValueError):  # ValueError: not UTF-8
        return "unknown"
