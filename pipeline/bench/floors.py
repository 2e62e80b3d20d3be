"""This machine's floors, measured in the benchmark's own run (issue 22, item 4).

A speed figure means little on a shared machine unless it stands beside the best this
machine does for the same work at the same moment:

- :func:`read_s`: one read pass over arrays (numba, every thread): the floor of a
  renderer that streams a field once per frame;
- :func:`gemm_s`: the float32 products of a batched render's shape, ``(F, r) x (r, P)``
  per channel into a preallocated output;
- :func:`fit_floor_s`: what any fit of the images must do at least: read the training
  images once, their float32 image Grams (``(N, P) x (P, N)`` per channel) and the
  projection of the images onto r components (``(r, N) x (N, P)`` per channel).

Each is a median of ``repeats`` runs after one warm-up; the products are timed with
BLAS on every core (one big product alone) and on one thread, and the faster counts (on
a loaded machine a multithreaded BLAS can lose several times). :func:`side_by_side`
alternates a figure with its floor, so that both see the same load.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numba
import numpy as np

from stages.threads import blas_on_all_cores, blas_single


def median_s(fn: Callable[[], object], repeats: int) -> float:
    """Median wall seconds of ``repeats`` calls of ``fn`` (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


@numba.njit(cache=True, parallel=True)
def _touch(first, second, parts):
    """Stream every 8-byte word of ``first`` and ``second`` once, in one parallel launch
    (the sum keeps the reads from being optimised away)."""
    total = np.uint64(0)
    n1, n2 = first.shape[0], second.shape[0]
    for part in numba.prange(parts):
        acc = np.uint64(0)
        for i in range(part * n1 // parts, (part + 1) * n1 // parts):
            acc += first[i]
        for i in range(part * n2 // parts, (part + 1) * n2 // parts):
            acc += second[i]
        total += acc
    return total


def words(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The arrays' bytes as two uint64 word streams for :func:`read_pass`: the largest
    array itself (a view; its last < 8 bytes left out) and a copy of the others' bytes
    (zero-padded to whole words), so that one read is one parallel launch (on a busy
    machine each launch costs milliseconds)."""
    raws = [np.ascontiguousarray(a).reshape(-1).view(np.uint8) for a in arrays]
    big = max(range(len(raws)), key=lambda i: raws[i].size)
    first = raws[big][:raws[big].size // 8 * 8].view(np.uint64)
    rest = np.concatenate([np.zeros(0, np.uint8)] + [r for i, r in enumerate(raws) if i != big])
    second = np.zeros(-(-rest.size // 8) * 8, np.uint8)
    second[:rest.size] = rest
    return first, second.view(np.uint64)


def read_pass(streams: tuple[np.ndarray, np.ndarray]) -> None:
    """Read every word of :func:`words` once, on every numba thread."""
    _touch(streams[0], streams[1], 64)


def read_s(arrays: list[np.ndarray], repeats: int) -> tuple[float, int]:
    """(median seconds of one read pass over ``arrays`` on every numba thread, bytes read)."""
    streams = words(arrays)
    return median_s(lambda: read_pass(streams), repeats), int(streams[0].nbytes + streams[1].nbytes)


def best_blas(fn: Callable[[], object], repeats: int) -> tuple[Callable[[], None], float]:
    """``fn`` under the faster BLAS setting (every core, or one thread: :func:`median_s`
    of each), as a callable, and that setting's median seconds."""
    with blas_on_all_cores():
        spread = median_s(fn, repeats)
    with blas_single():
        single = median_s(fn, repeats)
    scope = blas_on_all_cores if spread < single else blas_single

    def run() -> None:
        with scope():
            fn()

    return run, min(spread, single)


def best_blas_s(fn: Callable[[], object], repeats: int) -> float:
    """:func:`median_s` of ``fn`` with BLAS on every core and on one thread: the faster."""
    return best_blas(fn, repeats)[1]


def side_by_side(fn: Callable[[], object], floor: Callable[[], object], repeats: int
                 ) -> tuple[float, float, float]:
    """(median s of ``fn``, median s of ``floor``, median of their per-pair ratios), the two
    alternated ``repeats`` times after a warm-up of each, so that on a shared machine each
    figure stands beside a floor measured under the same load."""
    fn()
    floor()
    walls, lows, ratios = [], [], []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t)
        t = time.perf_counter()
        floor()
        lows.append(time.perf_counter() - t)
        ratios.append(walls[-1] / lows[-1])
    return statistics.median(walls), statistics.median(lows), statistics.median(ratios)


def gemm_products(frames: int, rank: int, n_pix: int, seed: int = 0) -> Callable[[], None]:
    """A callable that runs 3 float32 products ``(frames, rank) x (rank, n_pix)`` (one per
    channel) into a preallocated output: the floor of a batched render of that shape."""
    rng = np.random.default_rng(seed)
    v = rng.random((3, frames, rank), dtype=np.float32)
    c = rng.random((3, n_pix, rank), dtype=np.float32)
    out = np.empty((3, frames, n_pix), np.float32)

    def products() -> None:
        for ch in range(3):
            np.matmul(v[ch], c[ch].T, out=out[ch])

    return products


def fit_floor_s(images: np.ndarray, rank: int, repeats: int) -> dict[str, float]:
    """Floors of a fit of ``images`` (N, H, W, 3) onto ``rank`` components, in seconds:
    ``read`` (one pass over the images), ``grams`` (the float32 image Grams, one
    ``(N, P) x (P, N)`` product per channel), ``projection`` (``(rank, N) x (N, P)``
    per channel) and their ``total`` (:func:`best_blas_s`)."""
    n = images.shape[0]
    flat = np.ascontiguousarray(images, dtype=np.float32).reshape(n, -1, 3)
    channels = [np.ascontiguousarray(flat[:, :, c]) for c in range(3)]   # (N, P) each
    n_pix = flat.shape[1]
    left = np.random.default_rng(0).random((rank, n), dtype=np.float32)
    gram = np.empty((n, n), np.float32)
    proj = np.empty((rank, n_pix), np.float32)
    out = {"read": read_s([images], repeats)[0]}

    def grams():
        for ch in channels:
            np.matmul(ch, ch.T, out=gram)

    def projection():
        for ch in channels:
            np.matmul(left, ch, out=proj)

    out["grams"] = best_blas_s(grams, repeats)
    out["projection"] = best_blas_s(projection, repeats)
    out["total"] = out["read"] + out["grams"] + out["projection"]
    return out
