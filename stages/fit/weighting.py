"""Frame weighting and automatic masks for the fit (issue 2 items 4 and 6).

Outdoor training frames differ in energy by orders of magnitude (sun against
overcast); unweighted least squares would let the brightest frames decide the fit.
Weighting a frame pair multiplies its row of A and its observation by the same
factor, so the weights stay physical and only the balance between frames changes.
"""

from __future__ import annotations

import numpy as np

from stages.errors import InputError, check_array
from stages.fit.params import FRAME_WEIGHTINGS, validate_method


def weights_from_energy(energy: np.ndarray, method: str) -> np.ndarray:
    """Per-frame row factors from each frame's illumination energy.

    Parameters
    ----------
    energy : (N,) float, total radiance of each light (sum over pixels, mean of RGB).
    method : {"none", "energy", "sqrt_energy"}
        ``none``: all ones. ``energy``: ``1 / energy``; ``sqrt_energy``:
        ``1 / sqrt(energy)``, halfway (in log) between the two. Scaled to RMS 1
        over the frames with energy > 0; frames with no energy get 0 (they carry
        no information about the transport).

    Returns
    -------
    (N,) float64, finite, >= 0.
    """
    validate_method("frame_weighting", method, FRAME_WEIGHTINGS)
    energy = check_array("energy", energy, ndim=1, finite=True).astype(np.float64)
    if method == "none":
        return np.ones_like(energy)
    out = np.zeros_like(energy)
    lit = energy > 0
    out[lit] = 1.0 / (energy[lit] if method == "energy" else np.sqrt(energy[lit]))
    if lit.any():
        out /= np.sqrt(np.mean(out[lit] ** 2))
    return out


def frame_weights(lights: np.ndarray, method: str = "energy") -> np.ndarray:
    """Row factors of the fit for a stack of lights (see :func:`weights_from_energy`).

    Parameters
    ----------
    lights : (N, h, w, 3) float, linear radiance lat-long maps.
    method : {"none", "energy", "sqrt_energy"}

    Returns
    -------
    (N,) float64.
    """
    lights = check_array("lights", lights, ndim=4, last=3, finite=True)
    energy = lights.sum(axis=(1, 2), dtype=np.float64).mean(axis=-1)
    return weights_from_energy(energy, method)


def auto_mask(images: np.ndarray, *, black_level: float = 0.0,
              min_variation: float = 1e-4) -> np.ndarray:
    """Pixels worth fitting: lit in some frame and varying across frames (item 6).

    Parameters
    ----------
    images : (N, H, W, 3) float, linear radiance of the scene.
    black_level : float
        A pixel whose every value is <= this is black (never lit).
    min_variation : float
        A pixel whose ``max - min`` over frames is <= this fraction of its maximum
        (every channel) never varies (an emitter, a saturated pixel).

    Returns
    -------
    (H, W) bool, True = fit this pixel.
    """
    images = check_array("images", images, ndim=4, last=3, finite=True)
    if images.shape[0] < 1:
        raise InputError("images: expected at least one frame")
    return range_mask(images.max(axis=0), images.min(axis=0), black_level=black_level,
                      min_variation=min_variation)


def range_mask(hi: np.ndarray, lo: np.ndarray, *, black_level: float = 0.0,
               min_variation: float = 1e-4) -> np.ndarray:
    """:func:`auto_mask` from each pixel's range over the frames (gathered a few frames at a
    time from a stack that does not fit in memory).

    Parameters
    ----------
    hi, lo : (H, W, 3) float, each pixel's largest and smallest value over the frames.
    black_level, min_variation : as :func:`auto_mask`.

    Returns
    -------
    (H, W) bool, True = fit this pixel.
    """
    lit = (hi > black_level).any(axis=-1)
    varies = ((hi - lo) > min_variation * np.abs(hi)).any(axis=-1)
    return lit & varies
