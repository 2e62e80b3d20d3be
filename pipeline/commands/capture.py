"""``relume capture CONFIG --camera sky|city``: HDR brackets from an OAK camera into the camera's inbox.

Reads the camera's ``cameras.<camera>.capture`` block of the site config
(:class:`pipeline.capture.settings.CaptureSettings`); frames go to ``capture.output``
or, by default, the camera's inbox folder (``cameras.<camera>.folder``, default
``<paths.inbox>/<camera>``). ``--once`` takes one bracket (for cron); otherwise it
captures at the cadence until interrupted. ``--source files --files DIR`` replays
image files instead of a camera (dry runs).
"""

from __future__ import annotations

import argparse
import functools
import logging
import signal
from pathlib import Path

from pipeline.commands import SUMMARIES
from pipeline.errors import ConfigError

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "capture", help=SUMMARIES["capture"],
        description="Capture HDR exposure brackets (manual exposure and ISO, white balance fixed) "
                    "from an OAK camera at the configured cadence and window, writing each "
                    "bracket's frames and then its .bracket.json sidecar into the camera's inbox.")
    parser.add_argument("config", type=Path, help="site config (YAML)")
    parser.add_argument("--camera", required=True, choices=("sky", "city"), help="which camera this is")
    parser.add_argument("--once", action="store_true",
                        help="take one bracket now (if inside the window) and exit; for cron")
    parser.add_argument("--source", choices=("oak", "files"), default="oak",
                        help="oak: the camera (default); files: replay images from --files")
    parser.add_argument("--files", type=Path, metavar="DIR",
                        help="folder of images replayed by --source files")
    parser.add_argument("--brackets", type=int, metavar="N",
                        help="stop after N brackets (default: run until interrupted)")
    parser.set_defaults(func=run_capture)


def run_capture(args: argparse.Namespace) -> int:
    """Handler of ``relume capture``; returns the exit code."""
    from pipeline.capture.runner import CaptureRunner
    from pipeline.config import load_config

    if args.source == "files" and args.files is None:
        raise ConfigError("--source files needs --files DIR (the folder of images to replay)")
    if args.source == "oak" and args.files is not None:
        raise ConfigError("--files is only used with --source files")
    if args.brackets is not None and args.brackets < 1:
        raise ConfigError(f"--brackets: expected a positive count, got {args.brackets}")
    config = load_config(args.config)
    camera = getattr(config.cameras, args.camera)
    settings = camera.capture
    if settings is None:
        raise ConfigError(f"{args.config}: cameras.{args.camera}.capture: missing; relume capture needs "
                          f"this camera's OAK capture settings")
    inbox = config.camera_folder(args.camera)
    output = settings.output if settings.output is not None else inbox
    if not output.is_relative_to(inbox):
        log.warning("capture %s: output %s is outside the camera's inbox folder %s; relume ingest "
                    "will not see these brackets", args.camera, output, inbox)
    runner = CaptureRunner(settings, args.camera, output, functools.partial(_open_source, args, settings),
                           site=(config.site.latitude_deg, config.site.longitude_deg), zone=camera.timezone)
    if args.once:
        return 0 if runner.once() else 1
    previous = signal.signal(signal.SIGTERM, _stop)  # systemd stops with SIGTERM: close the device
    try:
        stats = runner.run(brackets=args.brackets)
    finally:
        signal.signal(signal.SIGTERM, previous)
    log.info("capture %s: %d brackets written, %d failed, %d reconnects", args.camera, stats.ok,
             stats.failed, stats.reconnects)
    return 0 if stats.ok or not stats.failed else 1


def _stop(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _open_source(args: argparse.Namespace, settings):
    if args.source == "files":
        from pipeline.capture.sources import FileSource

        return FileSource(args.files)
    from pipeline.capture.oak import OakSource

    return OakSource(settings)
