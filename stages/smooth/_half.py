"""float32 <-> float16 conversion on all threads (numpy's takes about 30 ns per value here,
more than the matrix products of a fit or a render).

Bit-exact with numpy's ``astype`` (round to nearest, ties to even) for finite values
whose magnitude is below 65520 (the stored coefficients lie in [-1, 1]).
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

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


@intrinsic
def half_to_float(typingctx, h):
    """float32 value of the float16 whose bits are ``h`` (uint16), exact (LLVM's ``fpext
    half to float``: one ``vcvtph2ps`` per 8 values where the CPU has F16C); infinities
    and NaNs come out as such, so callers check the bits first (:data:`EXPONENT_BITS`).
    For the kernels that decode the stored coefficients themselves (:mod:`stages.smooth.render`)."""
    if h != types.uint16:
        return None

    def codegen(context, builder, signature, args):
        return builder.fpext(builder.bitcast(args[0], ir.HalfType()), ir.FloatType())

    return types.float32(types.uint16), codegen


#: A float16 is an infinity or a NaN when ``bits & 0x7FFF >= EXPONENT_BITS`` (exponent all ones).
EXPONENT_BITS = 0x7C00


@numba.njit(parallel=True, cache=True)
def _decode(half, out):
    """out[i] = the float32 value of the float16 bits half[i]; returns how many are
    infinities or NaNs."""
    bad = 0
    for i in numba.prange(half.shape[0]):
        h = half[i]
        out[i] = half_to_float(h)
        if h & np.uint16(0x7FFF) >= np.uint16(EXPONENT_BITS):
            bad += 1
    return bad


def refuse_non_finite(name: str, flat: np.ndarray, bad: int) -> None:
    """Raise InputError for ``bad`` float16 infinities or NaNs among ``flat`` (uint16 bits),
    naming the first by its flat index and bits."""
    first = int(np.flatnonzero((flat & 0x7FFF) >= EXPONENT_BITS)[0])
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
    out = np.empty(h.shape, dtype=np.float32)
    flat = h.reshape(-1).view(np.uint16)
    bad = _decode(flat, out.reshape(-1))
    if bad:
        refuse_non_finite("values", flat, bad)
    if not (np.isscalar(scale) and scale == 1.0):
        out *= scale
    return out
