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
a loaded machine a multithreaded BLAS can lose several times).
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
def _touch(words64, words32, parts):
    """Stream every word once (the sum keeps the reads from being optimised away)."""
    total = np.uint64(0)
    n64, n32 = words64.shape[0], words32.shape[0]
    for part in numba.prange(parts):
        acc = np.uint64(0)
        for i in range(part * n64 // parts, (part + 1) * n64 // parts):
            acc += words64[i]
        for i in range(part * n32 // parts, (part + 1) * n32 // parts):
            acc += np.uint64(words32[i])
        total += acc
    return total


def words(arrays: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each array's bytes as uint64 words and the uint32 words of its tail (a last 2
    bytes are left out: at most 2 of every array's bytes), for :func:`read_pass`."""
    out = []
    for arr in arrays:
        raw = np.ascontiguousarray(arr).reshape(-1).view(np.uint8)
        n8 = raw.size // 8 * 8
        out.append((raw[:n8].view(np.uint64), raw[n8:n8 + (raw.size - n8) // 4 * 4].view(np.uint32)))
    return out


def read_pass(streams: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Read every word of :func:`words` once, on every numba thread."""
    for w64, w32 in streams:
        _touch(w64, w32, 64)


def read_s(arrays: list[np.ndarray], repeats: int) -> tuple[float, int]:
    """(median seconds of one read pass over ``arrays`` on every numba thread, bytes read)."""
    streams = words(arrays)
    return (median_s(lambda: read_pass(streams), repeats),
            int(sum(a.nbytes + b.nbytes for a, b in streams)))


def best_blas_s(fn: Callable[[], object], repeats: int) -> float:
    """:func:`median_s` of ``fn`` with BLAS on every core and on one thread: the faster."""
    with blas_on_all_cores():
        spread = median_s(fn, repeats)
    with blas_single():
        return min(spread, median_s(fn, repeats))


def gemm_s(frames: int, rank: int, n_pix: int, repeats: int, seed: int = 0) -> float:
    """Median seconds of 3 float32 products ``(frames, rank) x (rank, n_pix)`` (one per
    channel) into a preallocated output (:func:`best_blas_s`)."""
    rng = np.random.default_rng(seed)
    v = rng.random((3, frames, rank), dtype=np.float32)
    c = rng.random((3, n_pix, rank), dtype=np.float32)
    out = np.empty((3, frames, n_pix), np.float32)

    def products():
        for ch in range(3):
            np.matmul(v[ch], c[ch].T, out=out[ch])

    return best_blas_s(products, repeats)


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
