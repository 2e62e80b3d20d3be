"""One logging setup for the ``relume`` program: the console goes through tqdm, run logs to files.

The console handler writes with ``tqdm.write``, so a log line is printed above the
progress bars instead of being glued to the end of one. A record logged with
``extra=FILE_ONLY`` reaches the run's log file but not the console (the run summary,
which the console shows on stdout instead, or not at all under ``-q``).
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterable, Iterator

#: Format of every log line, on the console and in run logs.
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
#: ``extra=`` of a record meant for log files only.
FILE_ONLY = {"console": False}
#: Dask loggers that report each worker process killed by an orderly close.
_CLOSE_LOGGERS = ("distributed.nanny",)

log = logging.getLogger("relume")


class ConsoleHandler(logging.Handler):
    """Log records to the current ``sys.stderr`` through ``tqdm.write`` (progress bars stay whole).

    The stream is looked up per record, so a replaced ``sys.stderr`` (pytest's capture,
    a redirection) is honoured; records marked :data:`FILE_ONLY` are dropped.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return getattr(record, "console", True) and super().filter(record)

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # noqa: BLE001  (logging's own contract: report, never raise)
            self.handleError(record)


def configure_logging(quiet: bool = False, verbose: bool = False) -> None:
    """The program's console logging: WARNING with ``quiet``, DEBUG with ``verbose``, else INFO.

    Idempotent: a second call replaces the console handler of the first.
    """
    level = logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO
    root = logging.getLogger()
    for handler in [h for h in root.handlers if isinstance(h, ConsoleHandler)]:
        root.removeHandler(handler)
    handler = ConsoleHandler()
    handler.setFormatter(logging.Formatter(LOG_FORMAT, datefmt="%H:%M:%S"))
    root.addHandler(handler)
    root.setLevel(level)


def say(lines: Iterable[str], *, quiet: bool) -> None:
    """A command's result lines: on stdout, or under ``-q`` to the log at INFO only."""
    lines = list(lines)
    if quiet:
        for line in lines:
            log.info(line)
    elif lines:
        print("\n".join(lines))


@contextlib.contextmanager
def orderly_close() -> Iterator[None]:
    """Silence Dask's per-worker warnings while relume itself closes its cluster.

    Closing a LocalCluster stops its worker processes; the nanny logs each one it
    has to terminate as a warning, which on an orderly close is no news. Only these
    loggers are raised to ERROR, and only inside the block.
    """
    loggers = [logging.getLogger(name) for name in _CLOSE_LOGGERS]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)
