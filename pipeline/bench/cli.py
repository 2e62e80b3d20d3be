"""``relume bench cli``: start-up time of the command line, each command in a fresh process.

Rows: ``python -c pass`` (the interpreter's own start, the floor), ``relume --help`` and
``relume --version`` (no subcommand module imported), ``relume status --help`` and
``relume run --help`` (the module of that subcommand only), and the baseline ``every
subcommand``: the parser with every subcommand module imported, as ``relume --help``
built it before the subcommands were loaded lazily. Each command runs ``--repeats``
times as a subprocess of this interpreter (``python -m pipeline.cli ...``, the same
imports as the ``relume`` script); times are wall-clock medians, min and max, in ms.
On a shared machine the spread shows the load.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

from pipeline.bench import description
from pipeline.commands.fit import positive_int

#: (label, arguments after the interpreter) of each row.
COMMANDS = (
    ("python -c pass", ["-c", "pass"]),
    ("relume --help", ["-m", "pipeline.cli", "--help"]),
    ("relume --version", ["-m", "pipeline.cli", "--version"]),
    ("relume status --help", ["-m", "pipeline.cli", "status", "--help"]),
    ("relume run --help", ["-m", "pipeline.cli", "run", "--help"]),
    ("every subcommand (baseline)", ["-c", "from pipeline.cli import build_parser; build_parser()"]),
)


def time_command(args: list[str], repeats: int) -> list[float]:
    """Wall times (ms) of ``repeats`` runs of ``python ARGS`` (output discarded, must exit 0)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run([sys.executable, *args], check=True, stdout=subprocess.DEVNULL)
        times.append(1e3 * (time.perf_counter() - start))
    return times


def run(repeats: int) -> list[dict]:
    """One row per command: label, median/min/max ms."""
    rows = []
    for label, args in COMMANDS:
        times = time_command(args, repeats)
        rows.append({"command": label, "median_ms": statistics.median(times),
                     "min_ms": min(times), "max_ms": max(times)})
    return rows


def format_rows(rows: list[dict]) -> str:
    """The table, one line per row."""
    lines = [f"{'command':<30}{'median_ms':>10}{'min_ms':>9}{'max_ms':>9}"]
    lines += [f"{r['command']:<30}{r['median_ms']:>10.0f}{r['min_ms']:>9.0f}{r['max_ms']:>9.0f}"
              for r in rows]
    return "\n".join(lines)


def _handler(args: argparse.Namespace) -> int:
    print(format_rows(run(args.repeats)))
    return 0


def register(subparsers) -> None:
    """Add ``relume bench cli [--repeats N]``."""
    parser = subparsers.add_parser("cli", help="start-up time of relume --help and subcommands",
                                   description=description(__doc__))
    parser.add_argument("--repeats", type=positive_int, default=7, metavar="N",
                        help="runs of each command (default %(default)s)")
    parser.set_defaults(func=_handler)
