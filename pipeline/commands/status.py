"""``relume status CONFIG``: what the catalog knows about a site, read-only.

Counts per camera, class and stage; the probe calibration and where it comes from; why
frames got their labels (by rule, with an example); failures with their reasons; the clock offset;
the field's state; the last runs. Reading uses SQLite's WAL snapshot, so it works
while a run is writing.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
from typing import Any

from pipeline.catalog import Catalog
from pipeline.commands import SUMMARIES
from pipeline.config import load_config
from pipeline.errors import CatalogError
from pipeline.graph import STAGE_NAMES
from stages.metrics import error_line
from pipeline.runners.fit import error_line
from pipeline.workdir import WorkDir

_MAX_FAILURES = 20


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "status", help=SUMMARIES["status"],
        description="Counts of captures per camera, classes, stage outcomes, failures with "
                    "reasons, the estimated clock offset, the field's state and recent runs.")
    parser.add_argument("config", help="site config (YAML)")
    parser.add_argument("--all-failures", action="store_true", help="list every failure")
    parser.add_argument("--json", action="store_true",
                        help="print the status as one JSON object (for scripts; every failure)")
    parser.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    workdir = WorkDir(config.paths.work)
    if not workdir.catalog.exists():
        raise CatalogError(f"{workdir.catalog}: no catalog yet; run `relume ingest {args.config}` "
                           "or `relume run` first")
    with Catalog.open(workdir.catalog) as catalog:
        data = status_data(catalog)
    if args.json:
        print(json.dumps(data))
    else:
        print("\n".join(status_lines(data, all_failures=args.all_failures)))
    return 0


def status_data(catalog: Catalog) -> dict[str, Any]:
    """What the catalog knows about the site, as JSON-able data (times as ISO 8601 UTC)."""
    caps = catalog.captures()
    paths = {c.key: str(c.path) for c in caps}  # failures name the inbox file, not only the key
    captures = {}
    for cam in sorted({c.camera for c in caps}):
        times = [c.timestamp_utc for c in caps if c.camera == cam and c.timestamp_utc is not None]
        captures[cam] = {"count": sum(c.camera == cam for c in caps),
                         "first_utc": _iso(min(times)) if times else None,
                         "last_utc": _iso(max(times)) if times else None}
    seen = catalog.seen_counts()
    counts = catalog.stage_counts()
    pairing = catalog.latest_pairing()
    field = catalog.latest_field()
    calibration = catalog.latest_calibration()
    return {
        "catalog": str(catalog.path),
        "schema_version": catalog.schema_version,
        "captures": captures,
        "inbox_files": {"duplicate": seen.get("duplicate", 0), "rejected": seen.get("rejected", 0)},
        "classes": dict(sorted(catalog.class_counts().items())),
        "class_reasons": class_reasons(catalog.classifications(), paths),
        "calibration": None if calibration is None else {
            "method": calibration.details.get("method", "rim"), "centre_x": calibration.centre_x,
            "centre_y": calibration.centre_y, "radius": calibration.radius,
            "confidence": calibration.confidence, "reason": calibration.details.get("reason"),
            "frames": len(calibration.frames)},
        "stages": {stage: dict(counts[stage]) for stage in STAGE_NAMES if counts.get(stage)},
        "clock_offset": None if pairing is None else {
            "offset_s": pairing.offset_s, "uncertainty_s": pairing.uncertainty_s,
            "source": pairing.source, "pairs": len(pairing.pairs),
            "unpaired": {k: len(v) for k, v in sorted(pairing.unpaired.items())}},
        "field": None if field is None else {
            "path": str(field.path), "mode": field.mode, "pairs": len(field.pair_keys),
            "created_utc": _iso(field.created), "values": field.values},
        "failures": [{"stage": f.stage, "item": f.item, "path": paths.get(f.item), "reason": f.reason}
                     for f in catalog.failures()],
        "rejected_files": [{"path": str(path), "reason": reason}
                           for path, reason in catalog.rejected_files()],
        "recent_runs": [{"id": r["id"], "status": r["status"], "started_utc": _iso(r["started"]),
                         "command": r["command"], "message": r["message"]}
                        for r in catalog.runs(limit=5)],
    }


_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:e[-+]?\d+)?")


def class_reasons(classes: dict[str, tuple[str, str, dict]], paths: dict[str, str]) -> dict[str, list[dict]]:
    """Why frames got their labels: per label, the rules that gave it (the reason with its
    numbers as ``#``), most frequent first, each with its count and an example frame."""
    groups: dict[str, dict[str, list[str]]] = {}
    for key, (label, reason, _) in sorted(classes.items()):
        groups.setdefault(label, {}).setdefault(_NUMBER.sub("#", reason or ""), []).append(key)
    return {label: [{"rule": rule, "count": len(keys), "example": {
                "item": keys[0], "path": paths.get(keys[0]), "reason": classes[keys[0]][1]}}
                    for rule, keys in sorted(rules.items(), key=lambda kv: -len(kv[1]))]
            for label, rules in sorted(groups.items())}


def _reason_lines(reasons: dict[str, list[dict]]) -> list[str]:
    """Every label but ``ok`` by rule, and the ``ok`` frames whose rim shift was not confirmed."""
    lines = []
    for label, rules in reasons.items():
        for r in rules:
            if label != "ok" or "not confirmed" in r["rule"]:
                ex = r["example"]
                lines.append(f"  {label} {r['count']}: e.g. {ex['path'] or ex['item']}: {ex['reason']}")
    return lines


def status_lines(data: dict[str, Any], *, all_failures: bool = False) -> list[str]:
    """The status report of :func:`status_data` as text lines."""
    lines = [f"catalog: {data['catalog']} (schema v{data['schema_version']})"]
    caps = data["captures"]
    lines.append("captures: " + (", ".join(f"{cam} {c['count']}" for cam, c in caps.items())
                                 or "none"))
    lines += [f"  {cam}: {_when(c['first_utc'])} .. {_when(c['last_utc'])} (camera clock)"
              for cam, c in caps.items() if c["first_utc"] is not None]
    inbox = data["inbox_files"]
    if inbox["duplicate"] or inbox["rejected"]:
        lines.append(f"inbox files: {inbox['duplicate']} duplicate(s), {inbox['rejected']} rejected")
    if data["classes"]:
        lines.append("classes: " + ", ".join(f"{k} {v}" for k, v in data["classes"].items()))
        lines += _reason_lines(data.get("class_reasons", {}))
    cal = data.get("calibration")
    if cal is not None:
        source = "the sun's glints" if cal["method"] == "glints" else "the rim"
        lines.append(f"probe calibration: centre ({cal['centre_x']:.2f}, {cal['centre_y']:.2f}) px, radius "
                     f"{cal['radius']:.2f} px from {source}, confidence {cal['confidence']:.2f} "
                     f"({cal['reason']})")
    lines.append("stages:")
    for stage, c in data["stages"].items():
        lines.append(f"  {stage:9s} " + ", ".join(f"{k} {c[k]}" for k in ("done", "skipped", "failed")
                                                  if k in c))
    offset = data["clock_offset"]
    if offset is None:
        lines.append("clock offset: not estimated yet")
    else:
        unc = "" if offset["uncertainty_s"] is None else f" ± {offset['uncertainty_s']:.1f}"
        unp = ", ".join(f"{k} {n}" for k, n in offset["unpaired"].items()) or "none"
        lines.append(f"clock offset: city = sky {offset['offset_s']:+.1f}{unc} s ({offset['source']}); "
                     f"{offset['pairs']} pairs; unpaired: {unp}")
    field = data["field"]
    if field is None:
        lines.append("field: not fitted yet")
    else:
        extra = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                          for k, v in sorted(field["values"].items())
                          if isinstance(v, (int, float)) and not isinstance(v, bool))
        lines.append(f"field: {field['path']} ({field['mode']}, {field['pairs']} pairs, "
                     f"{_when(field['created_utc'])}{', ' + extra if extra else ''})")
        lines.append(f"  {error_line(field['values'])}")
        by_sun = field["values"].get("held_out_by_sun") or {}
        if any(v.get("count") for v in by_sun.values()):
            lines.append("  held-out by sun share: " + ", ".join(
                f"{g} {v['median']:.3g} ({v['count']})" for g, v in by_sun.items() if v.get("count")))
    failures = data["failures"]
    if failures:
        lines.append(f"failures ({len(failures)}):")
        shown = failures if all_failures else failures[:_MAX_FAILURES]
        lines += [f"  {f['stage']} {f['path']} ({f['item']}): {f['reason']}" if f["path"]
                  else f"  {f['stage']} {f['item']}: {f['reason']}" for f in shown]
        if len(shown) < len(failures):
            lines.append(f"  ... {len(failures) - len(shown)} more (--all-failures)")
    rejected = data["rejected_files"]
    if rejected:
        lines.append(f"rejected inbox files ({len(rejected)}):")
        shown_r = rejected if all_failures else rejected[:_MAX_FAILURES]
        lines += [f"  {r['path']}: {r['reason']}" for r in shown_r]
        if len(shown_r) < len(rejected):
            lines.append(f"  ... {len(rejected) - len(shown_r)} more (--all-failures)")
    if data["recent_runs"]:
        lines.append("recent runs:")
        lines += [f"  #{r['id']} {r['status']:11s} {_when(r['started_utc'])} {r['command']}"
                  + (f" ({r['message']})" if r["message"] else "") for r in data["recent_runs"]]
    return lines


def _iso(posix: float) -> str:
    return dt.datetime.fromtimestamp(posix, dt.UTC).isoformat()


def _when(iso: str) -> str:
    return dt.datetime.fromisoformat(iso).strftime("%Y-%m-%d %H:%M:%S UTC")
