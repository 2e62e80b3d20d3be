"""One module per ``relume`` subcommand; each exposes ``register(subparsers)``.

:data:`SUMMARIES` holds each subcommand's one-line help, so that ``relume --help``
can list them all without importing any of their modules.
"""

import re

#: Subcommand -> its one-line help, in the order ``relume --help`` lists them.
SUMMARIES = {
    "run": "run the stage graph on a site config",
    "ingest": "catalog new captures and bring pairs and field up to date (for cron)",
    "watch": "run ingest in a loop (polling the inbox)",
    "status": "summarise a site's catalog",
    "calibrate": "find the probe sphere once from many frames; print it, draw it, store it",
    "fit": "fit a reflectance field from paired light/image folders",
    "render": "relight a field under lat-long maps, one EXR per light",
    "export": "relit sequences as EXR frames, MP4 video and a contact sheet",
    "report": "build the HTML + JSON validation report",
    "bench": "run a benchmark (fit, render, capture, ..., cli)",
    "capture": "take HDR exposure brackets from a Luxonis OAK camera into the inbox",
}


def add_json_flag(parser) -> None:
    """``--json``: the command prints its summary as one JSON object instead of text."""
    parser.add_argument("--json", action="store_true",
                        help="print the summary as one JSON object (for scripts)")


def description(doc: str) -> str:
    """A command or benchmark module's docstring as its help text: the second paragraph, markup removed.

    reST roles (e.g. ``:func:``) and double-backquoted literals become plain text, so
    every subcommand's help reads the same.
    """
    text = doc.split("\n\n")[1]
    return re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text).replace("``", "")
