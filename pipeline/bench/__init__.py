"""Benchmarks behind ``relume bench NAME``: one module per benchmark, each exposing
``register(subparsers)`` like the commands. Speed is measured here, never in tests."""

from __future__ import annotations

import re


def description(doc: str) -> str:
    """A benchmark module's docstring as its help text: the second paragraph, markup removed.

    reST roles (e.g. ``:func:``) and double-backquoted literals become plain text, so
    every subcommand's help reads the same.
    """
    text = doc.split("\n\n")[1]
    return re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text).replace("``", "")
