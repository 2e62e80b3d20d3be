"""Benchmarks behind ``relume bench NAME``: one module per benchmark, each exposing
``register(subparsers)`` like the commands. Speed is measured here, never in tests."""

from __future__ import annotations

from pipeline.commands import description

__all__ = ["description"]
