"""``relume bench hdr``: exposure-bracket merge, ours vs colour-hdri vs OpenCV.

Synthetic brackets of known HDR images (the CC0 maps in stages/data/hdri, read through
pipeline.imageio, 256x256 crops) shot by :func:`stages.synthetic.captures.expose_bracket`:
four exposures 1/4000..1/60 s, photon noise (20000 e- full well) and read noise,
clipping, 8- or 16-bit quantisation, a linear or a gamma-2.2 response (known to every
method). Error: median and 90th percentile of |estimate / truth - 1| over the pixels
the bracket can measure (truth within the noise floor and clipping of some
exposure), in absolute units (every method is given the same exposure times and
response, so no rescaling). Time: median of repeated merges. OpenCV's MergeDebevec
only takes 8-bit images: its 16-bit rows get the same frames requantised to 8 bits.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np

from pipeline.bench import description
from pipeline.imageio import read_image
from pipeline.shipped import shipped_map
from stages.hdr import BracketParams, merge_brackets
from stages.synthetic.captures import BracketCamera, expose_bracket, inverse_gamma_response

TIMES = (1 / 4000, 1 / 1000, 1 / 250, 1 / 60)
SIZE = 256
LOW, HIGH = 0.01, 0.95
METHODS = ("ours", "colour-hdri", "opencv")


def truth_images(names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """256x256 crops of the CC0 maps, scaled so the brightest 0.1% reach full scale at 1/4000 s."""
    out = {}
    for name in names:
        hdr, _ = read_image(shipped_map(name))
        h, w = hdr.shape[:2]
        crop = np.maximum(hdr[h // 2 - SIZE // 2:h // 2 + SIZE // 2, w // 2 - SIZE // 2:w // 2 + SIZE // 2], 0)
        out[name] = (crop * (1.0 / TIMES[0] / np.percentile(crop, 99.9))).astype(np.float32)
    return out


def _colour(frames: np.ndarray, times, curve: np.ndarray | None) -> np.ndarray:
    from colour_hdri import ImageStack, image_stack_to_HDRI
    from colour_hdri.utilities import Image, Metadata

    stack = ImageStack()
    for frame, t in zip(frames, times):
        # f-number 1 and ISO 12.5 make colour-hdri's photometric scale exactly 1 / t.
        stack.append(Image(data=frame.astype(np.float64),
                           metadata=Metadata(f_number=1.0, exposure_time=float(t), iso=12.5)))
    crfs = None if curve is None else np.repeat(curve[:, None], 3, axis=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour-hdri warns about zero-valued pixels
        return image_stack_to_HDRI(stack, camera_response_functions=crfs)


def _opencv(codes8: list[np.ndarray], times, response: np.ndarray):
    import cv2

    return cv2.createMergeDebevec().process(codes8, np.asarray(times, np.float32), response)


def _opencv_response(curve: np.ndarray | None) -> np.ndarray:
    """OpenCV's (256, 1, 3) inverse response; never 0 (it takes the logarithm)."""
    v = np.linspace(0, 1, 256)
    lin = v if curve is None else np.interp(v, np.linspace(0, 1, curve.size), curve)
    return np.repeat(np.maximum(lin, 0.5 / 255).astype(np.float32).reshape(256, 1, 1), 3, axis=2)


def _median_ms(fn, reps: int) -> tuple[float, object]:
    result, times = None, []
    for _ in range(reps):
        t0 = time.perf_counter()
        result = fn()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times), result


def _errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    t = np.asarray(TIMES)
    measurable = (truth * t.max() > LOW) & (truth * t.min() < HIGH)
    rel = np.abs(np.asarray(estimate, np.float64)[measurable] / truth[measurable] - 1)
    rel = np.where(np.isfinite(rel), rel, 1.0)
    return float(np.median(rel)), float(np.percentile(rel, 90))


def run(quick: bool = False) -> list[dict]:
    """One row per (image, bits, response, method) plus MEDIAN rows per method."""
    names = ("courtyard",) if quick else ("courtyard", "city", "sunset")
    reps = 3 if quick else 7
    rows = []
    merge_brackets(np.zeros((2, 2, 2, 3), np.float32), TIMES[:2])  # compile the kernel outside timing
    for name, truth in truth_images(names).items():
        for bits in (8, 16):
            for gamma in (1.0, 2.2):
                cam = BracketCamera(exposure_times=TIMES, bits=bits, gamma=gamma, read_noise=0.001)
                frames = expose_bracket(truth, cam, seed=7)
                curve = None if gamma == 1.0 else inverse_gamma_response(gamma, 1024)
                codes8 = [np.ascontiguousarray(np.rint(f * 255).astype(np.uint8)) for f in frames]
                runs = {
                    "ours": lambda: merge_brackets(frames, TIMES, response=curve,
                                                   params=BracketParams(low=LOW, high=HIGH)).radiance,
                    "colour-hdri": lambda: _colour(frames, TIMES, curve),
                    "opencv": lambda: _opencv(codes8, TIMES, _opencv_response(curve)),
                }
                for method in METHODS:
                    ms, est = _median_ms(runs[method], reps if method != "colour-hdri" else max(1, reps // 2))
                    med, p90 = _errors(est, truth)
                    rows.append({"image": name, "bits": bits, "response": "linear" if gamma == 1 else "gamma2.2",
                                 "method": method, "median_rel_err": med, "p90_rel_err": p90, "time_ms": ms})
    for method in METHODS:
        mine = [r for r in rows if r["method"] == method]
        rows.append({"image": "MEDIAN", "bits": 0, "response": "all", "method": method,
                     **{k: statistics.median(r[k] for r in mine)
                        for k in ("median_rel_err", "p90_rel_err", "time_ms")}})
    return rows


def format_rows(rows: list[dict]) -> str:
    """The table, one line per row."""
    lines = [f"{'image':<11}{'bits':>5} {'response':<10}{'method':<13}{'median_err':>11}"
             f"{'p90_err':>10}{'time_ms':>10}"]
    for r in rows:
        bits = "" if r["bits"] == 0 else str(r["bits"])
        lines.append(f"{r['image']:<11}{bits:>5} {r['response']:<10}{r['method']:<13}"
                     f"{r['median_rel_err']:>11.4f}{r['p90_rel_err']:>10.4f}{r['time_ms']:>10.2f}")
    return "\n".join(lines)


def _handler(args: argparse.Namespace) -> int:
    print(format_rows(run(args.quick)))
    return 0


def register(subparsers) -> None:
    """Add ``relume bench hdr [--quick]``."""
    parser = subparsers.add_parser("hdr", help="bracket merge: ours vs colour-hdri vs OpenCV",
                                   description=description(__doc__))
    parser.add_argument("--quick", action="store_true", help="one image, fewer repetitions")
    parser.set_defaults(func=_handler)
