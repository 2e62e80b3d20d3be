"""The stage graph, declared once: each stage's runner and the stages it reads.

Each stage's runner is the module ``pipeline.runners.<name>`` (``run(ctx) -> StageSummary``).
A runner reads the records of exactly the stages its declaration names
(:func:`pipeline.runners.upstream` refuses any other), so the dependencies below are
the real ones; ``--from``/``--to``/``--only`` select by them (:func:`select`) and each
stage's own input and parameter hashes decide what is redone::

    ingest ─▶ hdr ─▶ unwrap ─▶ fill ─▶ classify
               │                │          │
               ├────────────────┼──────────┴─▶ pair
               │                │               │
               └────────────────┴───────────────┴─▶ fit ─▶ render ─▶ export (reads every stage:
                                └──────────────────────────▶ ┘        the report shows them all)

(``classify`` also reads unwrap's rim checks; ``render`` reads fill for the held-out skies.)
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pipeline.errors import ConfigError, GraphError

if TYPE_CHECKING:
    from pipeline.runners import RunContext, StageSummary

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stage:
    """One node of the graph.

    Attributes
    ----------
    name : the stage's name (catalog key, CLI name, runner module).
    summary : one line for the log and ``--help``.
    reads : stages whose records this stage's runner reads (its dependencies).
    """

    name: str
    summary: str
    reads: tuple[str, ...]

    @property
    def module(self) -> str:
        return f"pipeline.runners.{self.name}"


GRAPH: tuple[Stage, ...] = (
    Stage("ingest", "catalog new captures in the inbox (hash, camera, timestamp)", ()),
    Stage("hdr", "exposure brackets -> HDR radiance; HDR files checked and passed through",
          ("ingest",)),
    Stage("unwrap", "chrome-sphere images -> lat-long sky maps + validity masks", ("hdr",)),
    Stage("fill", "fill the camera's reflection and the blind spot from neighbours", ("unwrap",)),
    Stage("classify", "ok / sun_only / too_dark / broken, with the measured values",
          ("unwrap", "fill")),
    Stage("pair", "estimate the clock offset, pair sky and city frames one to one",
          ("hdr", "classify")),
    Stage("fit", "light transport of the usable pairs (fit.model: smooth or the paper's kernels), "
                 "tiled, resumable", ("hdr", "fill", "classify", "pair")),
    Stage("render", "relight: sliding bars, rotated maps, held-out skies (EXR frames)",
          ("fill", "fit")),
    Stage("export", "tone-mapped MP4s, contact sheets, comparison sheet, report",
          ("ingest", "hdr", "unwrap", "fill", "classify", "pair", "fit", "render")),
)

STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in GRAPH)


def declared(name: str) -> Stage:
    """The declaration of stage ``name``."""
    for stage in GRAPH:
        if stage.name == name:
            return stage
    raise GraphError(f"{name}: unknown stage; expected one of {', '.join(STAGE_NAMES)}")


def ancestors(name: str) -> set[str]:
    """Every stage ``name`` depends on, directly or through others (not ``name`` itself)."""
    out: set[str] = set()
    todo = list(declared(name).reads)
    while todo:
        s = todo.pop()
        if s not in out:
            out.add(s)
            todo.extend(declared(s).reads)
    return out


def descendants(name: str) -> set[str]:
    """Every stage that depends on ``name``, directly or through others (not ``name`` itself)."""
    return {s.name for s in GRAPH if name in ancestors(s.name)}


def select(start: str | None = None, stop: str | None = None,
           only: str | None = None) -> list[Stage]:
    """The stages a run executes, in graph order.

    Parameters
    ----------
    start : ``--from``: this stage and every stage that depends on it.
    stop : ``--to``: this stage and every stage it depends on.
    only : ``--only``: exactly one stage (excludes ``start``/``stop``); its inputs must
        have been recorded before (:func:`check_inputs`).

    With both ``start`` and ``stop``: the stages that depend on ``start`` and that
    ``stop`` depends on. Default: the whole graph.

    Raises
    ------
    ConfigError
        On an unknown stage name or an empty/contradictory selection.
    """
    for flag, name in (("--from", start), ("--to", stop), ("--only", only)):
        if name is not None and name not in STAGE_NAMES:
            raise ConfigError(f"{flag} {name}: unknown stage; expected one of {', '.join(STAGE_NAMES)}")
    if only is not None:
        if start is not None or stop is not None:
            raise ConfigError("--only cannot be combined with --from/--to")
        return [declared(only)]
    chosen = set(STAGE_NAMES)
    if start is not None:
        chosen &= {start} | descendants(start)
    if stop is not None:
        chosen &= {stop} | ancestors(stop)
    if not chosen:
        order = ("comes after" if STAGE_NAMES.index(start) > STAGE_NAMES.index(stop)
                 else "is not a dependency of")
        raise ConfigError(f"--from {start} {order} --to {stop}: nothing to run "
                          f"(dependencies: {_edges()})")
    return [s for s in GRAPH if s.name in chosen]


def _edges() -> str:
    return "; ".join(f"{s.name} <- {', '.join(s.reads)}" for s in GRAPH if s.reads)


def check_inputs(ctx: RunContext, stages: list[Stage]) -> None:
    """Every stage read by a selected stage is selected too or has recorded outputs.

    Raises
    ------
    GraphError
        Naming the selected stage, the missing inputs and how to make them.
    """
    chosen = {s.name for s in stages}
    for stage in stages:
        missing = [r for r in stage.reads if r not in chosen
                   and not any(rec.status == "done" for rec in ctx.catalog.stage_records(r).values())]
        if missing:
            raise GraphError(f"{stage.name} reads the outputs of {', '.join(missing)}, and none are "
                             f"recorded yet; run them first (relume run CONFIG --to {missing[-1]}) "
                             f"or select them too")


def run_stages(ctx: RunContext, stages: list[Stage]) -> list[StageSummary]:
    """Run ``stages`` in order, each with ``ctx.stage`` set to it; each stage's summary is
    logged as it finishes.

    Raises
    ------
    GraphError
        Before any stage runs, when a selected stage's inputs are neither selected nor
        recorded (:func:`check_inputs`).
    """
    check_inputs(ctx, stages)
    summaries = []
    for stage in stages:
        runner = importlib.import_module(stage.module)
        log.info("stage %s: %s", stage.name, stage.summary)
        summary = runner.run(dataclasses.replace(ctx, stage=stage.name))
        log.info("%s", summary.line())
        summaries.append(summary)
    return summaries
