"""The project's exception hierarchy (root: :class:`RelumeError`).

Stages raise :class:`InputError` for bad arrays or arguments; :mod:`pipeline.errors`
adds the I/O, configuration and catalog errors under the same root.
"""

from collections.abc import Callable


class RelumeError(Exception):
    """Base of every error relume raises on purpose.

    The CLI prints these as one line (no traceback) and exits non-zero.
    """


class InputError(RelumeError, ValueError):
    """An array or argument handed to a stage has the wrong shape, dtype or value.

    The message names the argument, shows what arrived and says what was expected.
    """


def check_array(name: str, array, *, ndim: int | None = None, last: int | None = None,
                finite: bool = False):
    """Validate an array argument and raise :class:`InputError` naming it.

    Parameters
    ----------
    name : str
        The argument's name, used in the message.
    array : array_like
        The value to check (returned unchanged as ``numpy.ndarray``).
    ndim : int, optional
        Required number of dimensions.
    last : int, optional
        Required size of the last axis (e.g. 3 for RGB).
    finite : bool
        If True, NaN or inf values are an error.
    """
    import numpy as np

    arr = np.asarray(array)
    if ndim is not None and arr.ndim != ndim:
        raise InputError(f"{name}: expected a {ndim}-D array, got shape {arr.shape}")
    if last is not None and (arr.ndim == 0 or arr.shape[-1] != last):
        raise InputError(f"{name}: expected last axis of size {last}, got shape {arr.shape}")
    if finite and arr.size and not np.isfinite(arr).all():
        bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
        raise InputError(f"{name}: {bad} NaN/inf values; mask or repair them first")
    return arr


def check_at_most(name: str, value, high: float) -> None:
    """Raise :class:`InputError` naming ``name`` when ``value`` (a number, a tuple of numbers
    or None) exceeds ``high`` in magnitude.

    The upper bound of a setting: what the stage can do in a run (a bootstrap of 1e12
    resamples would never finish), or what can be true (a sphere 1e30 pixels wide).
    """
    values = value if isinstance(value, (tuple, list)) else (value,)
    if any(v is not None and not abs(v) <= high for v in values):
        raise InputError(f"{name}: expected at most {high:g} in size, got {value!r}")


def plan_for(field, plan, plan_type: type, prepare: Callable):
    """A render plan of ``field``: ``plan`` itself, checked to be the ``plan_type`` that
    ``prepare`` built from this very field (its ``field`` attribute), or ``prepare(field)``
    when ``plan`` is None. InputError otherwise."""
    if plan is None:
        return prepare(field)
    if not isinstance(plan, plan_type) or plan.field is not field:
        got = type(plan).__name__ if not isinstance(plan, plan_type) else "one of another field"
        raise InputError(f"plan: expected the {plan_type.__name__} that {prepare.__name__} built "
                         f"from this field, got {got}")
    return plan


def output_array(name: str, out, shape: tuple[int, ...]):
    """A fresh (``shape``) float32 output array, or the caller's ``out`` checked to be one
    (shape, float32, C-contiguous, writeable).

    Raises
    ------
    InputError
        ``out`` is given and is not such an array (named ``name``).
    """
    import numpy as np

    if out is None:
        return np.empty(shape, dtype=np.float32)
    if not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != np.float32 \
            or not out.flags.c_contiguous or not out.flags.writeable:
        got = f"{out.shape} {out.dtype}" if isinstance(out, np.ndarray) else type(out).__name__
        raise InputError(f"{name}: expected a writeable C-contiguous float32 array of shape {shape}, "
                         f"got {got}")
    return out
