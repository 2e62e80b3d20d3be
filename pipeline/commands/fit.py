"""``relume fit``: fit a reflectance field from folders of paired lights and images (issue 2 item 10).

For users who already have paired, unwrapped data (the paper's indoor setup with
lights shown on a monitor, or a 360-degree sky camera): a light and an image with
the same file stem in the two folders are one training pair. Files are HDR (EXR
or Radiance HDR); lights are lat-long maps (width = 2 x height, docs/CONVENTIONS.md).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from pipeline.commands import SUMMARIES, add_json_flag
from pipeline.errors import FieldFormatError, ImageFileError, listed
from pipeline.imageio import HDR_SUFFIXES, read_hdr_stack, read_mask
from pipeline.logs import say
from stages.errors import InputError

log = logging.getLogger(__name__)

#: Image files that cannot hold HDR radiance (8/16-bit camera or display formats).
LDR_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
#: Options of the kernel fit that are not FitParams fields (how the tiles are cut and stored).
KERNEL_STORAGE_OPTIONS = ("halo", "weights")


def hdr_files(folder: Path, role: str) -> dict[str, Path]:
    """HDR files of a folder by stem; LDR images and duplicate stems are errors.

    Parameters
    ----------
    folder : directory to list (not recursive).
    role : "lights" or "images", for messages.
    """
    if not folder.is_dir():
        raise ImageFileError(f"--{role} {folder}: not a directory")
    found: dict[str, Path] = {}
    ldr, dupes = [], []
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or not p.is_file():
            continue
        suffix = p.suffix.lower()
        if suffix in LDR_SUFFIXES:
            ldr.append(p.name)
        elif suffix in HDR_SUFFIXES:
            if p.stem in found:
                dupes.append(f"{found[p.stem].name} / {p.name}")
            found[p.stem] = p
    if ldr:
        raise ImageFileError(f"--{role} {folder}: LDR files where HDR (EXR/HDR) is expected: "
                             f"{listed(ldr)}")
    if dupes:
        raise ImageFileError(f"--{role} {folder}: several files with the same stem: {listed(dupes)}")
    return found


def pair_stems(lights: dict[str, Path], images: dict[str, Path]) -> list[str]:
    """Stems present in both folders (sorted); the others are logged by name."""
    stems = sorted(lights.keys() & images.keys())
    only_lights = sorted(lights.keys() - images.keys())
    only_images = sorted(images.keys() - lights.keys())
    if only_lights:
        log.warning("%d light(s) without an image, skipped: %s", len(only_lights), listed(only_lights))
    if only_images:
        log.warning("%d image(s) without a light, skipped: %s", len(only_images), listed(only_images))
    if not stems:
        raise ImageFileError("no light and image share a file stem; pairs need the same name in "
                             "--lights and --images (e.g. lights/f001.exr and images/f001.exr)")
    return stems


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def holdout_fraction(text: str) -> float:
    """argparse type: a share in [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected 0 <= share < 1, got {value}")
    return value


def model_params(model: str) -> type:
    """The parameter type of ``--model`` (the config's ``fit`` or ``fit.smooth`` section)."""
    from stages.fit import FitParams
    from stages.smooth import SmoothParams

    return SmoothParams if model == "smooth" else FitParams


def register(subparsers) -> None:
    from pipeline.commands.params import add_param_flags
    from pipeline.schema import FitConfig
    from stages.fit import FitParams
    from stages.smooth import SmoothParams

    defaults = FitConfig.model_fields
    p = subparsers.add_parser(
        "fit", help=SUMMARIES["fit"],
        description="Fit the light transport from HDR lights (lat-long maps) and HDR images with "
                    "the same file stems and write a field store: the shared smooth transport "
                    "model (default) or the paper's per-pixel kernels (Matusik et al. 2004, §5, "
                    "tile by tile on Dask). A share of the pairs is held out and the held-out "
                    "error printed beside the training error. A killed fit continues with --resume. "
                    "Each model's flags are the fields of its config section (fit.smooth: "
                    "stages.smooth.SmoothParams; fit: stages.fit.FitParams); a flag both have "
                    "(--frame-weighting) sets the chosen model's.")
    p.add_argument("--model", choices=("smooth", "kernels"), default=defaults["model"].default,
                   help="smooth: shared smooth transport over sky cells; kernels: the paper's "
                        "per-pixel kernels (default %(default)s)")
    p.add_argument("--holdout", type=holdout_fraction, default=defaults["holdout_fraction"].default,
                   metavar="SHARE",
                   help="share of the pairs (evenly spaced by stem) kept out of the fit and scored "
                        "(default %(default)s)")
    p.add_argument("--lights", type=Path, required=True, metavar="DIR",
                   help="folder of lat-long HDR maps (EXR/HDR)")
    p.add_argument("--images", type=Path, required=True, metavar="DIR",
                   help="folder of HDR images, one per light, same file stems")
    p.add_argument("--out", type=Path, required=True, metavar="FIELD",
                   help="field store to write (a directory, e.g. scene.relume)")
    p.add_argument("--mask", type=Path, metavar="FILE",
                   help="image of the images' size: non-zero pixels are fitted, the rest get no "
                        "kernels (as fit.mask)")
    p.add_argument("--auto-mask", action="store_true",
                   help="also leave out pixels that are never lit or never vary")
    kernels = add_param_flags(p.add_argument_group("the paper's kernels (--model kernels; "
                                                   "stages.fit.FitParams)"), FitParams)
    add_param_flags(p.add_argument_group("smooth model (--model smooth; stages.smooth.SmoothParams)"),
                    SmoothParams, skip=tuple(kernels))
    kp = p.add_argument_group("kernel storage (--model kernels)")
    p.add_argument("--tile", type=positive_int, default=defaults["tile_size"].default, metavar="N",
                   help="tile edge in pixels, as fit.tile_size (default %(default)s)")
    kp.add_argument("--halo", type=int, default=argparse.SUPPRESS, metavar="N",
                    help="pixels fitted around each tile and cropped (default 2 with spatial "
                         "correction, else 0)")
    kp.add_argument("--weights", choices=("float32", "float16"), default=argparse.SUPPRESS,
                    help="storage type of the weights (default float32)")
    p.add_argument("--workers", type=positive_int, default=defaults["workers"].default, metavar="N",
                   help="LocalCluster worker processes (default %(default)s)")
    p.add_argument("--scheduler", metavar="ADDR", help="existing Dask scheduler (tcp://host:8786)")
    p.add_argument("--resume", action="store_true",
                   help="continue the fit in an existing FIELD (same inputs and parameters)")
    add_json_flag(p)
    p.set_defaults(func=run)


def _model_flags(args: argparse.Namespace):
    """The chosen model's parameters from the flags given; a flag of the other model only is
    an error naming it."""
    import dataclasses

    from pipeline.commands.params import given_params

    chosen, other = model_params(args.model), model_params(
        "kernels" if args.model == "smooth" else "smooth")
    own = {f.name for f in dataclasses.fields(chosen)}
    foreign = [f.name for f in dataclasses.fields(other) if f.name not in own]
    if args.model == "smooth":
        foreign += KERNEL_STORAGE_OPTIONS
    wrong = [f"--{k.replace('_', '-')}" for k in foreign if hasattr(args, k)]
    if wrong:
        raise InputError(f"{', '.join(wrong)}: not an option of --model {args.model} (it belongs to "
                         f"--model {'kernels' if args.model == 'smooth' else 'smooth'})")
    return given_params(chosen, args)


def run(args: argparse.Namespace) -> int:
    """Handler of ``relume fit``."""
    from pipeline.distributed import fit_smooth_tiled, fit_tiled
    from pipeline.digests import file_digest, text_digest
    from pipeline.fieldstore import FieldStore
    from pipeline.runners.fit import split_holdout
    from stages.fit import auto_mask
    from stages.metrics import relit_errors, spread

    if not args.verbose:  # Dask's cluster start/stop chatter is not news to the user
        import distributed  # noqa: F401  (importing it sets its loggers' levels, so set ours after)

        logging.getLogger("distributed").setLevel(logging.WARNING)
    if args.out.exists() and not args.resume:
        raise FieldFormatError(f"--out {args.out}: already exists; pass --resume to continue that "
                               "fit or choose another path")
    given = vars(args)
    params = _model_flags(args)
    light_files = hdr_files(args.lights, "lights")
    image_files = hdr_files(args.images, "images")
    stems = pair_stems(light_files, image_files)
    n_held = min(int(np.ceil(args.holdout * len(stems))), len(stems) - 1)
    train_idx, held_idx = split_holdout(list(range(len(stems))), n_held)
    lights_all = read_hdr_stack([light_files[s] for s in stems], "lights", latlong=True)
    images_all = read_hdr_stack([image_files[s] for s in stems], "images", latlong=False)
    lights, images = lights_all[train_idx], images_all[train_idx]
    train = [stems[i] for i in train_idx]
    mask = read_mask(args.mask, images.shape[1:3], "--mask") if args.mask else None
    if args.auto_mask:
        mask = auto_mask(images) if mask is None else mask & auto_mask(images)
    log.info("%d pairs (%d held out): lights %dx%d, images %dx%d", len(stems), len(held_idx),
             lights.shape[2], lights.shape[1], images.shape[2], images.shape[1])
    files = {s: {"light": file_digest(light_files[s]), "image": file_digest(image_files[s])}
             for s in train}
    provenance = {"lights_dir": str(args.lights.resolve()), "images_dir": str(args.images.resolve()),
                  "mask_file": str(args.mask.resolve()) if args.mask else None, "files": files,
                  "held_out": [stems[i] for i in held_idx]}
    # the files' digests identify the inputs (hashing the decoded arrays again would cost as much)
    input_hashes = {role: text_digest("\n".join(f"{s}:{files[s][role]}" for s in train))
                    for role in ("light", "image")}
    input_hashes["mask"] = file_digest(args.mask) if args.mask else "none"
    common = dict(mask=mask, tile=(args.tile, args.tile), scheduler=args.scheduler,
                  workers=args.workers, progress=not args.quiet, provenance=provenance,
                  input_hashes=input_hashes)
    if args.model == "smooth":
        field = fit_smooth_tiled(lights, images, params, args.out, **common)
    else:
        field = fit_tiled(lights, images, params, args.out, halo=given.get("halo"),
                          weights_dtype=given.get("weights", "float32"), **common)
    store = FieldStore.open(args.out)
    fitted = mask if mask is not None else np.ones(images.shape[1:3], dtype=bool)
    train_err = spread(relit_errors(field, lights, images, fitted)[0])
    held_err = spread(relit_errors(field, lights_all[held_idx], images_all[held_idx], fitted)[0]
                      if held_idx else [])
    pixels = field.height * field.width
    summary = {"field": str(args.out), "model": args.model, "width": field.width,
               "height": field.height, "pairs": len(stems), "training_pairs": len(train),
               "held_out_pairs": len(held_idx), "map_width": field.map_width,
               "map_height": field.map_height, "fitted_pixels": int(fitted.sum()), "pixels": pixels,
               "bytes_per_pixel_disk": store.bytes_per_pixel(),
               "bytes_per_pixel_memory": field.nbytes() / pixels,
               "training_error": train_err, "held_out_error": held_err}
    if args.model == "smooth":
        basis = store.read_basis()
        summary.update(rank=basis.rank, cells=basis.grid.n_cells, lam=basis.lam,
                       cv_curve={str(k): v for k, v in basis.cv_curve.items()},
                       sharp_pixels=0 if field.sharp is None else field.sharp.count)
    else:
        counts = field.kernels_per_pixel()
        has = counts > 0
        summary.update(kernels=field.n_kernels, max_kernels=int(counts.max()),
                       kernels_per_fitted_pixel=float(counts[has].mean()) if has.any() else 0.0)
    if args.json:
        print(json.dumps(summary))
    else:
        say(summary_lines(summary), quiet=args.quiet)
    return 0


def summary_lines(s: dict) -> list[str]:
    """The text report of a fit's summary (the ``--json`` object)."""
    lines = [f"field: {s['field']} ({s['model']} model, {s['width']}x{s['height']} pixels, "
             f"{s['training_pairs']} training pairs, map {s['map_width']}x{s['map_height']})"]
    if s["model"] == "smooth":
        lines.append(f"smooth: rank {s['rank']} over {s['cells']} sky cells, lambda {s['lam']:.3g} "
                     "(cross-validated: " + (", ".join(f"{k} {v:.4g}" for k, v in s["cv_curve"].items())
                                             or "fixed") + f"); {s['sharp_pixels']} sharp pixels "
                     "refined at texel resolution")
    else:
        lines.append(f"kernels: {s['kernels']} total, {s['kernels_per_fitted_pixel']:.2f} per fitted "
                     f"pixel (max {s['max_kernels']})")
    lines.append(f"storage: {s['bytes_per_pixel_disk']:.1f} bytes/pixel on disk "
                 f"({s['bytes_per_pixel_memory']:.1f} in memory)")
    lines.append(f"error (image relative RMS over {s['fitted_pixels']} of {s['pixels']} pixels, "
                 f"median [quartiles]): training {_spread_text(s['training_error'])}; held-out "
                 f"{_spread_text(s['held_out_error'])} over {s['held_out_pairs']} pair(s)")
    return lines


def _spread_text(d: dict) -> str:
    if d["median"] is None:
        return "n/a"
    return f"{d['median']:.4g} [{d['q1']:.4g}-{d['q3']:.4g}]"
