"""``relume export``: relit sequences as EXR frames, a tone-mapped H.264 MP4 and a contact sheet.

Sources of a sequence (one of):

- ``--bars``: a bar of light sliding across the sky (paper Figures 6 and 9), rendered from FIELD;
- ``--paper-bars``: the paper's preset (a vertical bar 100/1024 of the map wide);
- ``--rotate MAP``: a shipped map (city, courtyard, forest, sunset) or an EXR turned in azimuth;
- ``--lights FILE_OR_DIR``: lat-long maps from files, in name order (e.g. the captured skies);
- ``--frames DIR``: already-rendered EXR frames (no field needed), in name order.

Frames are rendered in batches (the field is read once per batch) and streamed to disk.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from pipeline.commands import SUMMARIES
from pipeline.errors import ImageFileError
from pipeline.export import export_sequence
from pipeline.imageio import HDR_SUFFIXES, load_light, read_image
from pipeline.logs import say
from pipeline.shipped import SHIPPED_MAPS, shipped_map
from stages.errors import InputError

log = logging.getLogger(__name__)

def parse_size(text: str) -> tuple[int, int]:
    """``"WIDTHxHEIGHT"`` -> (width, height)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 1280x720, got {text!r}") from exc
    return w, h


def register(subparsers) -> None:
    from pipeline.commands.params import add_param_flags
    from stages.relight import RenderParams
    from stages.video import VideoParams

    p = subparsers.add_parser(
        "export", help=SUMMARIES["export"],
        description="Render a relit sequence from a field (--bars, --paper-bars, --rotate, --lights) "
                    "or take rendered EXR frames (--frames), and write EXR frames, a tone-mapped "
                    "H.264 MP4 and a PNG contact sheet.")
    p.add_argument("--field", type=Path, metavar="FIELD", help="field store written by relume fit")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bars", action="store_true", help="a sliding bar (see --orientation ...)")
    src.add_argument("--paper-bars", action="store_true", help="the paper's vertical bar sweep")
    src.add_argument("--rotate", metavar="MAP", help="shipped map name or EXR path, turned in azimuth")
    src.add_argument("--lights", type=Path, metavar="FILE_OR_DIR", help="lat-long maps from files")
    src.add_argument("--frames", type=Path, metavar="DIR", help="already-rendered EXR frames")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--config", type=Path, metavar="SITE_YAML",
                   help="take the video settings (export: fps, crf, operator, exposure) and the "
                        "render batch size from this site config; flags given here override them")
    p.add_argument("--name", help="sequence name (file names); default from the source")
    bars = p.add_argument_group("bars")
    bars.add_argument("--orientation", choices=("vertical", "horizontal"), default="vertical",
                      help="direction the bar slides in (default %(default)s)")
    bars.add_argument("--positions", type=int, default=64,
                      help="bar positions (frames) (default %(default)s)")
    bars.add_argument("--width-deg", type=float, help="bar width in degrees (default: the paper's)")
    bars.add_argument("--value", type=float, default=1.0,
                      help="radiance inside the bar (default %(default)s)")
    bars.add_argument("--soft-edge", type=float, default=0.0, metavar="PX",
                      help="edge ramp width (default %(default)s)")
    p.add_argument("--steps", type=int, default=32,
                   help="rotation steps for --rotate (default %(default)s)")
    p.add_argument("--scale", type=float, default=1.0,
                   help="radiance multiplier for --rotate/--lights (default %(default)s)")
    video = p.add_argument_group("video (the export config section, stages.video.VideoParams)")
    add_param_flags(video, VideoParams)
    video.add_argument("--size", type=parse_size, metavar="WxH", help="scale frames to this size")
    p.add_argument("--no-exr", action="store_true", help="no EXR frames")
    p.add_argument("--no-mp4", action="store_true", help="no MP4")
    p.add_argument("--no-contact", action="store_true", help="no contact sheet")
    p.add_argument("--half", action="store_true", help="half-float EXR frames (default float)")
    add_param_flags(p, RenderParams, aliases={"batch_size": ("--batch",)})
    p.set_defaults(func=run)


def _hdr_files(path: Path, option: str) -> list[Path]:
    if path.is_dir():
        files = sorted(f for f in path.iterdir() if f.suffix.lower() in HDR_SUFFIXES
                       and not f.name.startswith("."))
        if not files:
            raise ImageFileError(f"{option} {path}: no EXR/HDR files in this folder")
        return files
    if not path.is_file():
        raise ImageFileError(f"{option} {path}: no such file or directory")
    return [path]


def _map_path(name: str) -> Path:
    if name in SHIPPED_MAPS:
        return shipped_map(name)
    path = Path(name)
    if not path.is_file():
        raise ImageFileError(f"--rotate {name}: neither a shipped map ({', '.join(SHIPPED_MAPS)}) nor a file")
    return path


def _light_source(args: argparse.Namespace, map_height: int):
    """(name, n_frames, lights(indices) -> (B, h, 2h, 3)) of the chosen source."""
    from stages import lights as L

    if args.bars or args.paper_bars:
        if args.paper_bars:
            def make(idx):
                return L.paper_bar_sweep(map_height, positions=args.positions, frames=idx)
            L.paper_bar_sweep(map_height, positions=args.positions, frames=[0])  # validate now
        else:
            def make(idx):
                return L.sliding_bars(map_height, orientation=args.orientation,
                                      width_deg=args.width_deg, positions=args.positions,
                                      value=args.value, soft_edge_px=args.soft_edge, frames=idx)
            make([0])
        return "bars", args.positions, make
    if args.rotate is not None:
        if args.steps < 1:
            raise InputError(f"--steps: expected >= 1, got {args.steps}")
        path = _map_path(args.rotate)
        base = args.scale * load_light(path, map_height)

        def make(idx):
            return np.stack([L.rotate_azimuth(base, 360.0 * k / args.steps) for k in idx])
        return f"{path.stem}_rotation", args.steps, make
    files = _hdr_files(args.lights, "--lights")

    def make(idx):
        return np.stack([args.scale * load_light(files[k], map_height) for k in idx])
    return (args.lights.stem if args.lights.is_dir() else files[0].stem), len(files), make


def _site_params(config: Path | None):
    """(VideoParams, RenderParams) of the site config ``config`` (its ``export`` and ``render``
    sections), or (None, None) for the parameters' own defaults."""
    if config is None:
        return None, None
    from pipeline.config import load_config

    site = load_config(config)
    return site.export.params(), site.render.params()


def run(args: argparse.Namespace) -> int:
    """Handler of ``relume export``."""
    from pipeline.commands.params import given_params
    from stages.relight import RenderParams
    from stages.video import VideoParams

    video, render_params = _site_params(args.config)
    video = given_params(VideoParams, args, base=video)
    batch = given_params(RenderParams, args, base=render_params).batch_size
    if args.frames is not None:
        files = _hdr_files(args.frames, "--frames")
        name = args.name or args.frames.name

        def render(idx):
            return np.stack([read_image(files[k])[0] for k in idx])
        n = len(files)
    else:
        if args.field is None:
            raise InputError("--field: required to render --bars, --paper-bars, --rotate or --lights")
        from pipeline.fieldstore import load_field
        from stages.relight import relighter

        field, _ = load_field(args.field)
        source, n, make = _light_source(args, field.map_height)
        name = args.name or source
        relight = relighter(field)

        def render(idx):
            return relight(make(idx))
    result = export_sequence(render, args.out, name=name, n_frames=n, batch_size=batch,
                             fps=video.fps, crf=video.crf, size=args.size, operator=video.operator,
                             exposure=video.exposure, exr=not args.no_exr, mp4=not args.no_mp4,
                             contact=not args.no_contact,
                             exr_pixel_type="half" if args.half else "float")
    written = [str(result[k]) for k in ("mp4", "contact") if k in result]
    if "exr" in result:
        written.append(f"{len(result['exr'])} EXR frames in {result['exr'][0].parent}")
    say([f"exported {name}: {n} frames, exposure {result['exposure']:.4g}; " + "; ".join(written)],
        quiet=args.quiet)
    return 0
