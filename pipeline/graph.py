"""The stage graph, declared once: ingest -> hdr -> unwrap -> fill -> classify -> pair -> fit -> render -> export.

Each stage's runner is the module ``pipeline.runners.<name>`` (``run(ctx) -> StageSummary``).
The graph is a chain: every stage reads only what the stages before it recorded, so
``--from``/``--to``/``--only`` pick a contiguous part of it and each stage's own
input hashes decide what is redone.

::

    inbox ─▶ ingest ─▶ hdr ─▶ unwrap ─▶ fill ─▶ classify ─▶ pair ─▶ fit ─▶ render ─▶ export
    (files)  catalog   radiance  sky       sky     sky        sky↔city  field  sequences  MP4,
             hashes,   (sky and  lat-long  filled  ok /       pairs,           (EXR)      sheets,
             times     city)     + valid   map     sun_only…  offset                      report
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass

from pipeline.errors import ConfigError
from pipeline.runners import RunContext, StageSummary

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stage:
    """One node of the graph."""

    name: str
    summary: str

    @property
    def module(self) -> str:
        return f"pipeline.runners.{self.name}"


GRAPH: tuple[Stage, ...] = (
    Stage("ingest", "catalog new captures in the inbox (hash, camera, timestamp)"),
    Stage("hdr", "exposure brackets -> HDR radiance; HDR files checked and passed through"),
    Stage("unwrap", "chrome-sphere images -> lat-long sky maps + validity masks"),
    Stage("fill", "fill the camera's reflection and the blind spot from neighbours"),
    Stage("classify", "ok / sun_only / too_dark / broken, with the measured values"),
    Stage("pair", "estimate the clock offset, pair sky and city frames one to one"),
    Stage("fit", "light transport of the usable pairs (fit.model: smooth or the paper's kernels), tiled, resumable"),
    Stage("render", "relight: sliding bars, rotated maps, held-out skies (EXR frames)"),
    Stage("export", "tone-mapped MP4s, contact sheets, comparison sheet, report"),
)

STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in GRAPH)


def select(start: str | None = None, stop: str | None = None,
           only: str | None = None) -> list[Stage]:
    """The stages a run executes, in graph order.

    Parameters
    ----------
    start, stop : first and last stage (inclusive); default the whole graph.
    only : exactly one stage (excludes ``start``/``stop``).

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
        return [GRAPH[STAGE_NAMES.index(only)]]
    i = STAGE_NAMES.index(start) if start else 0
    j = STAGE_NAMES.index(stop) if stop else len(GRAPH) - 1
    if i > j:
        raise ConfigError(f"--from {start} comes after --to {stop} in the graph "
                          f"({' -> '.join(STAGE_NAMES)})")
    return list(GRAPH[i:j + 1])


def run_stages(ctx: RunContext, stages: list[Stage]) -> list[StageSummary]:
    """Run ``stages`` in order; each stage's summary is logged as it finishes."""
    summaries = []
    for stage in stages:
        runner = importlib.import_module(stage.module)
        log.info("stage %s: %s", stage.name, stage.summary)
        summary = runner.run(ctx)
        log.info("%s", summary.line())
        summaries.append(summary)
    return summaries
