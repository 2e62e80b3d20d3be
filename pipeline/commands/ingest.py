"""``relume ingest CONFIG``: the cron job. New captures -> capture stages -> pairs -> refined field.

Runs ``ingest`` through ``pair`` on whatever arrived, and ``fit`` in refine mode: the
field is refitted (progressive refinement, starting from the current field) only
when at least ``fit.refine_min_new_pairs`` new usable pairs arrived. Overlapping runs
(a slow ingest still going when cron starts the next) serialise on the work
directory's lock; one that cannot get it within ``ingest.lock_timeout`` logs that
and exits 0, so cron sends no mail for it.
"""

from __future__ import annotations

import argparse
import logging

from pipeline.commands import SUMMARIES
from pipeline.commands.run import add_progress_flag, print_outcome, run_pipeline
from pipeline.config import Config, load_config
from pipeline.graph import select
from pipeline.locks import LockBusy

log = logging.getLogger(__name__)

INGEST_STAGES = ("ingest", "fit")  # first and last stage of an ingest pass


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "ingest", help=SUMMARIES["ingest"],
        description="Scan the inbox for complete new captures (settled, not temporary, not "
                    "duplicates), run the capture stages on them, re-pair, and refine the field "
                    "when enough new usable pairs arrived. Safe to run every few minutes.")
    parser.add_argument("config", help="site config (YAML)")
    parser.add_argument("--retry-failed", action="store_true", help="retry items that failed before")
    add_progress_flag(parser)
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    outcome = ingest_once(config, command=f"ingest {args.config}", retry_failed=args.retry_failed,
                          progress=not (args.no_progress or args.quiet))
    if outcome is not None:
        print_outcome(outcome, args)
    return 0


def ingest_once(config: Config, *, command: str, retry_failed: bool = False, progress: bool = True):
    """One ingest pass; None when another process held the lock for too long."""
    try:
        return run_pipeline(config, select(*INGEST_STAGES), command=command,
                            retry_failed=retry_failed, progress=progress, refine_only=True)
    except LockBusy as exc:
        log.warning("ingest skipped: %s", exc)
        return None
