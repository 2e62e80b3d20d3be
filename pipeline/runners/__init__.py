"""Stage runners: the I/O around each pure stage function, one module per stage.

The contract every runner module follows: it exposes ``run(ctx: RunContext) -> StageSummary``,
is declared once in :data:`pipeline.graph.GRAPH` (what it reads, what it writes, its
parameter types), reads earlier stages' records only through :func:`upstream` (a stage
its declaration does not name is an error) and takes its parameters from
``ctx.params`` (:class:`StageParams`, built once per run from the config). It usually
does its work through :func:`run_items`, which for each :class:`WorkItem` compares the
item's input hash and its parameter hash (the stage's parameters and the item's own,
e.g. its camera's settings) with the catalog's record and

- skips the item when both are unchanged and its output still exists (or it failed
  before and ``--retry-failed`` was not given: the failure stays recorded); an output
  folder (a field store) must also still have the digest recorded for it, else the run
  stops and says so (:func:`check_output`);
- otherwise calls ``process(item)``, which reads the inputs, calls the stage function
  and writes the outputs atomically, and returns an :class:`ItemResult`; the result
  (status, hashes, output path and hash, values, and the runner's own catalog rows via
  ``ItemResult.commit``) is recorded in ONE catalog transaction, so a kill between
  writing the output and recording it only means the item is redone, identically.

A failing item (any exception but an interrupt) is recorded as ``failed`` with its
reason and the batch goes on.
"""

from __future__ import annotations

import errno
import json
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from pipeline.catalog import Catalog, StageRecord
from pipeline.errors import GraphError
from pipeline.schema import Config
from pipeline.digests import file_digest, text_digest, tree_digest
from pipeline.jsonable import jsonable
from pipeline.workdir import WorkDir
from stages.classify import ClassifyThresholds
from stages.errors import RelumeError
from stages.fit import FitParams
from stages.fit.transport import KernelTransport
from stages.hdr import BracketParams
from stages.pair import PairParams
from stages.relight import RenderParams
from stages.smooth import SmoothParams
from stages.smooth.transport import SmoothTransport
from stages.transport import models
from stages.unwrap_detect import DetectParams
from stages.video import VideoParams

log = logging.getLogger(__name__)

#: OS errors that stop a run instead of failing one item: no space, quota, read-only disk.
_STOP_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)


@dataclass(frozen=True)
class StageParams:
    """Every stage's parameters as their own types, built once per run from the config.

    Attributes
    ----------
    bracket : camera name -> :class:`~stages.hdr.BracketParams` (hdr)
    detect : :class:`~stages.unwrap_detect.DetectParams` (unwrap)
    classify : :class:`~stages.classify.ClassifyThresholds`
    pair : :class:`~stages.pair.PairParams`
    model : ``fit.model``, the name of the transport model fitted
    fits : every registered transport model's parameters by its name, each from the
        model's config section (:attr:`stages.transport.TransportModel.config_section`)
    render : :class:`~stages.relight.RenderParams`
    video : :class:`~stages.video.VideoParams` (export)
    """

    bracket: dict[str, BracketParams]
    detect: DetectParams
    classify: ClassifyThresholds
    pair: PairParams
    model: str
    fits: dict[str, Any]
    render: RenderParams
    video: VideoParams

    @classmethod
    def of(cls, config: Config) -> StageParams:
        """Each config section's ``params()``."""
        return cls(bracket={c: getattr(config.cameras, c).bracket.params() for c in ("sky", "city")},
                   detect=config.probe.detect.params(), classify=config.classify.params(),
                   pair=config.pairing.params(), model=config.fit.model,
                   fits={m.name: _section(config, m.config_section).params()
                         for m in models().values()},
                   render=config.render.params(), video=config.export.params())

    @property
    def fit(self) -> FitParams | SmoothParams:
        """The parameters of the configured fit model."""
        return self.fits[self.model]

    @property
    def kernels(self) -> FitParams:
        """The paper's kernels' parameters (the report's crop study fits them too)."""
        return self.fits[KernelTransport.name]

    @property
    def smooth(self) -> SmoothParams:
        """The smooth model's parameters (the report's crop study compares it)."""
        return self.fits[SmoothTransport.name]


def _section(config: Config, dotted: str) -> Any:
    """The config section at a dotted path such as ``fit.smooth``."""
    for name in dotted.split("."):
        config = getattr(config, name)
    return config


@dataclass
class RunContext:
    """What every runner gets: settings, where to write, the catalog, the run's flags.

    ``params`` is built from ``config`` once, with the context; ``stage`` is the stage
    running now (set by :func:`pipeline.graph.run_stages`), whose declared reads
    :func:`upstream` enforces.
    """

    config: Config
    workdir: WorkDir
    catalog: Catalog
    run_id: int | None
    force: bool = False
    retry_failed: bool = False
    scheduler: str | None = None
    progress: bool = True
    refine_only: bool = False  # ingest/watch: refit only when fit.refine_min_new_pairs new pairs arrived
    #: the fit kernels compiling in a child process since the run started (pipeline.jit)
    background_warm_up: Any = None
    stage: str | None = None
    params: StageParams | None = None  # built from config when not given (a stage's copy shares it)
    #: (path, digest) of the output folders checked against the catalog in this run
    verified: set = field(default_factory=set)

    def __post_init__(self) -> None:
        if self.params is None:
            self.params = StageParams.of(self.config)

    def verify_output(self, stage: str, rec: StageRecord) -> None:
        """:func:`check_output` of a record, once per run for each folder and digest."""
        key = (rec.output_path, rec.output_hash)
        if key not in self.verified:
            check_output(stage, rec)
            self.verified.add(key)

    def verify_field(self) -> None:
        """Refuse the fit stage's field store when it changed since the fit wrote it (the
        render and export stages read it; a run of only those stages checks it here)."""
        rec = self.catalog.stage_record("fit", "field")
        if rec is not None:
            self.verify_output("fit", rec)

    def fit_kernels_ready(self) -> None:
        """Wait for the background compile of the kernel fit, if one is running."""
        if self.background_warm_up is not None:
            self.background_warm_up.wait()


@dataclass(frozen=True)
class WorkItem:
    """One unit of a stage's work: a catalog key, the hash of its inputs, runner data, and the
    item's own parameters beside the stage's (e.g. the settings of its capture's camera)."""

    key: str
    input_hash: str
    payload: Any = None
    params: Any = None


@dataclass(frozen=True)
class ItemResult:
    """What ``process`` produced for one item."""

    output_path: Path | None = None
    values: dict[str, Any] = field(default_factory=dict)
    status: str = "done"
    reason: str | None = None
    commit: Callable[[], None] | None = None


@dataclass
class StageSummary:
    """Counts of one stage's pass over its items."""

    stage: str
    done: int = 0
    unchanged: int = 0
    skipped: int = 0
    failed: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    note: str = ""
    outputs: dict[str, Path] = field(default_factory=dict)  # what a user looks at, by label

    def line(self) -> str:
        text = (f"{self.stage}: {self.done} done, {self.unchanged} unchanged, "
                f"{self.skipped} skipped, {self.failed} failed")
        return f"{text} ({self.note})" if self.note else text


def hash_json(obj: Any) -> str:
    """sha256 of a JSON-able object (dataclasses and pydantic models included) in the one
    JSON form of :func:`pipeline.jsonable.jsonable`, key order fixed."""
    return text_digest(json.dumps(jsonable(obj), sort_keys=True))


def params_hash(params: Any, item: WorkItem) -> str:
    """The hash of what decides ``item``'s output besides its inputs: the stage's parameters
    and the item's own."""
    return hash_json(params if item.params is None else [params, item.params])


def output_digest(path: Path) -> str:
    """The digest recorded for an output: its bytes' for a file, its whole tree's for a
    folder (a field store: :func:`pipeline.digests.tree_digest`)."""
    return tree_digest(path) if path.is_dir() else file_digest(path)


def check_output(stage: str, rec: StageRecord) -> None:
    """Refuse an item's recorded output folder (a field store) that no longer holds what was
    recorded: a file of it changed, was added or removed after the stage wrote it.

    A folder is what users share and download, and its files are written by several
    processes, so it is hashed again before it is trusted (once per run that reaches it);
    output files are only checked to exist, as rehashing every frame on every run would
    cost more than it guards.

    Raises
    ------
    RelumeError
        The folder's digest differs from the catalog's.
    """
    path = None if rec.output_path is None else Path(rec.output_path)
    if path is None or not path.is_dir() or rec.status != "done":
        return
    try:
        changed = output_digest(path) != rec.output_hash
    except OSError as exc:
        raise RelumeError(f"{stage} {rec.item}: {path} cannot be read to check it against the "
                          f"catalog ({exc})") from None
    if changed:
        raise RelumeError(f"{stage} {rec.item}: {path} changed since the {stage} stage wrote it (its "
                          "digest differs from the catalog's record): a file in it was modified, "
                          "added or removed. Remove it (the next run redoes the stage from scratch) "
                          "or restore it")


def is_unchanged(ctx: RunContext, stage: str, item: WorkItem, params_hash: str) -> bool:
    """True when ``item`` needs no work: same inputs and parameters as the recorded outcome.

    Raises
    ------
    RelumeError
        When the recorded output is a folder changed in place (:func:`check_output`), even
        with ``--force``: redoing it would resume from the changed files.
    """
    prev = ctx.catalog.stage_record(stage, item.key)
    if prev is not None:
        ctx.verify_output(stage, prev)
    if ctx.force:
        return False
    if prev is None or prev.input_hash != item.input_hash or prev.params_hash != params_hash:
        return False
    if prev.status == "failed":
        return not ctx.retry_failed
    return prev.output_path is None or Path(prev.output_path).exists()


def run_items(ctx: RunContext, stage: str, items: Iterable[WorkItem], params: Any,
              process: Callable[[WorkItem], ItemResult]) -> StageSummary:
    """Process every changed item of ``stage``, record each outcome, go on after failures.

    Parameters
    ----------
    ctx : the run's context.
    stage : stage name (catalog key).
    items : the stage's current work items (all of them; unchanged ones are skipped).
    params : the stage's parameters (hashed with each item's own ``params``; a change redoes
        every item).
    process : reads, computes, writes atomically; raises on a failed item.
    """
    items = list(items)
    hashes = {it.key: params_hash(params, it) for it in items}
    summary = StageSummary(stage)
    todo = [it for it in items if not is_unchanged(ctx, stage, it, hashes[it.key])]
    summary.unchanged = len(items) - len(todo)
    for item in tqdm(todo, desc=stage, unit="item", disable=not ctx.progress or not todo,
                     leave=False):
        start = time.perf_counter()
        try:
            result = process(item)
        except OSError as exc:
            if exc.errno in _STOP_ERRNOS:  # the machine's problem, not the item's: stop, rerun resumes
                where = exc.filename or ctx.workdir.root
                raise RelumeError(f"{stage} {item.key}: {exc.strerror} ({where}); fix it and run "
                                  "again, finished items are kept") from exc
            _record_failure(ctx, stage, item, hashes[item.key], exc, summary)
            continue
        except Exception as exc:  # noqa: BLE001 - a failing item is recorded and the batch goes on
            _record_failure(ctx, stage, item, hashes[item.key], exc, summary)
            continue
        record(ctx, stage, item, hashes[item.key], result, seconds=time.perf_counter() - start)
        if result.status == "skipped":
            summary.skipped += 1
        else:
            summary.done += 1
    return summary


def _record_failure(ctx: RunContext, stage: str, item: WorkItem, params_hash: str,
                    exc: Exception, summary: StageSummary) -> None:
    reason = str(exc) if isinstance(exc, RelumeError) else f"{type(exc).__name__}: {exc}"
    log.warning("%s: %s failed: %s", stage, item.key, reason)
    log.debug("traceback of %s %s", stage, item.key, exc_info=True)
    ctx.catalog.record_stage(stage, item.key, "failed", input_hash=item.input_hash,
                             params_hash=params_hash, reason=reason, run_id=ctx.run_id)
    summary.failed += 1
    summary.failures.append((item.key, reason))


def record(ctx: RunContext, stage: str, item: WorkItem, params_hash: str, result: ItemResult,
           *, seconds: float | None = None) -> None:
    """Record one item's outcome (with its processing time) and the runner's own rows in one
    transaction."""
    values = dict(result.values)
    if seconds is not None:
        values["seconds"] = round(seconds, 4)
    out_hash = output_digest(result.output_path) if result.output_path is not None else None
    with ctx.catalog.transaction():
        if result.commit is not None:
            result.commit()
        ctx.catalog.record_stage(
            stage, item.key, result.status, input_hash=item.input_hash, params_hash=params_hash,
            output_path=None if result.output_path is None else str(result.output_path),
            output_hash=out_hash, reason=result.reason, values=values, run_id=ctx.run_id)


def upstream(ctx: RunContext, stage: str) -> dict[str, Any]:
    """``{item: StageRecord}`` of the ``done`` items of ``stage``.

    Raises
    ------
    GraphError
        When a stage is running (``ctx.stage``) and neither is ``stage`` itself nor one of
        the stages its declaration in :data:`pipeline.graph.GRAPH` reads.
    """
    if ctx.stage is not None and stage != ctx.stage:
        from pipeline.graph import declared

        reads = declared(ctx.stage).reads
        if stage not in reads:
            raise GraphError(f"stage {ctx.stage} read the records of {stage}, which its declaration "
                             f"in pipeline.graph does not name (reads: {', '.join(reads) or 'none'}); "
                             "declare the dependency")
    return {k: r for k, r in ctx.catalog.stage_records(stage).items() if r.status == "done"}
