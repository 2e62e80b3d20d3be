"""The ``relume`` command line: one subcommand module per verb under ``pipeline/commands``.

Each module named in ``pipeline.commands.SUMMARIES`` exposes ``register(subparsers)``,
which adds its parser and sets ``func(args) -> int`` as the handler. Only the module
of the subcommand being run is imported (``relume --help`` lists the others by their
summaries), so start-up does not pay for numba, scipy or matplotlib unless the
subcommand needs them; ``relume bench cli`` measures it.

The global options (``-q``, ``-v``, ``--debug``) are accepted before and after the
subcommand. Before the subcommand runs, the program's threading policy is applied
(:func:`stages.threads.apply_policy`: BLAS on one thread). Errors of the project (``RelumeError``) print as one line and exit 1
(``--debug`` shows the traceback); Ctrl-C prints one line and exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable

from pipeline.commands import SUMMARIES
from pipeline.logs import configure_logging
from stages.errors import RelumeError
from stages.threads import apply_policy

#: Every subcommand, in the order ``relume --help`` lists them.
COMMANDS = tuple(SUMMARIES)
#: Exit code after Ctrl-C (128 + SIGINT), as shells report it.
EXIT_INTERRUPTED = 130


def build_parser(commands: Iterable[str] = COMMANDS) -> argparse.ArgumentParser:
    """The top-level parser; the subcommands in ``commands`` get their full parsers.

    The others are only listed (name and summary), without importing their modules.
    """
    parser = argparse.ArgumentParser(
        prog="relume",
        description="Relight outdoor scenes from time-lapse captures "
                    "(progressively-refined reflectance functions, Matusik et al. 2004).")
    parser.add_argument("--version", action=_VersionAction, help="print relume's version and exit")
    add_global_options(parser, suppress=False)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    full = set(commands)
    for name, summary in SUMMARIES.items():
        if name in full:
            importlib.import_module(f"pipeline.commands.{name}").register(sub)
        else:
            sub.add_parser(name, help=summary)
    for subparser in sub.choices.values():
        _add_global_options_below(subparser)
    return parser


def add_global_options(parser: argparse.ArgumentParser, *, suppress: bool) -> None:
    """``-q``/``-v``/``--debug`` on ``parser``; ``suppress``: no defaults (a subcommand's copy)."""
    default = {"default": argparse.SUPPRESS} if suppress else {}
    verbosity = parser.add_mutually_exclusive_group()
    verbosity.add_argument("-q", "--quiet", action="store_true", **default,
                           help="only warnings and errors (no progress bars, no summaries)")
    verbosity.add_argument("-v", "--verbose", action="store_true", **default,
                           help="debug-level log messages")
    parser.add_argument("--debug", action="store_true", **default, help="show tracebacks on errors")


def _add_global_options_below(parser: argparse.ArgumentParser) -> None:
    """The global options on a subcommand's parser and on its own subcommands (``bench NAME``)."""
    add_global_options(parser, suppress=True)
    for action in parser._actions:  # argparse has no public accessor for a parser's subcommands
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _add_global_options_below(child)


class _VersionAction(argparse.Action):
    """``--version``: looks the version up only when asked (importlib.metadata costs start-up time)."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"relume {package_version()}")
        parser.exit()


def package_version() -> str:
    """The installed relume distribution's version."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("relume")
    except PackageNotFoundError:
        return "(version unknown: the relume package is not installed)"


def _command_of(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is not an option), if any."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``relume`` console script; returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    try:
        command = _command_of(argv)
        parser = build_parser([command] if command in SUMMARIES else [])
        args = parser.parse_args(argv)
        if args.quiet and args.verbose:
            parser.error("-q/--quiet and -v/--verbose: give one of them")
        configure_logging(args.quiet, args.verbose)
        apply_policy()  # BLAS on one thread inside numba's and Dask's work (stages.threads)
        return int(args.func(args) or 0)
    except RelumeError as exc:
        if debug:
            raise
        print(f"relume: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("relume: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
