"""``relume render``: relight a stored field under lat-long maps (paper §7; issue 2 item 10).

Writes one relit EXR per light, named with the light's stem, rendering the lights
in batches through :func:`stages.relight.relighter` (either model; the field is read once per
batch). A light of another size than the field's map is resampled to it with its
energy preserved (:func:`stages.lights.resample_latlong`).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.commands import SUMMARIES
from pipeline.commands.fit import hdr_files, positive_int, read_hdr_stack
from pipeline.errors import ImageFileError
from pipeline.imageio import HDR_SUFFIXES, write_image
from pipeline.logs import say

log = logging.getLogger(__name__)


def light_files(path: Path) -> dict[str, Path]:
    """One HDR file, or the HDR files of a folder, by stem."""
    if path.is_dir():
        found = hdr_files(path, "lights")
        if not found:
            raise ImageFileError(f"--lights {path}: no EXR/HDR files in this folder")
        return found
    if not path.is_file():
        raise ImageFileError(f"--lights {path}: no such file or directory")
    if path.suffix.lower() not in HDR_SUFFIXES:
        raise ImageFileError(f"--lights {path}: expected an HDR lat-long map (.exr or .hdr)")
    return {path.stem: path}


def _light_for(field, path: Path) -> np.ndarray:
    """One light read and checked, resampled to the field's map size if it differs."""
    from stages.lights import resample_latlong

    light = read_hdr_stack([path], "lights", latlong=True)[0]
    if light.shape[0] != field.map_height:
        log.info("%s: resampling %dx%d to the field's %dx%d map (energy kept)", path.name,
                 light.shape[1], light.shape[0], field.map_width, field.map_height)
        light = resample_latlong(light, field.map_height)
    return light


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help=SUMMARIES["render"],
        description="Render a stored reflectance field under each light (a lat-long HDR map, or a "
                    "folder of them) and write OUT/<light stem>.exr.")
    p.add_argument("field", type=Path, metavar="FIELD", help="field store written by relume fit")
    p.add_argument("--lights", type=Path, required=True, metavar="FILE_OR_DIR",
                   help="lat-long HDR map (EXR/HDR) or a folder of them")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the relit EXRs")
    p.add_argument("--batch", type=positive_int, default=16, metavar="N", help="lights rendered per pass (default %(default)s)")
    p.add_argument("--half", action="store_true", help="write half-float EXRs (default float)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``relume render``."""
    from pipeline.fieldstore import load_field
    from stages.relight import relighter

    field, _ = load_field(args.field)
    files = light_files(args.lights)
    stems = sorted(files)
    args.out.mkdir(parents=True, exist_ok=True)
    pixel_type = "half" if args.half else "float"
    relight = relighter(field, batch=args.batch)
    with tqdm(total=len(stems), desc="render", unit="frame", disable=args.quiet,
              dynamic_ncols=True) as bar:
        for start in range(0, len(stems), args.batch):
            batch = stems[start:start + args.batch]
            lights = np.stack([_light_for(field, files[s]) for s in batch])
            relit = relight(lights)
            for stem, image in zip(batch, relit):
                write_image(args.out / f"{stem}.exr", image, pixel_type=pixel_type)
            bar.update(len(batch))
    say([f"rendered {len(stems)} frame(s) of {field.width}x{field.height} into {args.out}"],
        quiet=args.quiet)
    return 0
