"""``relume bench NAME``: run a benchmark and print its table (medians, ratios, peak memory)."""

from __future__ import annotations

import argparse
import importlib

from pipeline.commands import SUMMARIES

BENCH_MODULES = ("fit", "scale", "render", "capture", "hdr", "unwrap", "cli")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench", help=SUMMARIES["bench"],
        description="Benchmarks print speed side by side with the named baseline and the "
                    "error of each setting; medians of several runs and peak memory.")
    sub = parser.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name in BENCH_MODULES:
        importlib.import_module(f"pipeline.bench.{name}").register(sub)
