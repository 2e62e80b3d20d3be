"""``relume bench render``: relighting speed (single frame, batched sliding bars) with its error,
each figure beside this machine's floor measured in the same run.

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
the wall time also holds waits for the cores). ``x floor`` is the wall time over the
floor's (:mod:`pipeline.bench.floors`).

The smooth model's table (``--model smooth``) relights a random smooth field of the
default settings' shape (64 x 16 cells, r = 50, 15% sharp pixels) from its stored
float16 coefficients: ``stored field read`` (one read pass over its stored arrays:
the floor of a single frame), ``float32 GEMM`` (the products of a batch's shape,
the faster of BLAS on every core and on one thread: the floor of a batch), a sky's projection, a single frame and a
batch of sliding bars, with the error against a float64 reference.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import numba
import numpy as np

from pipeline.bench import description, floors
from stages.field import KernelField
from stages.lights import paper_bar_sweep
from stages import threads
from stages.latlong import solid_angles
from stages.relight import prepare_render, render, render_batch
from stages.smooth import (SharpPixels, SmoothField, SmoothParams, cell_grid, project_lights, render_smooth,
                           render_smooth_batch)
from stages.smooth._half import to_half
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


HEAD = (f"{'setting':<40}{'ms/call':>10}{'cpu ms':>10}{'ms/frame':>10}{'frames/s':>10}"
        f"{'x floor':>9}{'rel.err':>11}")


def _row(name: str, wall: float, cpu: float, n: int, ratio: float | None, err: float | None) -> str:
    """One line of a table under :data:`HEAD`."""
    err_text = "-" if err is None else f"{err:.1e}"
    ratio_text = "-" if ratio is None else f"{ratio:.2f}"
    cpu_text = "-" if cpu is None else f"{cpu * 1e3:.1f}"
    return (f"{name:<40}{wall * 1e3:>10.1f}{cpu_text:>10}{wall / n * 1e3:>10.1f}"
            f"{n / wall:>10.1f}{ratio_text:>9}{err_text:>11}")


def random_smooth_field(height: int, width: int, map_height: int, seed: int) -> SmoothField:
    """A random smooth field of the default settings' shape (64 x 16 cells, r = 50, 15% of
    the pixels refined in 3 x 3 texel windows): random basis, float16 coefficients in
    [-1, 1] (mostly positive values), per-pixel scales."""
    params = SmoothParams()
    rng = np.random.default_rng(seed)
    grid = cell_grid(map_height, params)
    n_pix, rank, w = height * width, params.rank, params.sharp_window
    basis = rng.normal(0.0, 1.0, (grid.n_cells, rank)).astype(np.float32)
    coeffs = rng.uniform(-1.0, 1.0, (n_pix, 3, rank)).astype(np.float32)
    coeffs[:, :, 0] = np.abs(coeffs[:, :, 0]) + 1.0
    scale = rng.uniform(0.1, 1.0, n_pix).astype(np.float32)
    k = int(params.sharp_max_fraction * n_pix)
    band = int(grid.row_edges[-1])
    sharp = SharpPixels(np.sort(rng.choice(n_pix, k, replace=False)).astype(np.int64),
                        np.stack([rng.integers(0, band - w + 1, k), rng.integers(0, grid.map_width, k)],
                                 axis=1).astype(np.int32),
                        rng.uniform(0.0, 1.0, (k, 3, w * w)).astype(np.float32),
                        rng.uniform(0.0, 1.0, (k, 3)).astype(np.float32), w)
    return SmoothField(height=height, width=width, map_height=map_height, map_width=grid.map_width,
                       grid=grid, basis=basis, coeffs=to_half(coeffs), scale=scale, lam=0.1, sharp=sharp)


def _smooth_reference(field: SmoothField, light: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(len(pixels), 3) float64 relit values of the given flat pixels: float64 cells summed
    straight from the map, the float16 coefficients decoded by numpy, the sharp pixels'
    windows read from the map (independent of the renderer's kernels)."""
    grid = field.grid
    omega = solid_angles(field.map_height)
    power = light.astype(np.float64) * omega[:, None, None]
    cells = np.array([[power[r0:r1, c0:c1].sum(axis=(0, 1))] for r0, r1, c0, c1 in grid.rects()])[:, 0]
    v = np.einsum("mc,mk->ck", cells, field.basis.astype(np.float64))
    coeffs = field.coeffs[pixels].astype(np.float64) * field.scale[pixels, None, None]
    out = np.maximum(np.einsum("pck,ck->pc", coeffs, v), 0.0)
    s = field.sharp
    where = np.searchsorted(s.pixels, pixels)
    for i, p in enumerate(pixels):
        q = where[i]
        if q < s.count and s.pixels[q] == p:
            rows = s.origin[q, 0] + np.arange(s.window)
            cols = (s.origin[q, 1] + np.arange(s.window)) % field.map_width
            window = power[rows][:, cols].reshape(-1, 3)
            out[i] = s.gain[q] * out[i] + (s.weights[q].T * window).sum(axis=0)
    return out


def _smooth_error(images: np.ndarray, field: SmoothField, lights: np.ndarray, pixels: np.ndarray) -> float:
    """max over frames of max |relit - reference| / max |reference| on ``pixels``."""
    worst = 0.0
    for image, light in zip(images, lights):
        ref = _smooth_reference(field, light, pixels)
        got = image.reshape(-1, 3)[pixels].astype(np.float64)
        worst = max(worst, float(np.abs(got - ref).max() / max(np.abs(ref).max(), 1e-300)))
    return worst


def smooth_lines(size: tuple[int, int, int], repeats: int, batch: int, seed: int) -> list[str]:
    """The smooth field's table: each figure beside this machine's floor, measured here."""
    height, width, map_height = size
    field = random_smooth_field(height, width, map_height, seed)
    n_pix = height * width
    sky = sky_sequence([NOON_UTC], *BOSTON, map_height, seed=seed, cover=0.3).maps[0]
    bars = paper_bar_sweep(map_height, positions=batch)
    rng = np.random.default_rng(seed)
    pixels = np.unique(np.concatenate([rng.choice(n_pix, N_CHECK_PIXELS, replace=False),
                                       field.sharp.pixels[:N_CHECK_PIXELS // 3]]))
    image = np.empty((height, width, 3), dtype=np.float32)
    images = np.empty((batch, height, width, 3), dtype=np.float32)
    render_smooth(field, sky, out=image)                                   # warm: cache load
    render_smooth_batch(field, bars[:batch], batch=batch)
    project_lights(field, sky)
    sharp = field.sharp
    stored = [field.coeffs, field.scale, sharp.pixels, sharp.origin, sharp.weights, sharp.gain]
    streams = floors.words(stored)
    read_bytes = sum(a.nbytes for a in stored)
    gemm, _ = floors.best_blas(floors.gemm_products(batch, field.rank, n_pix), 3)
    single_s, read_s, single_x = floors.side_by_side(
        lambda: render_smooth(field, sky, out=image), lambda: floors.read_pass(streams), repeats)
    batch_s, gemm_s, batch_x = floors.side_by_side(
        lambda: render_smooth_batch(field, bars[:batch], batch=batch, out=images[:batch]), gemm, repeats)
    project = _median_s(lambda: project_lights(field, sky), repeats)
    err_single = _smooth_error(image[None], field, sky[None], pixels)
    check = np.linspace(0, batch - 1, min(batch, 4)).astype(int)
    err_batch = _smooth_error(images[check], field, bars[check], pixels[:200])
    return [
        f"smooth field {width}x{height} over {2 * map_height}x{map_height} maps: random, "
        f"{field.grid.n_cells} cells, r={field.rank}, {field.sharp.count:,} sharp pixels "
        f"({field.sharp.window}x{field.sharp.window} texels), stored arrays (float16 coefficients, "
        f"scales, sharp pixels) {read_bytes / n_pix:.0f} B/pixel ({read_bytes / 1e6:.0f} MB), rendered "
        f"from them as stored; {threads.describe()}, median of {repeats}, each figure alternated "
        f"with its floor; load average {os.getloadavg()[0]:.1f}",
        HEAD,
        _row("stored field read (floor)", read_s, None, 1, 1.0, None),
        _row(f"float32 GEMM {batch}x{field.rank}x{n_pix} x3 (floor)", gemm_s, None, batch, 1.0, None),
        _row("sky projection (cells, V' l)", *project, 1, None, None),
        _row("single frame (sky, projection incl.)", single_s, None, 1, single_x, err_single),
        _row(f"batch of {batch} bars", batch_s, None, batch, batch_x, err_batch),
        f"x floor: median over the pairs of the figure over its floor: single frames over one read "
        f"of the stored arrays ({read_bytes / read_s / 1e9:.1f} GB/s), a batch over the float32 "
        f"GEMM of its shape (the faster of BLAS on every core and on one thread); targets at "
        f"1024x768: single <= 1.2x and >= 100 frames/s, batches <= 2x and >= 300 frames/s; "
        f"rel.err: max |err| / max |ref| against float64 on {len(pixels)} pixels "
        f"({min(len(pixels), N_CHECK_PIXELS // 3)} sharp)",
    ]


def kernel_lines(size: tuple[int, int, int], repeats: int, frames: int, batch: int, kernels: int,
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
    warm_s = time.perf_counter() - t
    streams = floors.words([field.rects, field.weights])
    floors.read_pass(streams)
    read_s, read_cpu = _median_s(lambda: floors.read_pass(streams), repeats)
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

    def row(name, wall, cpu, n, err):
        passes = 1 if n == 1 else -(-n // batch)   # reads of the field
        return _row(name, wall, cpu, n, wall / (read_s * passes), err)

    lines = [
        f"relume bench render: field {width}x{height} over {2 * map_height}x{map_height} maps, "
        f"K={kernels} ({field.n_kernels:,} kernels, {field.nbytes() / n_pix:.1f} bytes/pixel, "
        f"{field.nbytes() / 2 ** 20:.0f} MiB), {numba.get_num_threads()} threads, median of {repeats}, "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
        HEAD,
        row("field read (floor)", read_s, read_cpu, 1, None),
        row("render plan (once per field)", plan_s, plan_cpu, 1, None),
        *(row(name, wall, cpu, n, err_single if n == 1 else err_batch)
          for name, (n, wall, cpu) in results.items()),
        f"x floor: the wall time over the field read's (batched: one read per batch); "
        f"targets (full size): single <= 65 ms, batched >= 30 frames/s; "
        f"field build {build_s:.1f} s, first calls (compile/cache load) {warm_s:.1f} s, "
        f"peak memory {peak_gb:.2f} GiB",
    ]
    return lines


def _handler(args: argparse.Namespace) -> int:
    base = QUICK if args.quick else FULL
    size = tuple(given or default for given, default in
                 zip((args.height, args.width, args.map_height), base))
    if args.model in ("kernels", "both"):
        for line in kernel_lines(size, args.repeats, args.frames, args.batch, args.kernels, args.seed):
            print(line, flush=True)
    if args.model in ("smooth", "both"):
        for line in smooth_lines(size, args.repeats, args.smooth_batch, args.seed):
            print(line, flush=True)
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
    parser.add_argument("--smooth-batch", type=int, default=32,
                        help="frames per pass of the smooth field's batched rows")
    parser.add_argument("--model", choices=("kernels", "smooth", "both"), default="both",
                        help="which field's table: the paper's kernels, the smooth model, both")
    parser.add_argument("--seed", type=int, default=0)
    parser.set_defaults(func=_handler)
