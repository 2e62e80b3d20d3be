"""The ``relume`` command line: one subcommand module per verb under ``pipeline/commands``.

Each module in :data:`COMMAND_MODULES` exposes ``register(subparsers)``, which adds
its parser and sets ``func(args) -> int`` as the handler. Errors of the project
(:class:`~stages.errors.RelumeError`) print as one line and exit 1; ``--debug``
shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from stages.errors import RelumeError

COMMAND_MODULES = (
    "run", "ingest", "watch", "status", "calibrate", "fit", "render", "export", "report", "bench", "capture",
)

log = logging.getLogger("relume")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every available subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="relume",
        description="Relight outdoor scenes from time-lapse captures "
                    "(progressively-refined reflectance functions, Matusik et al. 2004).",
    )
    verbosity = parser.add_mutually_exclusive_group()
    verbosity.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    verbosity.add_argument("-v", "--verbose", action="store_true", help="debug-level log messages")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"pipeline.commands.{name}").register(sub)
    return parser


def configure_logging(quiet: bool, verbose: bool) -> None:
    """One logging setup for the whole program (stderr; run logs add a file handler)."""
    level = logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``relume`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.quiet, args.verbose)
    try:
        return int(args.func(args) or 0)
    except RelumeError as exc:
        if args.debug:
            raise
        print(f"relume: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("relume: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
