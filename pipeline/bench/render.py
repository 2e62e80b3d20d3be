"""``relume bench render``: relighting speed (single frame, batched sliding bars) with its error.

A random K-kernel field (even-split kd-tree layouts over the lat-long map, one of 64
layouts per 8 x 8 pixel tile, random non-negative RGB weights) at 1024 x 768 over
512 x 256 maps (``--quick``: 256 x 192 over 128 x 64). Rows: ``field read`` (one pass
over the field's arrays: the memory floor of any renderer), ``render plan`` (the
field's render layout, :func:`stages.relight.prepare_render`, built once per field and
passed as ``plan=`` to the rows below), ``single`` (one procedural sky per call, SAT
included; once more without ``plan=``, building it per call), ``batched`` (the
paper's 64-position sliding bar through ``render_batch``), each also into a reused
output (``out=``: no page faults of a fresh image per call, as an interactive viewer
or a streaming exporter runs).
Times are medians of ``--repeats`` runs after a warm-up (numba's cached compile);
error is relative to a float64 per-pixel reference (rectangle sums
straight from the map) on a random subset of pixels: max |err| / max |ref| per frame.
``cpu ms`` is the process's CPU time over all threads (on a shared, loaded machine
the wall time also holds waits for the cores).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import numba
import numpy as np

from pipeline.bench import description
from stages.field import KernelField
from stages.lights import paper_bar_sweep
from stages.relight import prepare_render, render, render_batch
from stages.synthetic.sky import sky_sequence

FULL = (768, 1024, 256)
QUICK = (192, 256, 64)
N_LAYOUTS = 64
TILE = 8
N_CHECK_PIXELS = 300
BOSTON = (42.36, -71.06)
NOON_UTC = 1717257600.0  # 2024-06-01 16:00 UTC


def _kd_layout(h: int, w: int, kernels: int, rng: np.random.Generator) -> np.ndarray:
    """One even-split kd-tree partition of the map into ``kernels`` rectangles (K, 4)."""
    rects = [(0, h, 0, w)]
    while len(rects) < kernels:
        areas = np.array([(r1 - r0) * (c1 - c0) for r0, r1, c0, c1 in rects], dtype=float)
        splittable = areas > 1
        i = rng.choice(len(rects), p=splittable * areas / (splittable * areas).sum())
        r0, r1, c0, c1 = rects.pop(i)
        if (c1 - c0 > 1 and rng.uniform() < 0.5) or r1 - r0 == 1:
            mid = (c0 + c1) // 2
            rects += [(r0, r1, c0, mid), (r0, r1, mid, c1)]
        else:
            mid = (r0 + r1) // 2
            rects += [(r0, mid, c0, c1), (mid, r1, c0, c1)]
    return np.array(rects, dtype=np.int32)


def random_field(height: int, width: int, map_height: int, kernels: int, seed: int) -> KernelField:
    """A random field with ``kernels`` kernels per pixel, spatially coherent layouts."""
    rng = np.random.default_rng(seed)
    h, w = map_height, 2 * map_height
    layouts = np.stack([_kd_layout(h, w, kernels, rng) for _ in range(N_LAYOUTS)])
    tiles = rng.integers(0, N_LAYOUTS, (-(-height // TILE), -(-width // TILE)))
    which = np.repeat(np.repeat(tiles, TILE, 0), TILE, 1)[:height, :width].ravel()
    rects = layouts[which].reshape(-1, 4)
    weights = rng.uniform(0.0, 1.0 / kernels, (len(rects), 3)).astype(np.float32)
    offsets = np.arange(height * width + 1, dtype=np.int64) * kernels
    return KernelField(height, width, h, w, offsets, rects, weights)


@numba.njit(cache=True, parallel=True)
def _touch(words64, words32, parts):
    """Stream every byte of the field's kernels once (the renderer's memory floor)."""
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


def _field_words(field: KernelField) -> tuple[np.ndarray, np.ndarray, int]:
    return field.rects.view(np.uint64).ravel(), field.weights.view(np.uint32).ravel(), 64


def _reference(field: KernelField, light: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """float64 relit values of the given flat pixels, straight from the map (no SAT)."""
    light = light.astype(np.float64)
    out = np.zeros((len(pixels), 3))
    for i, p in enumerate(pixels):
        for k in range(field.offsets[p], field.offsets[p + 1]):
            r0, r1, c0, c1 = field.rects[k]
            out[i] += field.weights[k] * light[r0:r1, c0:c1].sum(axis=(0, 1))
    return out


def _rel_error(images: np.ndarray, field: KernelField, lights: np.ndarray, pixels: np.ndarray) -> float:
    worst = 0.0
    for f in range(len(lights)):
        ref = _reference(field, lights[f], pixels)
        got = images[f].reshape(-1, 3)[pixels].astype(np.float64)
        worst = max(worst, float(np.abs(got - ref).max() / max(np.abs(ref).max(), 1e-300)))
    return worst


def _median_s(fn, repeats: int) -> tuple[float, float]:
    """Median wall and CPU (all threads) seconds of ``repeats`` calls."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def run(size: tuple[int, int, int], repeats: int, frames: int, batch: int, kernels: int,
        seed: int) -> list[str]:
    height, width, map_height = size
    t = time.perf_counter()
    field = random_field(height, width, map_height, kernels, seed)
    build_s = time.perf_counter() - t
    sky = sky_sequence([NOON_UTC], *BOSTON, map_height, seed=seed, cover=0.3).maps[0]
    bars = paper_bar_sweep(map_height, positions=frames)
    rng = np.random.default_rng(seed)
    pixels = rng.choice(height * width, min(N_CHECK_PIXELS, height * width), replace=False)
    n_pix = height * width

    t = time.perf_counter()
    plan = prepare_render(field)
    render_batch(field, bars[:2], batch=batch, plan=plan)
    single = render(field, sky, plan=plan)
    _touch(*_field_words(field))
    warm_s = time.perf_counter() - t
    read_s, read_cpu = _median_s(lambda: _touch(*_field_words(field)), repeats)
    plan_s, plan_cpu = _median_s(lambda: prepare_render(field), repeats)
    image = np.empty((height, width, 3), dtype=np.float32)
    images = np.empty((frames, height, width, 3), dtype=np.float32)
    timed = {
        "single frame (sky, SAT incl.)": (1, lambda: render(field, sky, plan=plan)),
        "single frame, out= reused": (1, lambda: render(field, sky, out=image, plan=plan)),
        "single frame, out=, no plan=": (1, lambda: render(field, sky, out=image)),
        f"batched {frames} bars (batch {batch})": (
            frames, lambda: render_batch(field, bars, batch=batch, plan=plan)),
        f"batched {frames} bars, out= reused": (
            frames, lambda: render_batch(field, bars, batch=batch, out=images, plan=plan)),
    }
    results = {name: (n, *_median_s(fn, repeats)) for name, (n, fn) in timed.items()}
    err_single = _rel_error(single[None], field, sky[None], pixels)
    relit = render_batch(field, bars, batch=batch, plan=plan)
    check = np.linspace(0, frames - 1, min(frames, 4)).astype(int)
    err_batch = _rel_error(relit[check], field, bars[check], pixels[:100])
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20

    head = (f"{'setting':<34}{'ms/call':>10}{'cpu ms':>10}{'ms/frame':>10}{'frames/s':>10}"
            f"{'rel.err':>11}")

    def row(name, wall, cpu, n, err):
        err_text = "-" if err is None else f"{err:.1e}"
        return (f"{name:<34}{wall * 1e3:>10.1f}{cpu * 1e3:>10.1f}{wall / n * 1e3:>10.1f}"
                f"{n / wall:>10.1f}{err_text:>11}")

    lines = [
        f"relume bench render: field {width}x{height} over {2 * map_height}x{map_height} maps, "
        f"K={kernels} ({field.n_kernels:,} kernels, {field.nbytes() / n_pix:.1f} bytes/pixel, "
        f"{field.nbytes() / 2 ** 20:.0f} MiB), {numba.get_num_threads()} threads, median of {repeats}, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
        head,
        row("field read (floor)", read_s, read_cpu, 1, None),
        row("render plan (once per field)", plan_s, plan_cpu, 1, None),
        *(row(name, wall, cpu, n, err_single if n == 1 else err_batch)
          for name, (n, wall, cpu) in results.items()),
        f"targets (full size): single <= 65 ms, batched >= 30 frames/s; "
        f"field build {build_s:.1f} s, first calls (compile/cache load) {warm_s:.1f} s, "
        f"peak memory {peak_gb:.2f} GiB",
    ]
    return lines


def _handler(args: argparse.Namespace) -> int:
    base = QUICK if args.quick else FULL
    size = tuple(given or default for given, default in
                 zip((args.height, args.width, args.map_height), base))
    for line in run(size, args.repeats, args.frames, args.batch, args.kernels, args.seed):
        print(line)
    return 0


def register(subparsers) -> None:
    """Add ``relume bench render [--quick] [--repeats N] [--frames F] [--batch B]``."""
    parser = subparsers.add_parser(
        "render", help="relighting speed: single frame and batched sliding bars, with error",
        description=description(__doc__))
    parser.add_argument("--quick", action="store_true", help="256x192 field over 128x64 maps")
    parser.add_argument("--height", type=int, help="field height in pixels (default 768)")
    parser.add_argument("--width", type=int, help="field width in pixels (default 1024)")
    parser.add_argument("--map-height", type=int, help="lat-long map height (default 256)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per setting (median)")
    parser.add_argument("--frames", type=int, default=64, help="sliding-bar positions")
    parser.add_argument("--batch", type=int, default=16, help="frames per pass over the field")
    parser.add_argument("--kernels", type=int, default=25, help="kernels per pixel")
    parser.add_argument("--seed", type=int, default=0)
    parser.set_defaults(func=_handler)
