"""Bounded parsing of the text users hand to relume (bracket sidecars, report numbers, the config).

Python's parsers trust their input: a 5,000-digit integer raises the interpreter's
int-conversion limit, deep nesting exhausts the recursion limit. Here a number literal
longer than :data:`MAX_NUMBER_CHARS` and nesting deeper than the caller's limit are
refused with a reason; callers add the file's name and raise their own error type.
"""

from __future__ import annotations

import json
from typing import Any

#: Longest number literal accepted (characters): a float64 needs at most 24, so longer is
#: no measurement, only a way to make the parser work hard.
MAX_NUMBER_CHARS = 40


def number_text(text: str) -> str:
    """``text``, a number literal, if it is at most :data:`MAX_NUMBER_CHARS` long.

    Raises
    ------
    ValueError
        For a longer literal, naming its length.
    """
    if len(text) > MAX_NUMBER_CHARS:
        raise ValueError(f"a number of {len(text)} characters (at most {MAX_NUMBER_CHARS} expected)")
    return text


def parse_json(raw: bytes, *, max_depth: int) -> Any:
    """Parse UTF-8 JSON ``raw`` with number literals and nesting bounded.

    Parameters
    ----------
    raw : the file's bytes.
    max_depth : deepest nesting of lists and objects accepted (1: a flat object).

    Raises
    ------
    ValueError
        Not UTF-8, not JSON, a number over :data:`MAX_NUMBER_CHARS` characters, or
        nesting deeper than ``max_depth``; the message says which.
    """
    try:
        data = json.loads(raw.decode("utf-8"), parse_int=lambda s: int(number_text(s)),
                          parse_float=lambda s: float(number_text(s)))
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 text (byte {exc.start}: {raw[exc.start:exc.start + 1]!r})") from None
    except RecursionError:
        raise ValueError(f"nested deeper than {max_depth} levels") from None
    if json_depth(data, max_depth) > max_depth:
        raise ValueError(f"nested deeper than {max_depth} levels")
    return data


def json_depth(data: Any, limit: int) -> int:
    """Nesting depth of parsed JSON, counted up to ``limit + 1`` (iterative: no recursion limit)."""
    deepest, stack = 0, [(data, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, (dict, list)):
            deepest = max(deepest, depth)
            if depth > limit:
                return depth
            items = value.values() if isinstance(value, dict) else value
            stack.extend((v, depth + 1) for v in items)
    return deepest
