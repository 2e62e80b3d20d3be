"""``relume render``: relight a stored field under lat-long maps (paper §7; issue 2 item 10).

Writes one relit EXR per light, named with the light's stem, rendering the lights
in batches through :func:`stages.relight.relighter` (either model; the field is read once per
batch). A light of another size than the field's map is resampled to it with its
energy preserved (:func:`stages.latlong.resample_latlong`). ``--probe`` takes new
chrome-sphere photographs instead of maps: each is unwrapped and filled with the
site's probe calibration (``--config``; :func:`pipeline.runners.unwrap.probe_photo_reader`).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.commands import SUMMARIES
from pipeline.commands.fit import hdr_files
from pipeline.captures import capture_stem, is_sidecar
from pipeline.errors import ConfigError, ImageFileError
from pipeline.imageio import HDR_SUFFIXES, read_hdr_stack, write_image
from pipeline.logs import say

log = logging.getLogger(__name__)


def light_files(path: Path, option: str = "--lights") -> dict[str, Path]:
    """One HDR file, or the HDR files of a folder, by stem."""
    if path.is_dir():
        found = hdr_files(path, option.lstrip("-"))
        if not found:
            raise ImageFileError(f"{option} {path}: no EXR/HDR files in this folder")
        return found
    if not path.is_file():
        raise ImageFileError(f"{option} {path}: no such file or directory")
    if path.suffix.lower() not in HDR_SUFFIXES and not (option == "--probe" and is_sidecar(path)):
        raise ImageFileError(f"{option} {path}: expected an HDR image (.exr or .hdr)")
    return {capture_stem(path): path}


def _light_for(field, path: Path, probe=None) -> np.ndarray:
    """One light read and checked (``probe``: a sphere photo -> lat-long reader), resampled to
    the field's map size if it differs."""
    from stages.latlong import resample_latlong

    light = read_hdr_stack([path], "lights", latlong=True)[0] if probe is None else probe(path)
    if light.shape[0] != field.map_height:
        log.info("%s: resampling %dx%d to the field's %dx%d map (energy kept)", path.name,
                 light.shape[1], light.shape[0], field.map_width, field.map_height)
        light = resample_latlong(light, field.map_height)
    return light


def register(subparsers) -> None:
    from pipeline.commands.params import add_param_flags
    from stages.relight import RenderParams

    p = subparsers.add_parser(
        "render", help=SUMMARIES["render"],
        description="Render a stored reflectance field under each light (a lat-long HDR map, or a "
                    "folder of them) and write OUT/<light stem>.exr.")
    p.add_argument("field", type=Path, metavar="FIELD", help="field store written by relume fit")
    given = p.add_mutually_exclusive_group(required=True)
    given.add_argument("--lights", type=Path, metavar="FILE_OR_DIR",
                       help="lat-long HDR map (EXR/HDR) or a folder of them")
    given.add_argument("--probe", type=Path, metavar="FILE_OR_DIR",
                       help="new chrome-sphere photo(s) of the site's probe (HDR or bracket sidecar), "
                            "unwrapped and filled with the site's calibration (needs --config)")
    p.add_argument("--config", type=Path, metavar="SITE_YAML", help="site config for --probe")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the relit EXRs")
    add_param_flags(p, RenderParams, aliases={"batch_size": ("--batch",)})
    p.add_argument("--half", action="store_true", help="write half-float EXRs (default float)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``relume render``."""
    from pipeline.commands.params import given_params
    from pipeline.fieldstore import load_field
    from stages.relight import RenderParams, relighter

    probe = None
    if args.probe is not None:
        if args.config is None:
            raise ConfigError("--probe needs --config SITE_YAML: the site whose probe calibration "
                              "unwraps the photos")
        from pipeline.config import load_config
        from pipeline.runners.unwrap import probe_photo_reader

        probe = probe_photo_reader(load_config(args.config))
    field, _ = load_field(args.field)
    files = light_files(args.lights, "--lights") if probe is None else light_files(args.probe, "--probe")
    stems = sorted(files)
    args.out.mkdir(parents=True, exist_ok=True)
    pixel_type = "half" if args.half else "float"
    batch = given_params(RenderParams, args).batch_size
    relight = relighter(field, batch=batch)
    with tqdm(total=len(stems), desc="render", unit="frame", disable=args.quiet,
              dynamic_ncols=True) as bar:
        for start in range(0, len(stems), batch):
            chunk = stems[start:start + batch]
            lights = np.stack([_light_for(field, files[s], probe) for s in chunk])
            relit = relight(lights)
            for stem, image in zip(chunk, relit):
                write_image(args.out / f"{stem}.exr", image, pixel_type=pixel_type)
            bar.update(len(chunk))
    say([f"rendered {len(stems)} frame(s) of {field.width}x{field.height} into {args.out}"],
        quiet=args.quiet)
    return 0
