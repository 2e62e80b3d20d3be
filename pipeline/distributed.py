"""Tiled, checkpointed, resumable fits on Dask: the paper's kernels (issue 4 item 5; paper §5)
and the shared smooth transport model (:func:`fit_smooth_tiled`).

The city image is cut into tiles of pixels; each tile is one Dask task that calls
:func:`stages.fit.fit_tile` and its result is written to the field store
(:mod:`pipeline.fieldstore`) as soon as it arrives, so a killed fit resumes with
the tiles it has not finished. The lights' corner-major summed-area table, which
every tile needs, is sent to the workers once (``scatter(broadcast=True)``); each
task carries only its own tile's observations.

Dask is a wrapper here, not a rewrite: the same stage function runs per tile, and
the caller may own the cluster (``client=`` or ``scheduler=``); otherwise relume
starts a :class:`distributed.LocalCluster` on loopback and closes it afterwards.
Workers must import the same ``relume`` (``stages`` package) as the client. When
they run on this machine, the numba kernels are compiled (or loaded from numba's
cache) here first, by :func:`pipeline.jit.warm_up_fit`, so the workers load them
from the cache instead of each compiling them for minutes.

Spatial correction (§5.3) borrows layouts from the 8 neighbours of a pixel, one
pixel further per pass, so at a tile border it would see only one side. Each tile
is therefore fitted with a ``halo`` of extra pixels on every side, cropped away
before the tile is stored. A halo of ``params.correction_iterations`` pixels
reproduces the single-process :func:`stages.fit.fit_field` exactly (tested); the
default :data:`DEFAULT_HALO` costs less (a 32-pixel tile fits 36x36 instead of
40x40 pixels) and changes the layout of a few border pixels: on a 24x24 random
scene with 6-pixel tiles and 4 passes, 52 of 576 pixels, mean error 0.36027 against
0.36005 (halo 0: 219 pixels, 0.36085). With spatial correction off every pixel is
independent and the tiled field equals ``fit_field`` with any halo.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import threading
import urllib.parse
from collections.abc import Callable, Iterator
from typing import Any

import dask
import numpy as np
from tqdm import tqdm

from pipeline.digests import array_digest
from pipeline.errors import FieldFormatError
from pipeline.fieldstore import FieldStore, TileKey, load_field, new_meta
from pipeline.jit import warm_up_fit
from pipeline.logs import orderly_close
from stages.errors import InputError, RelumeError, check_array
from stages.field import KernelField, crop_field
from stages.fit.params import TILE_SIZE, FitParams
from stages.latlong import check_latlong_shape
from stages.sat import corner_major_sat
from stages.smooth.params import SmoothParams

log = logging.getLogger(__name__)

#: Halo (pixels) used when spatial correction is on and no halo is given.
DEFAULT_HALO = 2
#: Tasks kept queued per worker thread, so memory stays bounded while no worker idles.
_IN_FLIGHT_PER_THREAD = 2
#: Dask's default graph-size warning (10 MB); a tile's observations may exceed it on purpose.
_GRAPH_WARNING_FLOOR = 10_000_000


def _lost_with_worker_errors() -> tuple[type[BaseException], ...]:
    """What a future raises when its data died with a worker, so sending it again helps.

    Not :class:`distributed.KilledWorker`: the scheduler raises that after the task
    itself was running on ``allowed-failures`` workers that died, so it is suspect
    (memory?) and another try would kill more workers.
    """
    from distributed.client import FutureCancelledError
    from distributed.comm import CommClosedError

    return (FutureCancelledError, CommClosedError)


def _fit_tile_task(sat_cm: np.ndarray, observations: np.ndarray, mask: np.ndarray | None,
                   params: FitParams, init: KernelField | None, frame_weights: np.ndarray | None,
                   crop: tuple[int, int, int, int]) -> tuple[KernelField, np.ndarray]:
    """One Dask task: fit a (haloed) tile and crop it to the stored window.

    ``crop`` is the stored window inside the fitted one, ``(row0, row1, col0, col1)``.
    """
    from stages.fit import fit_tile

    fit = fit_tile(sat_cm, observations, mask, params, init=init, frame_weights=frame_weights)
    r0, r1, c0, c1 = crop
    if (r0, c0) == (0, 0) and (r1, c1) == (fit.field.height, fit.field.width):
        return fit.field, np.asarray(fit.error, dtype=np.float32)
    return crop_field(fit.field, r0, r1, c0, c1), np.asarray(fit.error[r0:r1, c0:c1], dtype=np.float32)


@contextlib.contextmanager
def _client(client, scheduler: str | None, workers: int, threads_per_worker: int) -> Iterator[Any]:
    """The caller's client, a client of ``scheduler``, or a LocalCluster relume owns."""
    from distributed import Client

    if client is not None:
        yield client
        return
    if scheduler is not None:
        try:
            c = Client(scheduler, timeout="20s")
        except OSError as exc:
            raise RelumeError(f"scheduler {scheduler!r}: cannot connect ({exc})") from None
        with c:
            yield c
        return
    cluster = local_cluster(workers, threads_per_worker)
    try:
        with Client(cluster) as c:
            yield c
    finally:
        with orderly_close():
            cluster.close()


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


def _check_inputs(lights, images, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    lights = check_array("lights", lights, ndim=4, last=3, finite=True)
    check_latlong_shape("lights", lights.shape)
    images = check_array("images", images, ndim=4, last=3, finite=True)
    if images.shape[0] != lights.shape[0]:
        raise InputError(f"images: {images.shape[0]} frames, lights: {lights.shape[0]}; "
                         "expected one image per light")
    if mask is not None:
        mask = check_array("mask", mask, ndim=2)
        if mask.shape != images.shape[1:3] or mask.dtype != bool:
            raise InputError(f"mask: expected {images.shape[1:3]} bool, got {mask.shape} {mask.dtype}")
    return lights, images, mask


def _window(bounds: tuple[int, int, int, int], halo: int, height: int, width: int):
    """Fitted window (bounds grown by the halo, clipped) and the stored window inside it."""
    r0, r1, c0, c1 = bounds
    f0, f1 = max(r0 - halo, 0), min(r1 + halo, height)
    g0, g1 = max(c0 - halo, 0), min(c1 + halo, width)
    return (f0, f1, g0, g1), (r0 - f0, r1 - f0, c0 - g0, c1 - g0)


def _load_init(init_store: str | os.PathLike, height: int, width: int, map_height: int) -> KernelField:
    init, _ = load_field(init_store)
    if (init.height, init.width, init.map_height) != (height, width, map_height):
        raise FieldFormatError(
            f"{init_store}: field of {init.height}x{init.width} pixels over a {init.map_width}x"
            f"{init.map_height} map; this fit needs {height}x{width} over {2 * map_height}x{map_height}")
    return init


def fit_tiled(lights: np.ndarray, images: np.ndarray, params: FitParams,
              store_path: str | os.PathLike, *,
              mask: np.ndarray | None = None, tile: tuple[int, int] = (TILE_SIZE, TILE_SIZE),
              halo: int | None = None, client=None, scheduler: str | None = None,
              workers: int = 2, threads_per_worker: int = 1,
              init_store: str | os.PathLike | None = None, progress: bool = True,
              weights_dtype: str = "float32", provenance: dict[str, Any] | None = None,
              input_hashes: dict[str, str] | None = None, resubmits: int = 3) -> KernelField:
    """Fit a reflectance field tile by tile on Dask, checkpointing every tile (paper §5).

    Parameters
    ----------
    lights : (N, h, 2h, 3) float32, finite
        Training illuminations, lat-long (docs/CONVENTIONS.md convention), linear radiance.
    images : (N, H, W, 3) float32, finite
        The city photographed under each light.
    params : stages.fit.FitParams
    store_path : path of the field store; created, or resumed when it holds tiles of
        this same fit (same inputs, parameters and tiling; else FieldFormatError).
    mask : (H, W) bool, optional
        True = fit this pixel; False pixels get no kernels.
    tile : (tile_height, tile_width)
        Pixels per tile (the unit of work and of checkpointing).
    halo : int, optional
        Pixels fitted around each tile and cropped away, so that spatial correction
        sees across tile borders (``params.correction_iterations`` makes the result
        equal the single-process fit); default :data:`DEFAULT_HALO` when
        ``params.spatial_correction`` is on, else 0.
    client : distributed.Client, optional
        Use this client (the caller owns it and its cluster).
    scheduler : str, optional
        Address of an existing scheduler (``tcp://host:8786``) when no client is given.
    workers, threads_per_worker : int
        Size of the LocalCluster relume starts when neither is given (processes,
        on 127.0.0.1, no dashboard); closed on return.
    init_store : path, optional
        A previous field of the same image and map size: each tile starts from its
        kernels (progressive refinement).
    progress : bool
        Show a tqdm bar over tiles.
    weights_dtype : "float32" or "float16"
        Storage of the weights on disk.
    provenance : dict, optional
        Facts recorded in the store's header (e.g. the input folders).
    input_hashes : dict, optional
        Digests that identify the lights, images and mask (e.g. the catalog's
        content hashes); a resumed fit must present the same. Default: SHA-256 of
        the arrays (about 0.7 GB/s here).
    resubmits : int
        Times a tile is sent again after it was lost with its worker (beyond Dask's
        own ``allowed-failures`` rescheduling); errors raised by the fit itself are
        never retried.

    Returns
    -------
    KernelField of ``(H, W)`` pixels, assembled from the store. Per-pixel errors:
    ``FieldStore.open(store_path).assemble_error()``.
    """
    if client is not None and scheduler is not None:
        raise InputError(f"client and scheduler={scheduler!r}: give one of them, not both")
    lights, images, mask = _check_inputs(lights, images, mask)
    n, height, width = images.shape[:3]
    map_height = lights.shape[1]
    if halo is None:
        halo = DEFAULT_HALO if getattr(params, "spatial_correction", False) else 0
    th, tw = (int(tile[0]), int(tile[1]))
    if input_hashes is None:
        hashes = {"lights": array_digest(lights), "images": array_digest(images),
                  "mask": array_digest(mask)}
    else:
        hashes = dict(input_hashes)
    if init_store is not None:
        hashes["init"] = FieldStore.open(init_store).meta.fingerprint()
    meta = new_meta(height, width, map_height, 2 * map_height, tile=(th, tw), halo=int(halo),
                    weights_dtype=weights_dtype, fit_params=params, input_hashes=hashes,
                    provenance=dict(provenance or {}, frames=n))
    store = FieldStore.create(store_path, meta, exist_ok=True)
    todo = store.missing_tiles()
    n_tiles = len(store.keys())
    log.info("%s: %d of %d tiles to fit (%dx%d px each, halo %d)", store.path, len(todo), n_tiles,
             th, tw, halo)
    if todo:
        init = _load_init(init_store, height, width, map_height) if init_store is not None else None
        if _workers_on_this_machine(client, scheduler):  # compile here once, not in every worker
            warm_up_fit(params)
        _run_tiles(store, todo, lights, images, mask, params, init, halo,
                   client=client, scheduler=scheduler, workers=workers,
                   threads_per_worker=threads_per_worker, progress=progress, resubmits=resubmits)
    return store.assemble()


def _smooth_tile_task(shared, observations: np.ndarray, mask: np.ndarray | None):
    """One tile of the smooth model (:func:`stages.smooth.fit_pixels`): coefficients,
    training error and sharp pixels."""
    from stages.smooth import fit_pixels

    return fit_pixels(shared, observations, mask)


def fit_smooth_tiled(lights: np.ndarray, images: np.ndarray, params: SmoothParams,
                     store_path: str | os.PathLike, *, mask: np.ndarray | None = None,
                     groups: np.ndarray | None = None, tile: tuple[int, int] = (TILE_SIZE, TILE_SIZE),
                     client=None, scheduler: str | None = None, workers: int = 2,
                     threads_per_worker: int = 1, progress: bool = True,
                     provenance: dict[str, Any] | None = None,
                     input_hashes: dict[str, str] | None = None, resubmits: int = 3):
    """Fit the shared smooth transport model (:mod:`stages.smooth`) into a field store.

    The shared part (cell integrals of the lights, the (3, N, N) Grams of the images,
    lambda by cross-validation, the basis) is computed once in this process, where
    numpy's BLAS uses every core, and written first (``basis.npz``); then each tile's
    coefficients (one matrix product) are computed and checkpointed tile by tile, so
    an interrupted fit resumes with the missing tiles. The tiles run on Dask when a
    ``client`` or ``scheduler`` is given, else in this process: a few milliseconds of
    work per tile would not pay for starting a LocalCluster.

    Parameters
    ----------
    lights : (N, h, 2h, 3) float32, finite, lat-long training illuminations.
    images : (N, H, W, 3) float32, finite, the city under each light.
    params : stages.smooth.SmoothParams
    store_path : path of the field store (created, or resumed when it holds this fit).
    mask : (H, W) bool, optional; True = fit this pixel (others get zero coefficients).
    groups : (N,) int, optional; time blocks (e.g. day index) for the cross-validation
        of lambda; None: ``params.cv_blocks`` contiguous blocks.
    tile, client, scheduler, workers, threads_per_worker, progress, provenance,
    input_hashes, resubmits : as :func:`fit_tiled`.

    Returns
    -------
    stages.smooth.SmoothField, assembled from the store.
    """
    from stages.smooth import fit_shared

    if client is not None and scheduler is not None:
        raise InputError(f"client and scheduler={scheduler!r}: give one of them, not both")
    lights, images, mask = _check_inputs(lights, images, mask)
    n, height, width = images.shape[:3]
    map_height = lights.shape[1]
    hashes = dict(input_hashes) if input_hashes is not None else {
        "lights": array_digest(lights), "images": array_digest(images), "mask": array_digest(mask)}
    if groups is not None:
        hashes["groups"] = array_digest(np.asarray(groups, dtype=np.int64))
    th, tw = (int(tile[0]), int(tile[1]))
    meta = new_meta(height, width, map_height, 2 * map_height, tile=(th, tw), fit_params=params,
                    input_hashes=hashes, provenance=dict(provenance or {}, frames=n), model="smooth")
    store = FieldStore.create(store_path, meta, exist_ok=True)
    if store.has_basis():
        shared = fit_shared(lights, images, params, groups=groups, basis=store.read_basis())
        log.info("%s: shared basis found, resuming the tiles", store.path)
    else:
        shared = fit_shared(lights, images, params, mask=mask, groups=groups)
        basis = shared.basis
        store.write_basis(basis)
        log.info("smooth fit: lambda %.3g chosen by cross-validation (%s), rank %d", basis.lam,
                 ", ".join(f"{k}: {v:.4f}" for k, v in basis.cv_curve.items()), basis.basis.shape[1])
        if basis.cv_curve and basis.lam in (min(basis.cv_curve), max(basis.cv_curve)):
            log.warning("smooth fit: the cross-validated lambda %.3g is at the edge of the grid %s; "
                        "widen fit.smooth.lambdas", basis.lam, sorted(basis.cv_curve))
    todo = store.missing_tiles()

    def task_args(key):
        r0, r1, c0, c1 = store.bounds(key)
        return (np.ascontiguousarray(images[:, r0:r1, c0:c1]),
                None if mask is None else np.ascontiguousarray(mask[r0:r1, c0:c1]))

    def handle(key, result):
        store.write_smooth_tile(key, *result)

    if todo and (client is not None or scheduler is not None):
        _map_tiles(store, todo, _smooth_tile_task, shared, task_args, handle,
                   payload=th * tw * n * 3 * images.itemsize, client=client, scheduler=scheduler,
                   workers=workers, threads_per_worker=threads_per_worker, progress=progress,
                   resubmits=resubmits, desc="smooth tiles")
    else:
        for key in tqdm(todo, desc="smooth tiles", unit="tile", disable=not progress or not todo,
                        dynamic_ncols=True):
            handle(key, _smooth_tile_task(shared, *task_args(key)))
    return store.assemble()


def _run_tiles(store: FieldStore, todo: list[TileKey], lights, images, mask, params: FitParams, init,
               halo, *,
               client, scheduler, workers, threads_per_worker, progress, resubmits) -> None:
    from stages.fit import frame_weights

    height, width = store.meta.height, store.meta.width
    # the whole training set's weights, exactly as the single-process fit_field computes them
    fweights = frame_weights(lights, params.frame_weighting)
    windows = {k: _window(store.bounds(k), halo, height, width) for k in todo}

    def task_args(key):
        (f0, f1, g0, g1), crop = windows[key]
        obs = np.ascontiguousarray(images[:, f0:f1, g0:g1])
        tmask = None if mask is None else np.ascontiguousarray(mask[f0:f1, g0:g1])
        tinit = None if init is None else crop_field(init, f0, f1, g0, g1)
        return obs, tmask, params, tinit, fweights, crop

    biggest = max((w[0][1] - w[0][0]) * (w[0][3] - w[0][2]) for w in windows.values())
    payload = biggest * images.shape[0] * images.shape[3] * images.itemsize
    _map_tiles(store, todo, _fit_tile_task, corner_major_sat(lights), task_args,
               lambda key, result: store.write_tile(key, *result), payload=payload,
               client=client, scheduler=scheduler, workers=workers,
               threads_per_worker=threads_per_worker, progress=progress, resubmits=resubmits,
               desc="fit tiles")


def _map_tiles(store: FieldStore, todo: list[TileKey], task: Callable, shared: Any,
               task_args: Callable[[TileKey], tuple], handle: Callable[[TileKey, Any], Any], *,
               payload: int, client, scheduler, workers, threads_per_worker, progress, resubmits,
               desc: str) -> None:
    """Run ``task(shared, *task_args(key))`` on Dask for every tile key in ``todo`` and call
    ``handle(key, result)`` in this process as each result arrives (e.g. write the tile).

    ``shared`` (what every tile needs) is sent to the workers once and again if every
    replica died with its workers; each task carries only its own tile's arrays, so the
    scheduler can rerun a task whose worker died. At most a few tasks per worker thread
    are in flight, so memory stays bounded. ``payload``: bytes of the largest task.
    """
    from distributed import KilledWorker, as_completed

    lost_with_worker = _lost_with_worker_errors()
    # the observations travel inside the task on purpose: the scheduler can then rerun a
    # task whose worker died, which scattered data lost with that worker would not allow
    threshold = max(_GRAPH_WARNING_FLOOR, 2 * payload)
    with _client(client, scheduler, workers, threads_per_worker) as c, \
            dask.config.set({"distributed.admin.large-graph-warning-threshold": threshold}), \
            tqdm(total=len(store.keys()), initial=len(store.keys()) - len(todo), desc=desc,
                 unit="tile", disable=not progress, dynamic_ncols=True) as bar:
        shared_future = c.scatter(shared, broadcast=True, hash=False)
        max_in_flight = _IN_FLIGHT_PER_THREAD * max(sum(c.nthreads().values()), 1)
        queue = list(todo)
        attempts = {k: 0 for k in todo}
        pending = as_completed()
        keys_of = {}

        def submit(key):
            nonlocal shared_future
            if shared_future.status != "finished":  # every replica died with its workers
                shared_future = c.scatter(shared, broadcast=True, hash=False)
            fut = c.submit(task, shared_future, *task_args(key), pure=False)
            keys_of[fut.key] = key
            pending.add(fut)

        for key in queue[:max_in_flight]:
            submit(key)
        queue = queue[max_in_flight:]
        for fut in pending:
            key = keys_of.pop(fut.key)
            try:
                result = fut.result()
            except lost_with_worker as exc:
                attempts[key] += 1
                if attempts[key] > resubmits:
                    raise RelumeError(f"tile {key}: failed {attempts[key]} times, last: "
                                      f"{type(exc).__name__}: {exc}") from exc
                log.warning("tile %s: %s: %s; sending it again", key, type(exc).__name__, exc)
                submit(key)
                continue
            except KilledWorker as exc:
                raise RelumeError(
                    f"tile {key}: its task was running on every worker that died ({exc}); out of "
                    f"memory? {len(store.done_tiles())} finished tiles are kept in {store.path}, "
                    "a rerun resumes from them") from exc
            finally:
                fut.release()
            handle(key, result)
            bar.update(1)
            if queue:
                submit(queue.pop(0))
