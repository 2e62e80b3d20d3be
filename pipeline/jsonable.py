"""Plain JSON data from the values relume records (reports, run records, field-store headers)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from datetime import date, time, timedelta
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON types, the form ``json.loads`` would give it back.

    Mappings and dataclass instances become dicts with string keys (a dataclass: its
    fields), pydantic models their JSON dump, tuples and arrays lists, numpy scalars
    Python numbers, non-finite floats ``None`` (strict JSON has no NaN), durations
    seconds, paths strings, dates and times ISO 8601.

    Raises
    ------
    TypeError
        For a value of any other type, naming it.
    """
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if hasattr(value, "model_dump"):  # a pydantic model (a config section)
        return jsonable(value.model_dump(mode="json"))
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, timedelta):
        return value.total_seconds()
    if isinstance(value, (date, time)):
        return value.isoformat()
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"{type(value).__name__} is not JSON data (value {value!r})")
