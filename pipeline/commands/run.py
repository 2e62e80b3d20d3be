"""``relume run CONFIG``: take every capture through the stage graph (or a part of it).

:func:`run_pipeline` is the one way a command executes stages (``run``, ``ingest`` and
``watch`` use it): it takes the work directory's pipeline lock, records the run with
its resolved config in the catalog, adds a per-run log file, runs the selected stages
and records how the run ended.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from pipeline.catalog import Catalog
from pipeline.commands import SUMMARIES, add_json_flag
from pipeline.config import Config, load_config
from pipeline.graph import STAGE_NAMES, Stage, run_stages, select
from pipeline.jit import BackgroundWarmUp, compile_notice
from pipeline.locks import exclusive_lock
from pipeline.logs import FILE_ONLY
from pipeline.runners import RunContext, StageSummary
from pipeline.workdir import WorkDir

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunOutcome:
    """What a finished run did."""

    run_id: int
    log_path: Path
    summaries: list[StageSummary]
    workdir: WorkDir

    @property
    def n_failed(self) -> int:
        return sum(s.failed for s in self.summaries)

    def outputs(self) -> dict[str, Path]:
        """What the stages point a user at, by label; only files and folders that exist."""
        return {label: Path(path) for s in self.summaries for label, path in s.outputs.items()
                if Path(path).exists()}

    def lines(self) -> list[str]:
        """The run's report as text: one line per stage, failures, outputs, the log file."""
        return [s.line() for s in self.summaries] + self.footer() + [f"log: {self.log_path}"]

    def footer(self) -> list[str]:
        """The report's lines after the stages' own: failures, where the outputs are."""
        lines = []
        if self.n_failed:
            lines.append(f"{self.n_failed} item(s) failed; `relume status CONFIG` lists them with "
                         "reasons")
        return lines + [f"{label}: {path}" for label, path in self.outputs().items()]

    def as_dict(self) -> dict:
        """The run's report as JSON-able data (``relume run --json``)."""
        return {"run_id": self.run_id, "log": str(self.log_path), "failed": self.n_failed,
                "stages": [{"stage": s.stage, "done": s.done, "unchanged": s.unchanged,
                            "skipped": s.skipped, "failed": s.failed, "note": s.note,
                            "failures": [{"item": item, "reason": reason}
                                         for item, reason in s.failures]}
                           for s in self.summaries],
                "outputs": {label: str(path) for label, path in self.outputs().items()}}


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "run", help=SUMMARIES["run"],
        description="Take every capture of the site through "
                    f"{' -> '.join(STAGE_NAMES)}. Each stage skips items whose inputs and "
                    "parameters are unchanged, so a rerun (also after kill -9) only does what is "
                    "missing or changed.")
    parser.add_argument("config", help="site config (YAML)")
    parser.add_argument("--from", dest="start", metavar="STAGE", choices=STAGE_NAMES,
                        help="first stage to run")
    parser.add_argument("--to", dest="stop", metavar="STAGE", choices=STAGE_NAMES,
                        help="last stage to run")
    parser.add_argument("--only", metavar="STAGE", choices=STAGE_NAMES, help="run this stage only")
    parser.add_argument("--force", action="store_true",
                        help="redo every item of the selected stages, changed or not")
    parser.add_argument("--retry-failed", action="store_true",
                        help="try items that failed before again (otherwise their failure stands)")
    parser.add_argument("--scheduler", metavar="ADDR",
                        help="Dask scheduler address for the fit (overrides fit.scheduler)")
    add_progress_flag(parser)
    add_json_flag(parser)
    parser.set_defaults(func=handle)


def add_progress_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def handle(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    stages = select(args.start, args.stop, args.only)
    outcome = run_pipeline(config, stages, command=_command_line(args), force=args.force,
                           retry_failed=args.retry_failed, scheduler=args.scheduler,
                           progress=not (args.no_progress or args.quiet))
    print_outcome(outcome, args)
    return 0


def _command_line(args: argparse.Namespace) -> str:
    parts = ["run", str(args.config)]
    for flag, value in (("--from", args.start), ("--to", args.stop), ("--only", args.only),
                        ("--scheduler", args.scheduler)):
        if value:
            parts += [flag, value]
    parts += [f for f, on in (("--force", args.force), ("--retry-failed", args.retry_failed)) if on]
    return " ".join(parts)


def run_pipeline(config: Config, stages: list[Stage], *, command: str, force: bool = False,
                 retry_failed: bool = False, scheduler: str | None = None,
                 progress: bool = True, refine_only: bool = False) -> RunOutcome:
    """Run ``stages`` under the pipeline lock, recorded as one run in the catalog.

    Raises
    ------
    LockBusy
        If another run holds the lock longer than ``ingest.lock_timeout``.
    CatalogError, ConfigError, ...
        Whatever stops the run as a whole (item failures are recorded, not raised).
    """
    if config.demo is None and any(s.name == "ingest" for s in stages):
        from pipeline.runners.ingest import check_inbox

        check_inbox(config)  # before the work folder, its catalog and a run record exist
    workdir = WorkDir(config.paths.work)
    workdir.ensure()
    _quiet_dask()
    with exclusive_lock(workdir.lock, config.ingest.lock_timeout.total_seconds()), \
            Catalog.open(workdir.catalog) as catalog:
        if catalog.mark_interrupted_runs():
            log.info("an earlier run was interrupted; resuming where it stopped")
        stale = workdir.remove_stale_temporaries()
        if stale:
            log.info("removed %d temporary file(s) left by an interrupted run", stale)
        run_id = catalog.start_run(command, config.resolved())
        log_path = workdir.log(run_id)
        catalog.set_run_log(run_id, str(log_path))
        # the paper's kernel fit (fit.model: kernels, and the report's comparison) compiles
        # on the other core while the early stages run
        wants_kernels = any(s.name in ("fit", "export") for s in stages)
        ctx = RunContext(config=config, workdir=workdir, catalog=catalog, run_id=run_id,
                         force=force, retry_failed=retry_failed,
                         scheduler=scheduler or config.fit.scheduler, progress=progress,
                         refine_only=refine_only)
        background = BackgroundWarmUp(ctx.params.kernels) if wants_kernels else None
        ctx.background_warm_up = background
        with run_log(log_path), (background or contextlib.nullcontext()):
            log.info("run %d: %s (site %s, work %s)", run_id, command, config.site.name,
                     workdir.root)
            try:
                with compile_notice():
                    summaries = run_stages(ctx, stages)
            except KeyboardInterrupt:
                log.warning("run %d interrupted; a rerun resumes where it stopped", run_id,
                            extra=FILE_ONLY)  # the console's one line is the CLI's
                catalog.finish_run(run_id, "interrupted")
                raise
            except BaseException as exc:
                catalog.finish_run(run_id, "failed", f"{type(exc).__name__}: {exc}")
                raise
            outcome = RunOutcome(run_id=run_id, log_path=log_path, summaries=summaries,
                                 workdir=workdir)
            # run_stages logged each stage's line; the console shows the report on stdout
            for line in outcome.footer():
                log.info(line, extra=FILE_ONLY)
            catalog.finish_run(run_id, "done",
                               f"{outcome.n_failed} item(s) failed" if outcome.n_failed else None)
    return outcome


def _quiet_dask() -> None:
    """Dask's INFO messages (every worker start and stop) only in verbose mode."""
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        import distributed  # noqa: F401  (its import installs dask's logging levels; then ours)

        logging.getLogger("distributed").setLevel(logging.WARNING)


@contextlib.contextmanager
def run_log(path: Path) -> Iterator[None]:
    """Copy the block's log records, INFO and up whatever the console shows, into ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8", errors="backslashreplace")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    console_level = root.level
    consoles = {h: h.level for h in root.handlers}
    for h in consoles:  # the console keeps showing what -q / -v asked for
        h.setLevel(max(h.level, console_level))
    root.setLevel(min(console_level, logging.INFO))
    root.addHandler(handler)
    try:
        yield
    finally:
        root.removeHandler(handler)
        handler.close()
        root.setLevel(console_level)
        for h, level in consoles.items():
            h.setLevel(level)


def print_outcome(outcome: RunOutcome, args: argparse.Namespace) -> None:
    """The CLI's report of a run on stdout: JSON with ``--json``, nothing under ``-q``.

    The run's log file has the same lines in any case.
    """
    if getattr(args, "json", False):
        print(json.dumps(outcome.as_dict()))
    elif not args.quiet:
        print("\n".join(outcome.lines()))
