"""Where a fit's tasks run: the caller's Dask client, an existing scheduler, or a
LocalCluster relume starts and closes (issue 4 item 5, issue 17).

Dask is a wrapper here, not a rewrite: :func:`map_tasks` submits the same function
the in-process path calls, once per block of tiles (:mod:`pipeline.fitting`), with
what every task shares sent to the workers once (``scatter(broadcast=True)``) and each
task carrying only its block's bounds: workers open the training stack and read their
own chunks. At most a few tasks per worker thread are in flight, so memory stays
bounded, and a task lost with its worker is sent again. Workers must import the same
``relume`` (``stages`` package) as the client. When they run on this machine, the numba
kernels are compiled (or loaded from numba's cache) here first, by
:func:`pipeline.jit.warm_up_fit`, so the workers load them from the cache instead of
each compiling them for minutes.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import socket
import threading
import urllib.parse
from collections.abc import Callable, Iterator
from typing import Any

from pipeline.jit import warm_up_fit
from pipeline.logs import orderly_close
from stages.errors import RelumeError

log = logging.getLogger(__name__)

#: Tasks kept queued per worker thread, so memory stays bounded while no worker idles.
_IN_FLIGHT_PER_THREAD = 2

def _lost_with_worker_errors() -> tuple[type[BaseException], ...]:
    """What a future raises when its data died with a worker, so sending it again helps.

    Not :class:`distributed.KilledWorker`: the scheduler raises that after the task
    itself was running on ``allowed-failures`` workers that died, so it is suspect
    (memory?) and another try would kill more workers.
    """
    from distributed.client import FutureCancelledError
    from distributed.comm import CommClosedError

    return (FutureCancelledError, CommClosedError)


@contextlib.contextmanager
def cluster_client(client, scheduler: str | None, workers: int, threads_per_worker: int
                   ) -> Iterator[Any]:
    """The caller's client, a client of ``scheduler``, or a LocalCluster relume owns (closed
    on exit); its workers, present and future, run under the threading policy
    (:func:`thread_policy_plugin`)."""
    from distributed import Client

    if client is not None:
        client.register_plugin(thread_policy_plugin())
        yield client
        return
    if scheduler is not None:
        try:
            c = Client(scheduler, timeout="20s")
        except OSError as exc:
            raise RelumeError(f"scheduler {scheduler!r}: cannot connect ({exc})") from None
        with c:
            c.register_plugin(thread_policy_plugin())
            yield c
        return
    cluster = local_cluster(workers, threads_per_worker)
    try:
        with Client(cluster) as c:
            c.register_plugin(thread_policy_plugin())
            yield c
    finally:
        with orderly_close():
            cluster.close()


def thread_policy_plugin():
    """A Dask worker plugin whose setup applies :func:`stages.threads.apply_policy` in
    the worker process (BLAS on one thread: the worker's threads and numba spread the
    work), on every worker, including those that join later."""
    from distributed import WorkerPlugin

    class ThreadPolicy(WorkerPlugin):
        name = "relume-thread-policy"

        def setup(self, worker) -> None:
            from stages.threads import apply_policy

            apply_policy()

    return ThreadPolicy()


def local_cluster(workers: int = 2, threads_per_worker: int = 1):
    """A :class:`distributed.LocalCluster` of worker processes on 127.0.0.1, without dashboard.

    Its HTTP endpoint takes a free loopback port (port 8787 may be another cluster's),
    and numba in each worker uses ``threads_per_worker`` threads, so that workers do
    not oversubscribe the cores. The workers never see SIGINT (:func:`_sigint_held`):
    on Ctrl-C the caller closes them, instead of every worker printing a traceback.
    The worker processes' own Dask log output is limited to CRITICAL: what they would
    say while being closed (cancelled tasks, a lost heartbeat) is no news, a task's
    error reaches the caller through its future, and the nanny, which reports memory
    kills and restarts, logs in this process. Use it as a context manager (it closes
    the cluster).
    """
    from distributed import LocalCluster

    with _sigint_held():
        return LocalCluster(n_workers=workers, threads_per_worker=threads_per_worker,
                            processes=True, host="127.0.0.1", dashboard_address=None,
                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                            silence_logs=logging.CRITICAL,
                            env={"NUMBA_NUM_THREADS": str(threads_per_worker)})


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """Block SIGINT in this thread, and so in the threads and processes started inside the block.

    A blocked signal's mask is inherited by new threads and kept across fork and exec,
    so worker processes started here never receive the terminal's Ctrl-C. A Ctrl-C
    during the block stays pending and raises KeyboardInterrupt as soon as it ends.
    multiprocessing's resource tracker is started first: starting it unblocks SIGINT
    in the thread that starts it, which would then pass SIGINT on to the workers.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _workers_on_this_machine(client, scheduler: str | None) -> bool:
    """True when the fit's workers share this machine (and so numba's cache) with this process."""
    address = client.scheduler.address if client is not None else scheduler
    if address is None:
        return True
    host = urllib.parse.urlsplit(address if "://" in address else f"tcp://{address}").hostname
    return host in ("127.0.0.1", "localhost", "::1", socket.gethostname())


def uses_cluster(model, client, scheduler: str | None) -> bool:
    """True when a fit of ``model`` runs its tasks on Dask: a client or scheduler is given,
    or the model's tiles pay for a LocalCluster (``model.cluster_by_default``)."""
    return client is not None or scheduler is not None or model.cluster_by_default


def warm_workers(client, scheduler: str | None) -> None:
    """Compile (or load) the fit's numba kernels here when the workers share this
    machine's numba cache, so that they load them instead of compiling each."""
    if _workers_on_this_machine(client, scheduler):
        warm_up_fit()


def map_tasks(client, items: list, task: Callable, common: Any, args: Callable[[Any], tuple],
              done: Callable[[Any, Any], None], *, resubmits: int = 3) -> None:
    """Run ``task(common, *args(item))`` on Dask for every item and call ``done(item,
    result)`` in this process as each result arrives (e.g. write the tiles).

    ``common`` (what every task needs) is sent to the workers once, and again if every
    replica died with its workers; each task carries only its own arguments, so the
    scheduler can rerun a task whose worker died. At most a few tasks per worker thread
    are in flight. A task lost with its worker is sent again up to ``resubmits`` times;
    errors raised by the task itself are never retried.
    """
    from distributed import KilledWorker, as_completed

    lost_with_worker = _lost_with_worker_errors()
    common_future = client.scatter([common], broadcast=True, hash=False)[0]
    max_in_flight = _IN_FLIGHT_PER_THREAD * max(sum(client.nthreads().values()), 1)
    queue = list(range(len(items)))
    attempts = [0] * len(items)
    pending = as_completed()
    index_of: dict[str, int] = {}

    def submit(i: int) -> None:
        nonlocal common_future
        if common_future.status != "finished":  # every replica died with its workers
            common_future = client.scatter([common], broadcast=True, hash=False)[0]
        fut = client.submit(task, common_future, *args(items[i]), pure=False)
        index_of[fut.key] = i
        pending.add(fut)

    for i in queue[:max_in_flight]:
        submit(i)
    queue = queue[max_in_flight:]
    finished = 0
    for fut in pending:
        i = index_of.pop(fut.key)
        try:
            result = fut.result()
        except lost_with_worker as exc:
            attempts[i] += 1
            if attempts[i] > resubmits:
                raise RelumeError(f"task {i} ({_describe(items[i])}): failed {attempts[i]} times, "
                                  f"last: {type(exc).__name__}: {exc}") from exc
            log.warning("task %s: %s: %s; sending it again", _describe(items[i]),
                        type(exc).__name__, exc)
            submit(i)
            continue
        except KilledWorker as exc:
            raise RelumeError(
                f"task {_describe(items[i])}: it was running on every worker that died ({exc}); "
                f"out of memory? the {finished} finished tasks are kept, a rerun resumes from "
                "them") from exc
        finally:
            fut.release()
        done(items[i], result)
        finished += 1
        if queue:
            submit(queue.pop(0))


def _describe(item: Any) -> str:
    bounds = getattr(item, "bounds", None)
    return f"pixels {bounds}" if bounds is not None else repr(item)
