"""``relume watch CONFIG``: ``relume ingest`` in a polling loop until SIGINT/SIGTERM.

Every ``ingest.watch_interval`` it runs one ingest pass. A signal during the wait ends
the loop at once; a signal during a pass interrupts it, which is safe (every stage
commits item by item and the next pass resumes), and the command exits 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from pipeline.commands import SUMMARIES
from pipeline.commands.ingest import ingest_once
from pipeline.commands.run import add_progress_flag
from pipeline.config import load_config

log = logging.getLogger(__name__)


class _Stop(KeyboardInterrupt):
    """Raised by the signal handler to leave a pass (not an Exception: nothing catches it;
    a KeyboardInterrupt, so the run is recorded as interrupted)."""


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "watch", help=SUMMARIES["watch"],
        description="Poll the inbox every ingest.watch_interval and run an ingest pass; stops "
                    "cleanly on Ctrl-C or SIGTERM.")
    parser.add_argument("config", help="site config (YAML)")
    parser.add_argument("--passes", type=int, default=None, metavar="N",
                        help="stop after N passes (default: run until stopped)")
    add_progress_flag(parser)
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    interval = config.ingest.watch_interval.total_seconds()
    stop = threading.Event()
    in_pass = threading.Event()

    def on_signal(signum, _frame):
        log.info("watch: %s received, stopping", signal.Signals(signum).name)
        stop.set()
        if in_pass.is_set():
            raise _Stop

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    passes = 0
    try:
        while not stop.is_set():
            in_pass.set()
            try:
                outcome = ingest_once(config, command=f"watch {args.config}",
                                      progress=not (args.no_progress or args.quiet))
            except _Stop:
                break
            finally:
                in_pass.clear()
            passes += 1
            if outcome is not None:
                log.info("watch: pass %d: %s", passes, "; ".join(s.line() for s in outcome.summaries))
            if args.passes is not None and passes >= args.passes:
                break
            stop.wait(interval)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    log.info("watch: stopped after %d pass(es)", passes)
    return 0
