"""Colour of linear scene-referred RGB: sRGB / Rec. 709 primaries, D65 white (docs/CONVENTIONS.md)."""

from __future__ import annotations

import numpy as np

#: Rec. 709 (ITU-R BT.709-6, item 3.3) luminance weights of linear R, G, B: Y = w . RGB.
REC709_LUMA = np.array([0.2126, 0.7152, 0.0722])
REC709_LUMA.setflags(write=False)


def luminance(rgb: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """Relative luminance Y of linear Rec. 709 RGB.

    Parameters
    ----------
    rgb : (..., 3) linear radiance.
    dtype : float dtype of the product (pixels and weights are cast to it); float32 keeps a
        large float32 map's luminance in float32.

    Returns
    -------
    (...,) array of ``dtype``, same units as ``rgb``.
    """
    return np.asarray(rgb, dtype=dtype) @ REC709_LUMA.astype(dtype)
