"""The numba kernels compiled once per machine, in this process, before Dask workers start.

Every kernel of relume is ``cache=True``: numba writes the compiled code next to its
source (``__pycache__/*.nbi, *.nbc``, keyed by the source file, the function and
the signature) and any later process on this machine loads it instead of compiling.
Left alone, the first fit would compile in every worker at once, for minutes and
in silence. :func:`warm_up_fit` instead runs the fit once on a 2 x 2-pixel problem
of the same dtypes in the calling process: cold, that compiles and caches every
kernel a fit worker calls, with a log line first (``compiling ... kernels (once
per machine; N s on this machine last time (DATE))``, the time kept by the last cold
compile in :data:`COMPILE_RECORD`, or no time when none was measured here) and the
measured cost after; warm, it loads them from
the cache in well under a second and logs nothing above DEBUG.

Stages that run their kernels in this process compile them on first use;
:func:`compile_notice` (around a whole run) says so at the first such compile and
reports the run's total compile time at the end.

Whether a compile happened is taken from numba's ``numba:compile`` event, which
fires only when a kernel is compiled, not when it is loaded from the cache.

:class:`BackgroundWarmUp` runs :func:`warm_up_fit` in a child process from the start
of a run, so that on a cold machine the fit kernels compile on the other core while
the early stages (ingest, HDR merge, unwrap) run; the stage that needs them waits for
the child (:meth:`BackgroundWarmUp.wait`) and then loads them from the cache.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import json
import logging
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from stages.fit import FitParams

from numba.core import event

from pipeline.atomic import atomic_write_text

log = logging.getLogger("pipeline.jit")  # also when run as the background child (__main__)

#: Where each cold compile's measured time is kept, by kernel group, for the next
#: announcement: beside the compiled code of relume's sources (``__pycache__``), so it is as
#: local to this machine and checkout as numba's cache.
COMPILE_RECORD = Path(__file__).resolve().parent / "__pycache__" / "relume-compile-times.json"
#: True inside :func:`warm_up`, which announces its own compiles (:func:`compile_notice` keeps quiet).
_IN_WARM_UP: contextvars.ContextVar[bool] = contextvars.ContextVar("relume_in_warm_up", default=False)


@dataclass(frozen=True)
class WarmUp:
    """What a warm-up did: its wall time and how many functions numba compiled (0: all cached)."""

    seconds: float
    compiled: int


def warm_up(what: str, calls: Callable[[], Any], *, record: Path = COMPILE_RECORD) -> WarmUp:
    """Run ``calls`` (small calls that reach the kernels), saying so when they compile.

    Parameters
    ----------
    what : name of the kernels in the messages, e.g. "fit".
    calls : runs the kernels once on tiny inputs of the real dtypes.
    record : JSON file of the last measured cold compile of each kernel group: the
        announcement states it (or no time at all, when there is none), and a cold
        compile writes its own.

    Returns
    -------
    WarmUp
    """
    listener = _CompileCounter(lambda: log.info(
        "compiling %s kernels (once per machine%s); later runs load them from numba's cache",
        what, _last_time(what, record)))
    start = time.perf_counter()
    token = _IN_WARM_UP.set(True)
    try:
        with event.install_listener("numba:compile", listener):
            calls()
    finally:
        _IN_WARM_UP.reset(token)
    seconds = time.perf_counter() - start
    if listener.compiled:
        log.info("compiled %s kernels in %.1f s (%d functions)", what, seconds, listener.compiled)
        _remember(what, seconds, listener.compiled, record)
    else:
        log.debug("%s kernels loaded from numba's cache in %.2f s", what, seconds)
    return WarmUp(seconds=seconds, compiled=listener.compiled)


def _records(record: Path) -> dict[str, Any]:
    """The compile record's entries (empty when it is missing or unreadable)."""
    try:
        data = json.loads(record.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _last_time(what: str, record: Path) -> str:
    """``"; 147 s on this machine last time (2026-12-18)"`` from the record, or ``""``."""
    last = _records(record).get(what)
    try:
        return f"; {float(last['seconds']):.0f} s on this machine last time ({last['date']})"
    except (TypeError, KeyError, ValueError):
        return ""


def _remember(what: str, seconds: float, functions: int, record: Path) -> None:
    """Keep a cold compile's wall time for the next announcement (best effort)."""
    entries = _records(record)
    entries[what] = {"seconds": round(seconds, 1), "functions": functions,
                     "date": time.strftime("%Y-%m-%d", time.gmtime())}
    try:
        record.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(record, json.dumps(entries, indent=1))
    except OSError as exc:  # a read-only install: the next announcement just has no time
        log.debug("cannot keep the compile time in %s (%s)", record, exc)


def warm_up_fit(params: FitParams | None = None) -> WarmUp:
    """Compile or load every kernel a fit worker runs (:func:`stages.fit.fit_tile`).

    Fits a random 2 x 2-pixel tile over a 4 x 2 map twice, from scratch and then
    refining the first result, with ``params`` (a :class:`stages.fit.FitParams`;
    spatial correction forced on, 3 kernels); then the smooth model's sharp-pixel
    refinement and its render on a 2 x 2 image with every pixel a candidate. The
    kernels' argument types do not depend on the sizes or the parameter values, so
    this compiles the signatures the real tiles use.
    """
    import numpy as np

    from stages.fit import FitParams, fit_tile
    from stages.sat import corner_major_sat
    from stages.smooth import SmoothParams, fit_smooth, render_smooth_batch

    tiny = dataclasses.replace(params or FitParams(), kernels=3, spatial_correction=True)
    sharp = SmoothParams(cell_rows=2, cell_cols=4, rank=2, lam=1.0, sharp_window=1,
                         sharp_factor=1e-9, sharp_max_fraction=1.0)

    def calls() -> None:
        rng = np.random.default_rng(0)
        sat_cm = corner_major_sat(rng.random((6, 2, 4, 3)).astype(np.float32))
        observations = rng.random((6, 2, 2, 3)).astype(np.float32)
        mask = np.ones((2, 2), dtype=bool)
        first = fit_tile(sat_cm, observations, mask, tiny)
        fit_tile(sat_cm, observations, mask, tiny, init=first.field)
        lights = rng.random((10, 4, 8, 3)).astype(np.float32)
        images = np.repeat(lights.sum(axis=(1, 2))[:, None, None], 2, axis=1).repeat(2, axis=2)
        images[:, 0, 0] = 40 * lights[:, 0, 3]               # a mirror: refined, so rendered
        field, _ = fit_smooth(lights, images, sharp)
        render_smooth_batch(field, lights[:2])       # the one-pass kernel
        render_smooth_batch(field, lights)           # the products on decoded chunks

    return warm_up("fit", calls)


@contextlib.contextmanager
def compile_notice() -> Iterator[None]:
    """Log the first numba compile in the block (outside a :func:`warm_up`) and the total time.

    Silent when every kernel came from numba's cache.
    """
    listener = _CompileCounter(lambda: log.info(
        "compiling numba kernels on first use (once per machine; later runs load them from "
        "numba's cache)"), quiet_in_warm_up=True)
    with event.install_listener("numba:compile", listener):
        yield
    if listener.compiled:
        log.info("numba compiled %d functions in %.0f s of this run (once per machine)",
                 listener.compiled, listener.seconds)


class _CompileCounter(event.Listener):
    """Counts numba compiles (nested ones included) and their wall time (outermost ones).

    ``on_first`` is called at the first compile (with ``quiet_in_warm_up``: the first
    one outside a :func:`warm_up`).
    """

    def __init__(self, on_first: Callable[[], None], *, quiet_in_warm_up: bool = False):
        self.compiled = 0
        self.seconds = 0.0
        self._on_first = on_first
        self._quiet_in_warm_up = quiet_in_warm_up
        self._announced = False
        self._depth = 0
        self._start = 0.0

    def on_start(self, ev: event.Event) -> None:
        self.compiled += 1
        if self._depth == 0:
            self._start = time.perf_counter()
        self._depth += 1
        if not self._announced and not (self._quiet_in_warm_up and _IN_WARM_UP.get()):
            self._announced = True
            self._on_first()

    def on_end(self, ev: event.Event) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.seconds += time.perf_counter() - self._start


class BackgroundWarmUp:
    """:func:`warm_up_fit` in a child process (``python -m pipeline.jit PARAMS_JSON``).

    Use it as a context manager around a run: the child starts on entry and is waited
    for (or, if the run ends first, stopped) on exit. :meth:`wait` blocks until the
    child is done, so a stage compiles nothing the child is compiling. The child logs
    to this process's console (its compile announcement and time), at this process's
    level.
    """

    def __init__(self, params: FitParams):
        quiet = logging.getLogger().getEffectiveLevel() > logging.INFO
        self._args = [sys.executable, "-m", "pipeline.jit", json.dumps(dataclasses.asdict(params)),
                      "quiet" if quiet else "info"]
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> "BackgroundWarmUp":
        # its own process group: a Ctrl-C at the terminal reaches this process only (the child
        # would otherwise be interrupted while still importing, before it can ignore SIGINT,
        # and print a traceback); this process stops the child on exit
        self._proc = subprocess.Popen(self._args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      process_group=0)
        return self

    def wait(self) -> None:
        """Block until the child has compiled (or loaded) the fit kernels."""
        if self._proc is None or self._proc.returncode is not None:
            return
        start = time.perf_counter()
        self._proc.wait()
        waited = time.perf_counter() - start
        if waited > 1.0:
            log.info("waited %.0f s for the fit kernels compiling in the background", waited)
        if self._proc.returncode != 0:  # the stage then compiles them itself: slower, not wrong
            log.warning("background compile of the fit kernels failed (exit %d); compiling them "
                        "here", self._proc.returncode)

    def __exit__(self, *exc) -> None:
        if self._proc is not None and self._proc.returncode is None:
            self._proc.terminate()
            self._proc.wait()


def _main(argv: list[str]) -> int:
    """Child of :class:`BackgroundWarmUp`: warm up the fit kernels for the given parameters."""
    from pipeline.logs import configure_logging
    from stages.fit import FitParams

    configure_logging(quiet=argv[1] == "quiet")
    warm_up_fit(FitParams(**json.loads(argv[0])))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
