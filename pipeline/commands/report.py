"""``relume report``: build the HTML + JSON validation report from numbers in a JSON file.

NUMBERS is a ``report.json`` written before (its ``sections`` are used) or a plain
object whose keys are report sections (held_out, training_curve, speed_error,
kernel_stats, stage_timings, classification, pairing, clock_offset). With ``--field``
the kernel statistics of the paper's Table 1 and a kernels-per-pixel map are added.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from pipeline.bounded import read_json
from pipeline.commands import SUMMARIES
from pipeline.errors import ConfigError
from pipeline.figures import to_display
from pipeline.logs import say
from pipeline.report import DERIVED_SECTIONS, SECTIONS, build_report

log = logging.getLogger(__name__)

#: Sections that can come from a numbers file (figures are images, given with --figure).
NUMBER_SECTIONS = tuple(k for k in SECTIONS if k != "figures" and k not in DERIVED_SECTIONS)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help=SUMMARIES["report"],
        description="Build report.html (self-contained) and report.json from the numbers in "
                    "NUMBERS (a report.json or an object of report sections); --field adds the "
                    "kernel statistics of the paper's Table 1 and a kernels-per-pixel map.")
    p.add_argument("numbers", type=Path, nargs="?", metavar="NUMBERS",
                   help="report.json or a JSON object of report sections")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for report.html/json")
    p.add_argument("--field", type=Path, metavar="FIELD", help="add Table-1 statistics of this field")
    p.add_argument("--figure", action="append", default=[], metavar="CAPTION=PNG",
                   help="embed a picture (repeatable)")
    p.add_argument("--title", default="relume validation report",
                   help="the page's title (default %(default)s)")
    p.set_defaults(func=run)


#: A report.json is far smaller than this (its figures are files beside it).
MAX_REPORT_BYTES = 64 * 2 ** 20
MAX_REPORT_DEPTH = 64


def read_numbers(path: Path) -> dict:
    """The report sections held by a JSON file (a report.json or a plain sections object),
    read bounded (:func:`pipeline.bounded.read_json`)."""
    if not path.exists():
        raise ConfigError(f"{path}: no such file")
    doc = read_json(path, MAX_REPORT_BYTES, MAX_REPORT_DEPTH, ConfigError)
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a JSON object of report sections")
    sections = doc.get("sections", doc)
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{path}: unknown report section(s) {unknown}; expected some of "
                          f"{list(NUMBER_SECTIONS)}")
    return {k: v for k, v in sections.items() if k not in DERIVED_SECTIONS}  # computed again


def stored_figures(sections: dict) -> dict[str, Path]:
    """The figures a report.json names by file, those whose file still exists (removed from
    ``sections``); pictures that were passed as arrays, or whose file is gone, are logged."""
    stored = sections.pop("figures", None) or {}
    if isinstance(stored, list):  # reports written before the paths were kept
        stored = dict.fromkeys(stored)
    found = {}
    for caption, path in stored.items():
        if path is not None and Path(path).is_file():
            found[caption] = Path(path)
        else:
            log.warning("report: figure %r is not on disk any more (%s); left out", caption, path)
    return found


def run(args: argparse.Namespace) -> int:
    """Handler of ``relume report``."""
    sections = read_numbers(args.numbers) if args.numbers is not None else {}
    figures = stored_figures(sections)
    for item in args.figure:
        caption, sep, path = item.partition("=")
        if not sep or not caption or not path:
            raise ConfigError(f"--figure {item!r}: expected CAPTION=PATH")
        figures[caption] = Path(path)
    if args.field is not None:
        from pipeline.fieldstore import FieldStore
        from stages.fit.transport import KernelTransport
        from stages.kernelviz import kernel_count_image, kernel_statistics

        store = FieldStore.open(args.field)
        if not isinstance(store.model, KernelTransport):
            raise ConfigError(f"--field {args.field}: a {store.meta.model!r} field has no kernels; "
                              "Table 1's statistics and the kernels-per-pixel map need a fit.model: "
                              f"{KernelTransport.name} field")
        field = store.assemble()
        sections["kernel_stats"] = kernel_statistics(field)
        figures["kernels per pixel"] = to_display(kernel_count_image(field))
    path = build_report(args.out, title=args.title, figures=figures or None, **sections)
    say([f"wrote {path} and {path.with_name('report.json')}"], quiet=args.quiet)
    return 0
