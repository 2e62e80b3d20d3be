"""Command-line flags generated from a stage's frozen parameter type (the config's fields, too).

:func:`add_param_flags` adds one flag per dataclass field: ``--field-name VALUE``
(``--no-field-name`` for a field that defaults to True), typed from the annotation,
with the field's description from the class docstring's ``Attributes`` section and
its default. Flags default to "not given", so :func:`given_params` builds the
dataclass from its defaults (or a base) and exactly the flags the user gave; the
dataclass's own checks then report bad values by field name.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from typing import Any, Literal


def add_param_flags(group, cls: type, *, skip: tuple[str, ...] = (),
                    aliases: dict[str, tuple[str, ...]] | None = None) -> list[str]:
    """Add a flag for every field of the dataclass ``cls`` (less ``skip``) to ``group``.

    Parameters
    ----------
    group : an argparse parser or argument group.
    cls : a frozen parameter dataclass.
    skip : fields left out (e.g. already added from another type with the same field).
    aliases : field -> further option strings (a flag's older name).

    Returns
    -------
    The fields added (their argparse destinations).
    """
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    added = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        extra = (aliases or {}).get(f.name, ())
        help_text = docs.get(f.name, "").replace("%", "%%")
        kind = _unwrap_optional(hints[f.name])
        if kind is bool:
            if f.default is True:  # the flag turns the field off: say so, then what is turned off
                group.add_argument("--no-" + flag[2:], *extra, dest=f.name, action="store_false",
                                   default=argparse.SUPPRESS,
                                   help=f"turn off (on by default): {_lower_first(help_text)}")
            else:
                group.add_argument(flag, *extra, dest=f.name, action="store_true",
                                   default=argparse.SUPPRESS, help=f"{help_text} (off unless given)")
        else:
            group.add_argument(flag, *extra, dest=f.name, default=argparse.SUPPRESS,
                               help=f"{help_text} (default {_shown(f.default)})", **_value_kind(kind))
        added.append(f.name)
    return added


def given_params(cls: type, args: argparse.Namespace, base: Any = None):
    """``cls`` from ``base`` (default: ``cls()``) with the flags given in ``args`` applied."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
    return dataclasses.replace(base if base is not None else cls(), **given)


def field_docs(cls: type) -> dict[str, str]:
    """Each field's description from a numpydoc ``Attributes`` section, first sentence."""
    text = (cls.__doc__ or "").split("Attributes\n")[-1]
    out: dict[str, str] = {}
    for names, body in re.findall(r"^ *([\w, ]+?) : [^\n]*\n((?: {8,}[^\n]*\n?)*)", text, re.M):
        plain = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", " ".join(body.split())).replace("``", "")
        sentence = re.split(r"\.\s+(?=[A-Z])", plain)[0].rstrip(".")
        for name in names.split(","):
            out[name.strip()] = sentence
    return out


def _lower_first(text: str) -> str:
    """``text`` with its first letter in lower case (a sentence continued after a colon)."""
    return text[:1].lower() + text[1:]


def _unwrap_optional(kind: Any) -> Any:
    """``X | None`` -> ``X``."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return kind


def _value_kind(kind: Any) -> dict[str, Any]:
    """argparse ``type``/``choices``/``nargs``/``metavar`` of a field annotation."""
    origin = typing.get_origin(kind)
    if origin is Literal:
        return {"choices": typing.get_args(kind)}
    if origin is tuple:
        args = typing.get_args(kind)
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": args[0], "nargs": "+", "metavar": "V"}
        return {"type": args[0], "nargs": len(args), "metavar": ("LOW", "HIGH")[:len(args)]
                if len(args) == 2 else "V"}
    if kind in (int, float, str):
        return {"type": kind, "metavar": {int: "N", float: "X", str: "NAME"}[kind]}
    raise TypeError(f"no command-line form for a field of type {kind!r}")


def _shown(value: Any) -> str:
    if isinstance(value, tuple):
        return " ".join(map(str, value))
    return str(value)
