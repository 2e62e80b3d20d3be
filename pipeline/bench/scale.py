"""``relume bench scale``: fit time and peak memory against pixels and frames (issue 17).

Each case writes a training stack of an exact-transport scene
(:mod:`stages.synthetic.transport`) under procedural skies over a site, one frame at a
time (the scene's image of each sky; nothing of frames x pixels is ever in memory),
then fits it through :func:`pipeline.fitting.fit_stack`, the path ``relume fit`` and the
fit stage take, in a child process. The parent samples the resident memory of the
child and all its descendants (Dask workers included) every 20 ms: ``peak MiB`` is
the largest sum seen, ``anon`` the largest sum of anonymous memory (RSS less the
file-backed pages: the fit's sky tables are files mapped read-only, whose pages are the
page cache's, counted in RSS by every process that touches them), ``worker`` the largest
single worker. Beside each fit time:
the time linear growth from the case's baseline (the first case of its sweep) would
give, and the held-out error (image relative RMS, median over the held-out frames of
the same scene, exact truth: no noise). Floors, measured in the same child: one read
pass over the stack's city frames, each chunk once (``read s``), and writing the stack
(``stack s``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from pipeline.bench import description
from pipeline.gramcache import GRAM_FILE
from stages.transport import MODEL_NAMES, model_named

SITE = (42.36, -71.06)
DAY0 = 1717200000.0  # 2024-06-01 00:00 UTC
HELD_EVERY = 8       # every 8th frame is held out
#: Default sweeps: (label, height, width, frames).
PIXEL_SWEEP = (("0.2 MP", 384, 512, 137), ("1.9 MP", 1200, 1600, 137), ("8.3 MP", 2160, 3840, 200))
FRAME_SWEEP = (("137 fr", 192, 256, 137), ("500 fr", 192, 256, 500), ("2000 fr", 192, 256, 2000),
               ("5000 fr", 192, 256, 5000))
SAMPLE_S = 0.02


def _case(spec: dict) -> dict:
    """One case, in the child: write the stack, time a read pass, fit; a JSON-able record.

    With ``spec["append"]`` frames more, the campaign then goes on: they are appended to
    the stack and the fit is redone twice, once keeping the previous fit's image Gram
    (``refit_s``) and once from scratch (``fresh_s``), each with its held-out error.
    """
    import numpy as np

    from pipeline.trainstack import TrainingStack, chunk_edge, frames_per_chunk
    from stages.solar import solar_position
    from stages.synthetic.transport import make_scene

    height, width, frames, map_height = spec["height"], spec["width"], spec["frames"], spec["map_height"]
    total = frames + spec.get("append", 0)
    scene = make_scene(height, width, map_height, seed=spec["seed"])
    rng = np.random.default_rng(spec["seed"])
    times = []
    while len(times) < total:  # daylight instants over 40 days
        t = DAY0 + rng.uniform(0, 40, 4 * total) * 86400.0
        times += list(t[solar_position(t, *SITE)[0] > np.deg2rad(3.0)])
    times = np.sort(np.array(times[:total]))
    work = Path(spec["work"])
    stack_path = work / f"{height}x{width}x{frames}{'+%d' % (total - frames) if total > frames else ''}.stack"
    start = time.perf_counter()
    stack = TrainingStack.open_for(stack_path, height, width, map_height, chunk_edge(32))
    _sync(stack, scene, times[:frames], spec["seed"], map_height)
    stack_s = time.perf_counter() - start
    train, held = _split(stack.keys)
    start = time.perf_counter()
    positions = np.sort(stack.positions(train))
    group = frames_per_chunk(height, width)
    edge = stack.shape[3]
    for r0 in range(0, height, edge):     # each chunk read once, a chunk's frames at a time
        for c0 in range(0, width, edge):
            for g in np.unique(positions // group):
                stack.read_city(positions[positions // group == g], (r0, min(r0 + edge, height)),
                                (c0, min(c0 + edge, width)))
    read_s = time.perf_counter() - start
    record = {"stack_s": stack_s, "read_s": read_s,
              **_fit_case(spec, stack_path, train, held, times, "")}
    if total > frames:
        _sync(stack, scene, times, spec["seed"], map_height)
        train, held = _split(stack.keys)
        refit = _fit_case(spec, stack_path, train, held, times, "_refit")
        (stack_path / GRAM_FILE).unlink()
        fresh = _fit_case(spec, stack_path, train, held, times, "_fresh")
        record.update({"refit_s": refit["fit_s"], "refit_held": refit["held_median"],
                       "reused_gram_frames": refit["reused_gram_frames"],
                       "fresh_s": fresh["fit_s"], "fresh_held": fresh["held_median"]})
    record["stack_gib"] = sum(f.stat().st_size for f in stack_path.rglob("*") if f.is_file()) / 2 ** 30
    return record


def _sync(stack, scene, times, seed: int, map_height: int) -> None:
    """The stack holds the scene's frame under each of ``times``' skies (rendered 64 at a
    time, only for the frames it lacks)."""
    import numpy as np

    from pipeline.trainstack import StackSource
    from stages.synthetic.sky import sky_sequence

    sources = [StackSource(f"f{i:05d}", f"scene{seed}:{t:.0f}") for i, t in enumerate(times)]
    skies: dict[int, np.ndarray] = {}

    def read(source: StackSource):
        i = int(source.key[1:])
        block = i // 64
        if block not in skies:
            skies.clear()
            skies[block] = sky_sequence(times[block * 64:(block + 1) * 64], *SITE, map_height,
                                        seed=seed).maps
        sky = skies[block][i - block * 64]
        return sky, scene.render(sky).astype(np.float32), np.zeros((scene.height, scene.width), bool)

    stack.sync(sources, read)


def _split(keys: list[str]) -> tuple[list[str], list[str]]:
    """(training, held-out) keys: every :data:`HELD_EVERY`-th frame is held out."""
    held = keys[HELD_EVERY // 2::HELD_EVERY]
    return [k for k in keys if k not in set(held)], held


def _fit_case(spec: dict, stack_path: Path, train: list[str], held: list[str], times,
              suffix: str) -> dict:
    """Fit the case's model on ``train`` and score it on ``held``: time, errors, reuse."""
    import numpy as np

    from pipeline.fitting import fit_stack
    from stages.transport import model_named

    model = model_named(spec["model"])
    # the bench's --kernels sets the kernel count of the models that have one
    has_kernels = "kernels" in {f.name for f in dataclasses.fields(model.params_type)}
    params = model.params_type(**({"kernels": spec["kernels"]} if has_kernels else {}))
    days = ((times - DAY0) // 86400).astype(np.int64)
    groups = days[[int(k[1:]) for k in train]]
    store = Path(spec["work"]) / f"{spec['name']}{suffix}.relume"
    start = time.perf_counter()
    result = fit_stack(stack_path, train, held, model, params, store, tile=(32, 32), groups=groups,
                       workers=spec["workers"], scheduler=None, progress=False,
                       client=None if not spec["cluster"] else _local_client(spec["workers"]))
    fit_s = time.perf_counter() - start
    finite = result.held_error[np.isfinite(result.held_error)]
    return {"fit_s": fit_s, "held_median": float(np.median(finite)) if len(finite) else None,
            "train_median": float(np.median(result.train_error)),
            "reused_gram_frames": result.reused_gram_frames}


def _local_client(workers: int):
    from distributed import Client

    from pipeline.distributed import local_cluster

    return Client(local_cluster(workers, 1))


def _tree_rss(pid: int) -> tuple[int, int, int]:
    """(summed RSS of the process and its descendants, largest descendant's RSS, summed
    anonymous RSS: RSS less file-backed and shared pages), bytes."""
    import psutil

    try:
        procs = [psutil.Process(pid)]
        procs += procs[0].children(recursive=True)
    except psutil.Error:
        return 0, 0, 0
    rss, anon = [], []
    for proc in procs:
        try:
            info = proc.memory_info()
        except psutil.Error:
            continue
        rss.append(info.rss)
        anon.append(info.rss - info.shared)
    return sum(rss), max(rss[1:], default=0), sum(anon)


def run_case(spec: dict) -> dict:
    """Run :func:`_case` in a child process and sample its tree's memory."""
    code = ("import json, sys; from pipeline.bench.scale import _case; "
            "print('RESULT ' + json.dumps(_case(json.loads(sys.argv[1]))), flush=True)")
    proc = subprocess.Popen([sys.executable, "-c", code, json.dumps(spec)], stdout=subprocess.PIPE,
                            text=True)
    peak = [0, 0, 0]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[:] = [max(p, v) for p, v in zip(peak, _tree_rss(proc.pid))]
            stop.wait(SAMPLE_S)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    out, _ = proc.communicate()
    stop.set()
    sampler.join()
    if proc.returncode != 0:
        raise RuntimeError(f"case {spec['name']} failed (exit {proc.returncode})")
    result = json.loads(next(line for line in out.splitlines() if line.startswith("RESULT "))[7:])
    return dict(result, peak_mib=peak[0] / 2 ** 20, worker_mib=peak[1] / 2 ** 20,
                anon_mib=peak[2] / 2 ** 20)


def _header() -> str:
    return (f"{'case':<30}{'stack s':>8}{'read s':>8}{'fit s':>8}{'linear s':>9}{'peak MiB':>9}"
            f"{'anon':>7}{'worker':>8}{'held-out':>10}{'stack GiB':>10}")


def _row(name: str, r: dict, linear: float | None) -> str:
    lin = "-" if linear is None else f"{linear:.1f}"
    held = "-" if r["held_median"] is None else f"{r['held_median']:.4f}"
    worker = f"{r['worker_mib']:.0f}" if r["worker_mib"] else "-"
    return (f"{name:<30}{r['stack_s']:>8.1f}{r['read_s']:>8.1f}{r['fit_s']:>8.1f}{lin:>9}"
            f"{r['peak_mib']:>9.0f}{r['anon_mib']:>7.0f}{worker:>8}{held:>10}{r['stack_gib']:>10.2f}")


def sweep(cases, *, models, cluster: bool, map_height: int, kernels: int, kernel_max_pixels: int,
          seed: int, work: Path, measure) -> list[str]:
    """Rows of one sweep: each model over the cases, linear growth from the first case
    (pixels x frames)."""
    lines = []
    for model in models:
        for on_cluster in (False, True) if cluster else (False,):
            base = None
            for label, height, width, frames in cases:
                if model_named(model).cluster_by_default and height * width > kernel_max_pixels:
                    continue
                name = f"{model} {label} {width}x{height}x{frames}" + (" dask" if on_cluster else "")
                spec = dict(name=name.replace(" ", "_"), model=model, height=height, width=width,
                            frames=frames, map_height=map_height, kernels=kernels, seed=seed,
                            work=str(work), workers=2, cluster=on_cluster)
                r = measure(spec)
                size = height * width * frames
                linear = None if base is None else base[1] * size / base[0]
                if base is None:
                    base = (size, r["fit_s"])
                lines.append(_row(name, r, linear))
                print(lines[-1], flush=True)
    return lines


def _handler(args: argparse.Namespace) -> int:
    import os as _os

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="relume-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"# relume bench scale: stacks and fields in {work}; load {_os.getloadavg()[0]:.1f}")
    print(_header(), flush=True)
    models = MODEL_NAMES if args.model == "both" else (args.model,)
    pixels = [c for c in PIXEL_SWEEP if args.min_pixels <= c[1] * c[2] <= args.max_pixels]
    frames = [c for c in FRAME_SWEEP if c[3] <= args.max_frames]
    options = dict(models=models, cluster=args.dask, map_height=args.map_height, kernels=args.kernels,
                   kernel_max_pixels=args.kernel_max_pixels, seed=args.seed, work=work,
                   measure=run_case)
    if args.case:
        sweep(args.case, **options)
        return 0
    if not args.only_frames:
        sweep(pixels, **options)
    if not args.only_pixels:
        sweep(frames, **options)
    if args.append and frames:
        refit_rows(frames[-1], args.append, **options)
    return 0


def _parse_case(text: str) -> tuple[str, int, int, int]:
    """``WIDTHxHEIGHTxFRAMES`` as a sweep's case."""
    try:
        width, height, frames = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--case {text!r}: expected WIDTHxHEIGHTxFRAMES, "
                                         "e.g. 1024x768x5000") from None
    if min(width, height, frames) < 1:
        raise argparse.ArgumentTypeError(f"--case {text!r}: sizes must be >= 1")
    return (f"{width * height / 1e6:.2g} MP {frames} fr", height, width, frames)


def refit_rows(case, append: int, *, models, cluster: bool, map_height: int, kernels: int,
               kernel_max_pixels: int, seed: int, work: Path, measure) -> list[str]:
    """A campaign that goes on: ``case``'s frames fitted, ``append`` more appended, and the
    refit that keeps the image Gram beside a fit from scratch of the same frames."""
    label, height, width, frames = case
    print(f"# refit after appending {append} frames to {frames}: the kept image Gram's rows "
          "against a fit from scratch (same frames, same process)", flush=True)
    print(f"{'case':<30}{'first s':>8}{'refit s':>8}{'fresh s':>8}{'kept':>6}{'peak MiB':>9}"
          f"{'held refit':>11}{'held fresh':>11}", flush=True)
    lines = []
    for model in models:
        transport = model_named(model)
        if not transport.needs_image_pass(transport.params_type()):  # nothing to keep
            continue
        name = f"{model} {width}x{height}x{frames}+{append}"
        spec = dict(name=name.replace(" ", "_").replace("+", "p"), model=model, height=height,
                    width=width, frames=frames, append=append, map_height=map_height,
                    kernels=kernels, seed=seed, work=str(work), workers=2, cluster=False)
        r = measure(spec)
        lines.append(f"{name:<30}{r['fit_s']:>8.1f}{r['refit_s']:>8.1f}{r['fresh_s']:>8.1f}"
                     f"{r['reused_gram_frames']:>6}{r['peak_mib']:>9.0f}{r['refit_held']:>11.4f}"
                     f"{r['fresh_held']:>11.4f}")
        print(lines[-1], flush=True)
    return lines


def register(subparsers) -> None:
    """Add ``relume bench scale``."""
    parser = subparsers.add_parser("scale", help="fit time and peak memory against pixels and frames",
                                   description=description(__doc__))
    parser.add_argument("--model", choices=(*MODEL_NAMES, "both"), default="both")
    parser.add_argument("--dask", action="store_true",
                        help="also fit each case on a LocalCluster of 2 workers")
    parser.add_argument("--map-height", type=int, default=256, help="lat-long height (width 2x)")
    parser.add_argument("--max-pixels", type=int, default=9_000_000,
                        help="leave out pixel-sweep cases above this many pixels")
    parser.add_argument("--min-pixels", type=int, default=0,
                        help="leave out pixel-sweep cases below this many pixels (the baseline "
                             "for 'linear' is then the first case left)")
    parser.add_argument("--max-frames", type=int, default=5000,
                        help="leave out frame-sweep cases above this many frames")
    parser.add_argument("--kernel-max-pixels", type=int, default=60_000,
                        help="the paper's kernels only on cases up to this many pixels (its fit "
                             "costs milliseconds per pixel)")
    parser.add_argument("--kernels", type=int, default=25, help="K of the kernel model")
    parser.add_argument("--append", type=int, default=0,
                        help="then append this many frames to the largest frames case and time "
                             "the refit that keeps the image Gram against one from scratch")
    parser.add_argument("--case", action="append", metavar="WxHxN", type=_parse_case,
                        help="instead of the sweeps, these cases (repeatable; linear growth from "
                             "the first), e.g. 1024x768x5000")
    parser.add_argument("--only-pixels", action="store_true", help="only the pixel sweep")
    parser.add_argument("--only-frames", action="store_true", help="only the frame sweep")
    parser.add_argument("--work", help="folder for the stacks and fields (default: a new temporary one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.set_defaults(func=_handler)
