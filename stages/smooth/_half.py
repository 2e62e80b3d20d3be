"""float32 <-> float16 conversion on all threads (numpy's takes about 30 ns per value here,
more than the matrix products of a fit or a render).

Bit-exact with numpy's ``astype`` (round to nearest, ties to even) for finite values
whose magnitude is below 65520 (the stored coefficients lie in [-1, 1]).
"""

from __future__ import annotations

import numba
import numpy as np

from stages.errors import InputError

_HALF_MAX = 65504.0


@numba.njit(parallel=True, cache=True)
def _encode(bits, out):
    """out[i] = float16 bits of the float32 whose bits are bits[i] (finite, |x| < 65520)."""
    for i in numba.prange(bits.shape[0]):
        b = bits[i]
        sign = (b >> np.uint32(16)) & np.uint32(0x8000)
        a = b & np.uint32(0x7FFFFFFF)
        if a >= np.uint32(0x38800000):                       # a normal half
            v = a - np.uint32(0x38000000)
            v = v + np.uint32(0xFFF) + ((v >> np.uint32(13)) & np.uint32(1))
            h = v >> np.uint32(13)
        elif a <= np.uint32(0x33000000):                     # below half the smallest subnormal
            h = np.uint32(0)
        else:                                                # a subnormal half
            e = a >> np.uint32(23)
            m = (a & np.uint32(0x7FFFFF)) | np.uint32(0x800000)
            shift = np.uint32(126) - e
            h = m >> shift
            rem = m & ((np.uint32(1) << shift) - np.uint32(1))
            halfway = np.uint32(1) << (shift - np.uint32(1))
            if rem > halfway or (rem == halfway and (h & np.uint32(1)) == np.uint32(1)):
                h += np.uint32(1)
        out[i] = np.uint16(sign | h)


#: What the float32 read from :func:`half_bits` must be multiplied by (exact: a power of 2).
HALF_RESCALE = 2.0 ** 112


@numba.njit(cache=True, inline="always")
def half_bits(h):
    """(bits, bad) for the float16 whose bits are ``h`` (uint16): ``bits`` are those of a
    float32 equal to the value times 2**-112 (multiply by :data:`HALF_RESCALE` in floating
    point, which also handles subnormals); ``bad`` is 1 for an infinity or a NaN (exponent
    bits all set; ``bits`` then meaningless), else 0. For the kernels that decode the
    stored coefficients themselves (:mod:`stages.smooth.render`)."""
    h = np.uint32(h)
    bad = np.uint32(1) if h & np.uint32(0x7C00) == np.uint32(0x7C00) else np.uint32(0)
    return ((h & np.uint32(0x7FFF)) << np.uint32(13)) | ((h & np.uint32(0x8000)) << np.uint32(16)), bad


@numba.njit(parallel=True, cache=True)
def _decode(half, out):
    """out[i] = :func:`half_bits` of half[i]; returns how many half[i] are infinities or
    NaNs, whose out[i] is meaningless."""
    bad = 0
    for i in numba.prange(half.shape[0]):
        out[i], b = half_bits(half[i])
        bad += b
    return bad


def refuse_non_finite(name: str, flat: np.ndarray, bad: int) -> None:
    """Raise InputError for ``bad`` float16 infinities or NaNs among ``flat`` (uint16 bits),
    naming the first by its flat index and bits."""
    first = int(np.flatnonzero((flat & 0x7C00) == 0x7C00)[0])
    raise InputError(f"{name}: {bad} float16 infinities or NaNs (first: flat index {first}, "
                     f"bits {int(flat[first]):#06x}); expected finite coefficients")


def to_half(values: np.ndarray) -> np.ndarray:
    """float16 copy of a float32 array (same shape), bit-exact with ``astype(np.float16)``;
    never an infinity or a NaN.

    Raises
    ------
    InputError
        For NaN/inf or magnitudes beyond float16's range.
    """
    x = np.ascontiguousarray(values, dtype=np.float32)
    if x.size and not (np.abs(x).max() <= _HALF_MAX):
        raise InputError(f"values: expected finite magnitudes <= {_HALF_MAX} for float16, "
                         f"got max {np.abs(x).max()}")
    out = np.empty(x.shape, dtype=np.uint16)
    _encode(x.reshape(-1).view(np.uint32), out.reshape(-1))
    return out.view(np.float16)


def from_half(values: np.ndarray, scale: float | np.ndarray = 1.0) -> np.ndarray:
    """float32 copy of a finite float16 array times ``scale`` (broadcast), exact for scale 1.

    Raises
    ------
    InputError
        When a value is an infinity or a NaN (a corrupt coefficient), naming the first.
    """
    h = np.ascontiguousarray(values, dtype=np.float16)
    bits = np.empty(h.shape, dtype=np.uint32)
    flat = h.reshape(-1).view(np.uint16)
    bad = _decode(flat, bits.reshape(-1))
    if bad:
        refuse_non_finite("values", flat, bad)
    out = bits.view(np.float32)
    out *= np.float32(HALF_RESCALE)
    if not (np.isscalar(scale) and scale == 1.0):
        out *= scale
    return out
