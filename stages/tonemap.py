"""Tone mapping of linear HDR frames to 8-bit sRGB for video and contact sheets.

Three steps, each a pure function: an exposure scale (from the statistics of the
whole sequence, so frames do not flicker), a global operator chosen by name from
:data:`OPERATORS` (the name a config file holds), and the sRGB encoding of
colour-science (IEC 61966-2-1), quantised to ``uint8``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from stages.colour import luminance
from stages.errors import InputError, check_array

#: Reinhard et al. (2002) "key": the display value the log-average luminance maps to.
DEFAULT_KEY = 0.18


def _exposure_key(y: np.ndarray, key: float, percentile: float) -> float:
    return key / float(np.exp(np.mean(np.log(y))))


def _exposure_percentile(y: np.ndarray, key: float, percentile: float) -> float:
    return 1.0 / float(np.percentile(y, percentile))


#: Ways to choose an exposure from a sequence's luminances, by name.
EXPOSURE_METHODS: dict[str, Callable[[np.ndarray, float, float], float]] = {
    "key": _exposure_key,
    "percentile": _exposure_percentile,
}


def exposure_from_statistics(frames: np.ndarray, *, method: str = "key", key: float = DEFAULT_KEY,
                             percentile: float = 99.0) -> float:
    """One exposure scale for a whole sequence (no flicker between frames).

    Parameters
    ----------
    frames : (..., 3) array of linear radiance, any leading shape (one frame or a stack).
    method : {"key", "percentile"}
        "key": Reinhard et al. (2002): ``key / exp(mean(log Y))`` over the lit pixels
        (Y > 0), so the log-average luminance lands on ``key``.
        "percentile": the ``percentile``-th luminance of the lit pixels maps to 1.
    key : float
        Target of the log-average, in display units (0.18 = middle grey).
    percentile : float
        In (0, 100], for method "percentile".

    Returns
    -------
    float > 0, the factor to multiply radiance by. 1.0 when no pixel is lit (an
    all-black sequence, e.g. a bar behind the scene).
    """
    arr = check_array("frames", frames, last=3, finite=True)
    if method not in EXPOSURE_METHODS:
        raise InputError(f"exposure method: expected one of {sorted(EXPOSURE_METHODS)}, got {method!r}")
    if not key > 0 or not 0 < percentile <= 100:
        raise InputError(f"exposure: expected key > 0 and 0 < percentile <= 100, got {key}, {percentile}")
    y = luminance(arr).ravel()
    y = y[y > 0]
    if y.size == 0:
        return 1.0
    return EXPOSURE_METHODS[method](y, key, percentile)


def _linear(rgb: np.ndarray) -> np.ndarray:
    return rgb


def _reinhard(rgb: np.ndarray) -> np.ndarray:
    import colour_hdri  # imported on use: colour pulls in matplotlib (~1 s of CLI start-up)

    return colour_hdri.tonemapping_operator_simple(rgb)


def _reinhard2004(rgb: np.ndarray) -> np.ndarray:
    # Adapts to each image's own statistics: can flicker over a sequence.
    import colour_hdri  # imported on use (start-up time)

    return colour_hdri.tonemapping_operator_Reinhard2004(np.maximum(rgb, 1e-12), f=0.0, m=0.3)


def _filmic(rgb: np.ndarray) -> np.ndarray:
    import colour_hdri  # imported on use (start-up time)

    return colour_hdri.tonemapping_operator_filmic(rgb)


#: Global tone-mapping operators by config name; each maps exposed linear RGB
#: (>= 0) to display-linear RGB, clipped to [0, 1] afterwards.
OPERATORS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "linear": _linear,              # clip only
    "reinhard": _reinhard,          # Reinhard et al. 2002, global: x / (1 + x)
    "reinhard2004": _reinhard2004,  # Reinhard & Devlin 2004 (colour-hdri), per image
    "filmic": _filmic,              # Hable 2010 (colour-hdri)
}


def check_operator(name: str) -> str:
    """Return ``name`` if it is in :data:`OPERATORS`, else raise :class:`InputError` listing them."""
    if name not in OPERATORS:
        raise InputError(f"tone-mapping operator: expected one of {sorted(OPERATORS)}, got {name!r}")
    return name


def apply_operator(rgb: np.ndarray, operator: str = "filmic", *, exposure: float = 1.0) -> np.ndarray:
    """Exposed and tone-mapped display-linear RGB in [0, 1].

    Parameters
    ----------
    rgb : (..., 3) linear radiance (negative values are clipped to 0 first).
    operator : name in :data:`OPERATORS`.
    exposure : float > 0, multiplies the radiance before the operator.

    Returns
    -------
    (..., 3) float64 in [0, 1].
    """
    arr = check_array("rgb", rgb, last=3, finite=True)
    check_operator(operator)
    if not (np.isfinite(exposure) and exposure > 0):
        raise InputError(f"exposure: expected a finite value > 0, got {exposure!r}")
    x = np.maximum(np.asarray(arr, dtype=np.float64) * exposure, 0.0)
    return np.clip(OPERATORS[operator](x), 0.0, 1.0)


def encode_srgb(display: np.ndarray) -> np.ndarray:
    """sRGB-encode display-linear values in [0, 1] and quantise to ``uint8``.

    Uses ``colour.cctf_encoding(..., function="sRGB")`` (IEC 61966-2-1); values
    outside [0, 1] are clipped; rounding to nearest.
    """
    import colour  # imported on use (start-up time)

    v = colour.cctf_encoding(np.clip(np.asarray(display, dtype=np.float64), 0.0, 1.0), function="sRGB")
    return np.round(np.clip(v, 0.0, 1.0) * 255.0).astype(np.uint8)


def tonemap(rgb: np.ndarray, operator: str = "filmic", *, exposure: float | None = None) -> np.ndarray:
    """Linear HDR frame(s) to 8-bit sRGB: exposure, operator, encoding.

    Parameters
    ----------
    rgb : (H, W, 3) or (F, H, W, 3) linear radiance.
    operator : name in :data:`OPERATORS`.
    exposure : float, optional
        Radiance scale; default :func:`exposure_from_statistics` of ``rgb`` (all frames
        together, so a sequence gets one exposure).

    Returns
    -------
    uint8 array of the input's shape.
    """
    if exposure is None:
        exposure = exposure_from_statistics(rgb)
    return encode_srgb(apply_operator(rgb, operator, exposure=exposure))
