"""``relume status CONFIG``: what the catalog knows about a site, read-only.

Counts per camera, class and stage; failures with their reasons; the clock offset;
the field's state; the last runs. Reading uses SQLite's WAL snapshot, so it works
while a run is writing.
"""

from __future__ import annotations

import argparse
import datetime as dt
from collections import Counter

from pipeline.catalog import Catalog
from pipeline.config import load_config
from pipeline.errors import CatalogError
from pipeline.graph import STAGE_NAMES
from pipeline.workdir import WorkDir

_MAX_FAILURES = 20


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "status", help="summarise a site's catalog",
        description="Counts of captures per camera, classes, stage outcomes, failures with "
                    "reasons, the estimated clock offset, the field's state and recent runs.")
    parser.add_argument("config", help="site config (YAML)")
    parser.add_argument("--all-failures", action="store_true", help="list every failure")
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    workdir = WorkDir(config.paths.work)
    if not workdir.catalog.exists():
        raise CatalogError(f"{workdir.catalog}: no catalog yet; run `relume ingest {args.config}` "
                           "or `relume run` first")
    with Catalog.open(workdir.catalog) as catalog:
        print("\n".join(summary_lines(catalog, all_failures=args.all_failures)))
    return 0


def summary_lines(catalog: Catalog, *, all_failures: bool = False) -> list[str]:
    """The status report as text lines."""
    lines = [f"catalog: {catalog.path} (schema v{catalog.schema_version})"]
    caps = catalog.captures()
    per_cam = Counter(c.camera for c in caps)
    lines.append("captures: " + (", ".join(f"{cam} {n}" for cam, n in sorted(per_cam.items()))
                                 or "none"))
    for cam in sorted(per_cam):
        times = [c.timestamp_utc for c in caps if c.camera == cam and c.timestamp_utc is not None]
        if times:
            lines.append(f"  {cam}: {_when(min(times))} .. {_when(max(times))} (camera clock)")
    seen = catalog.seen_counts()
    if seen.get("duplicate") or seen.get("rejected"):
        lines.append(f"inbox files: {seen.get('duplicate', 0)} duplicate(s), "
                     f"{seen.get('rejected', 0)} rejected")
    classes = catalog.class_counts()
    if classes:
        lines.append("classes: " + ", ".join(f"{k} {v}" for k, v in sorted(classes.items())))
    counts = catalog.stage_counts()
    lines.append("stages:")
    for stage in STAGE_NAMES:
        c = counts.get(stage)
        if c:
            lines.append(f"  {stage:9s} " + ", ".join(f"{k} {c[k]}" for k in ("done", "skipped", "failed")
                                                      if k in c))
    pairing = catalog.latest_pairing()
    if pairing is None:
        lines.append("clock offset: not estimated yet")
    else:
        unc = "" if pairing.uncertainty_s is None else f" ± {pairing.uncertainty_s:.1f}"
        unp = ", ".join(f"{k} {len(v)}" for k, v in sorted(pairing.unpaired.items())) or "none"
        lines.append(f"clock offset: city = sky {pairing.offset_s:+.1f}{unc} s ({pairing.source}); "
                     f"{len(pairing.pairs)} pairs; unpaired: {unp}")
    field = catalog.latest_field()
    if field is None:
        lines.append("field: not fitted yet")
    else:
        extra = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                          for k, v in sorted(field.values.items())
                          if isinstance(v, (int, float)) and not isinstance(v, bool))
        lines.append(f"field: {field.path} ({field.mode}, {len(field.pair_keys)} pairs, "
                     f"{_when(field.created)}{', ' + extra if extra else ''})")
    failures = catalog.failures()
    if failures:
        lines.append(f"failures ({len(failures)}):")
        shown = failures if all_failures else failures[:_MAX_FAILURES]
        paths = {c.key: c.path for c in caps}
        lines += [f"  {f.stage} {paths[f.item]} ({f.item}): {f.reason}" if f.item in paths
                  else f"  {f.stage} {f.item}: {f.reason}" for f in shown]
        if len(shown) < len(failures):
            lines.append(f"  ... {len(failures) - len(shown)} more (--all-failures)")
    rejected = catalog.rejected_files()
    if rejected:
        lines.append(f"rejected inbox files ({len(rejected)}):")
        shown_r = rejected if all_failures else rejected[:_MAX_FAILURES]
        lines += [f"  {path}: {reason}" for path, reason in shown_r]
        if len(shown_r) < len(rejected):
            lines.append(f"  ... {len(rejected) - len(shown_r)} more (--all-failures)")
    runs = catalog.runs(limit=5)
    if runs:
        lines.append("recent runs:")
        lines += [f"  #{r['id']} {r['status']:11s} {_when(r['started'])} {r['command']}"
                  + (f" ({r['message']})" if r["message"] else "") for r in runs]
    return lines


def _when(posix: float) -> str:
    return dt.datetime.fromtimestamp(posix, dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
