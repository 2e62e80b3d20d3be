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
from tqdm import tqdm

from pipeline.commands import SUMMARIES, add_json_flag
from pipeline.digests import file_digest, text_digest
from pipeline.errors import FieldFormatError, ImageFileError, listed
from pipeline.fieldstore import FieldStore
from pipeline.imageio import HDR_SUFFIXES, read_mask
from pipeline.logs import say
from stages.errors import InputError

log = logging.getLogger(__name__)

#: Image files that cannot hold HDR radiance (8/16-bit camera or display formats).
LDR_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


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


def register(subparsers) -> None:
    from pipeline.commands.params import add_param_flags
    from pipeline.schema import FitConfig
    from stages.transport import MODEL_NAMES, models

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
    p.add_argument("--model", choices=MODEL_NAMES, default=defaults["model"].default,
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
    added: tuple[str, ...] = ()
    for model in sorted(models().values(), key=lambda m: m.name):  # kernels first: its help
        added += tuple(add_param_flags(p.add_argument_group(               # text for shared flags
            f"--model {model.name} ({model.config_section}: {model.params_type.__module__}."
            f"{model.params_type.__name__})"), model.params_type, skip=added))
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
    p.add_argument("--stack", type=Path, metavar="DIR",
                   help="training stack the frames are written into for the fit (default "
                        "FIELD.stack beside the field; kept, so a refit with more frames "
                        "writes only the new ones)")
    add_json_flag(p)
    p.set_defaults(func=run)


def _model_flags(args: argparse.Namespace, model):
    """The chosen model's parameters from the flags given; a flag of another model only is
    an error naming it."""
    import dataclasses

    from pipeline.commands.params import given_params
    from stages.transport import models

    own = {f.name for f in dataclasses.fields(model.params_type)} | set(model.storage_options)
    foreign = {name: other.name for other in models().values() if other is not model
               for name in [f.name for f in dataclasses.fields(other.params_type)]
               + list(other.storage_options) if name not in own}
    wrong = [(f"--{k.replace('_', '-')}", owner) for k, owner in foreign.items() if hasattr(args, k)]
    if wrong:
        raise InputError(f"{', '.join(w for w, _ in wrong)}: not an option of --model {model.name} "
                         f"(it belongs to --model {wrong[0][1]})")
    return given_params(model.params_type, args)


def run(args: argparse.Namespace) -> int:
    """Handler of ``relume fit``."""
    from pipeline.fitting import fit_stack, fit_values, holdout_count, split_holdout
    from stages.transport import model_named

    if not args.verbose:  # Dask's cluster start/stop chatter is not news to the user
        import distributed  # noqa: F401  (importing it sets its loggers' levels, so set ours after)

        logging.getLogger("distributed").setLevel(logging.WARNING)
    if args.out.exists() and not args.resume:
        raise FieldFormatError(f"--out {args.out}: already exists; pass --resume to continue that "
                               "fit or choose another path")
    model = model_named(args.model)
    given = vars(args)
    params = _model_flags(args, model)
    light_files = hdr_files(args.lights, "lights")
    image_files = hdr_files(args.images, "images")
    stems = pair_stems(light_files, image_files)
    train, held = split_holdout(stems, holdout_count(len(stems), args.holdout))
    stack_path = args.stack or args.out.with_name(args.out.name + ".stack")
    height, width = _write_stack(stack_path, stems, light_files, image_files, progress=not args.quiet)
    mask = read_mask(args.mask, (height, width), "--mask") if args.mask else None
    files = {s: {"light": file_digest(light_files[s]), "image": file_digest(image_files[s])}
             for s in stems}
    provenance = {"lights_dir": str(args.lights.resolve()), "images_dir": str(args.images.resolve()),
                  "mask_file": str(args.mask.resolve()) if args.mask else None,
                  "files": {s: files[s] for s in train}, "held_out": held}
    # the files' digests identify the inputs (hashing the decoded arrays again would cost as much)
    input_hashes = {role: text_digest("\n".join(f"{s}:{files[s][role]}" for s in train))
                    for role in ("light", "image")}
    input_hashes["mask"] = file_digest(args.mask) if args.mask else "none"
    input_hashes["auto_mask"] = str(bool(args.auto_mask))
    result = fit_stack(stack_path, train, held, model, params, args.out, mask=mask,
                       auto=args.auto_mask, tile=(args.tile, args.tile), halo=given.get("halo"),
                       weights_dtype=given.get("weights", "float32"), scheduler=args.scheduler,
                       workers=args.workers, progress=not args.quiet, provenance=provenance,
                       input_hashes=input_hashes)
    values = fit_values(result, model, [{"stem": s} for s in held])
    store = FieldStore.open(args.out)
    summary = {"field": str(args.out), "model": model.name, "width": width, "height": height,
               "pairs": len(stems), "training_pairs": len(train), "held_out_pairs": len(held),
               "map_width": store.meta.map_width, "map_height": store.meta.map_height,
               "pixels": width * height, "stack": str(stack_path),
               "bytes_per_pixel_disk": store.bytes_per_pixel(), **values}
    if args.json:
        print(json.dumps(summary))
    else:
        say(summary_lines(summary), quiet=args.quiet)
    return 0


def _write_stack(stack_path: Path, stems: list[str], lights: dict[str, Path],
                 images: dict[str, Path], *, progress: bool) -> tuple[int, int]:
    """Write every pair into the training stack (only new or changed ones); ``(H, W)``.

    The headers are checked first, so every file of the wrong kind or size is named in
    one message; a file whose pixels are unusable (NaN/inf) stops the write, naming it.
    """
    from pipeline.trainstack import StackSource, TrainingStack, chunk_edge
    from stages.fit.params import TILE_SIZE

    light_size = _common_size([lights[s] for s in stems], "lights", latlong=True)
    image_size = _common_size([images[s] for s in stems], "images", latlong=False)
    sources = [StackSource(s, text_digest(f"{file_digest(lights[s])}:{file_digest(images[s])}"))
               for s in stems]
    stack = TrainingStack.open_for(stack_path, *image_size, light_size[0], chunk_edge(TILE_SIZE))
    none = np.zeros(image_size, bool)

    problems: dict[str, list[str]] = {"lights": [], "images": []}

    def read(source):
        light = _read_hdr(lights[source.key], latlong=True, problems=problems["lights"])
        image = _read_hdr(images[source.key], latlong=False, problems=problems["images"])
        if light is None or image is None:
            raise ImageFileError(f"pair {source.key}: unusable")
        return light, image, none

    with tqdm(desc="training stack", unit="frame", disable=not progress, dynamic_ncols=True) as bar:
        def step(done: int, total: int) -> None:
            bar.total = total
            bar.update(1)

        report = stack.sync(sources, read, progress=step, failed=[])
    bad = [f"{role}: {len(found)} bad file(s): {listed(found, '; ')}"
           for role, found in problems.items() if found]
    if bad:
        raise ImageFileError("; ".join(bad))
    log.info("training stack %s: %d frames written, %d reused", stack_path, report.written,
             report.reused)
    return image_size


def _common_size(paths: list[Path], role: str, *, latlong: bool) -> tuple[int, int]:
    """The ``(height, width)`` every file's header gives; every one that differs, is not
    float or (``latlong``) not 2:1 is named in one error."""
    from pipeline.imageio import read_info

    sizes, problems = {}, []
    for p in paths:
        try:
            info, size = read_info(p)
        except ImageFileError as exc:
            problems.append(str(exc))
            continue
        if not info.is_float:
            problems.append(f"{p}: {info.pixel_type} pixels ({info.format}), expected HDR float data")
        elif latlong and size[1] != 2 * size[0]:
            problems.append(f"{p}: {size[1]}x{size[0]} is not a lat-long map (width must be 2 x height)")
        else:
            sizes.setdefault(size, p)
    if len(sizes) > 1:
        (first, p0), *others = sizes.items()
        problems += [f"{p}: {s[1]}x{s[0]}, but {p0.name} is {first[1]}x{first[0]}" for s, p in others]
    if problems:
        raise ImageFileError(f"{role}: {len(problems)} bad file(s): {listed(problems, '; ')}")
    return next(iter(sizes))


def _read_hdr(path: Path, *, latlong: bool, problems: list[str]) -> np.ndarray | None:
    """One HDR file's (H, W, 3) float32 pixels; None, with the reason naming the file added
    to ``problems``, when unusable."""
    from pipeline.imageio import hdr_problem, read_image

    try:
        pixels, info = read_image(path)
    except ImageFileError as exc:
        problems.append(str(exc))
        return None
    problem = hdr_problem(path, pixels, info, latlong=latlong)
    if problem is not None:
        problems.append(problem)
        return None
    return pixels


def summary_lines(s: dict) -> list[str]:
    """The text report of a fit's summary (the ``--json`` object)."""
    from stages.transport import model_named

    lines = [f"field: {s['field']} ({s['model']} model, {s['width']}x{s['height']} pixels, "
             f"{s['training_pairs']} training pairs, map {s['map_width']}x{s['map_height']})",
             model_named(s["model"]).summary_line(s),
             f"storage: {s['bytes_per_pixel_disk']:.1f} bytes/pixel on disk; training stack "
             f"{s['stack']}",
             f"error (image relative RMS over {s['fitted_pixels']} of {s['pixels']} pixels, "
             f"median [quartiles]): training {_spread_text(s['training_error'])}; held-out "
             f"{_spread_text(s['held_out_error'])} over {s['held_out_pairs']} pair(s)"]
    return lines


def _spread_text(d: dict) -> str:
    if d["median"] is None:
        return "n/a"
    return f"{d['median']:.4g} [{d['q1']:.4g}-{d['q3']:.4g}]"
