"""Synthetic camera captures: exposure brackets of a known radiance image, and two
unreliable camera clocks with offsets, jitter and dropped frames (issue 3, item 6).

Pure arrays, every generator seeded. The forward camera model, per channel:
``x = L t`` (linear exposure, full scale = 1), photon noise with ``full_well``
electrons at full scale (Poisson), Gaussian read noise, clipping to [0, 1], the
forward response ``v = x ** (1 / gamma)`` and quantisation to ``bits``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.errors import InputError, check_array


@dataclass(frozen=True)
class BracketCamera:
    """A bracketing camera.

    Attributes
    ----------
    exposure_times : tuple of float, seconds (the paper used four, exponentially increasing).
    full_well : float, electrons at full scale (photon noise; 0 = none).
    read_noise : float, read-noise standard deviation in full-scale units.
    bits : int, quantisation (8 or 16; 0 = none).
    gamma : float, forward response ``v = x ** (1 / gamma)`` (1 = linear sensor).
    """

    exposure_times: tuple[float, ...] = (1 / 4000, 1 / 1000, 1 / 250, 1 / 60)
    full_well: float = 20000.0
    read_noise: float = 0.001
    bits: int = 16
    gamma: float = 1.0


def inverse_gamma_response(gamma: float, samples: int = 1024) -> np.ndarray:
    """The inverse response ``x = v ** gamma`` sampled at ``linspace(0, 1, samples)``.

    Returns
    -------
    (samples,) float64, the ``response=`` argument of :func:`stages.hdr.merge_brackets`.
    """
    return np.linspace(0.0, 1.0, samples) ** gamma


def expose_bracket(radiance: np.ndarray, camera: BracketCamera, *, seed: int) -> np.ndarray:
    """Shoot an exposure bracket of a linear radiance image.

    Parameters
    ----------
    radiance : (H, W, 3) float, linear radiance in full scale per second (>= 0).
    camera : BracketCamera
    seed : seed of the noise generator.

    Returns
    -------
    (E, H, W, 3) float32 normalised camera values in [0, 1], quantised to ``camera.bits``.
    """
    rad = check_array("radiance", radiance, ndim=3, last=3, finite=True).astype(np.float64)
    if np.any(rad < 0):
        raise InputError("radiance: must be >= 0")
    times = np.asarray(camera.exposure_times, dtype=np.float64)
    if times.ndim != 1 or times.size == 0 or np.any(times <= 0):
        raise InputError(f"camera.exposure_times: expected positive seconds, got {camera.exposure_times}")
    rng = np.random.default_rng(seed)
    frames = np.empty((times.size,) + rad.shape, dtype=np.float32)
    levels = float(2 ** camera.bits - 1) if camera.bits else 0.0
    for k, t in enumerate(times):
        x = rad * t
        if camera.full_well > 0:
            # Poisson counts overflow for the sun: clip the mean far above full scale first.
            x = rng.poisson(np.minimum(x, 4.0) * camera.full_well) / camera.full_well
        x = x + rng.normal(0.0, camera.read_noise, x.shape)
        v = np.clip(x, 0.0, 1.0) ** (1.0 / camera.gamma)
        if levels:
            v = np.rint(v * levels) / levels
        frames[k] = v
    return frames


def to_integer(frames: np.ndarray, bits: int) -> np.ndarray:
    """Normalised values in [0, 1] to uint8 / uint16 codes (what a camera file holds)."""
    if bits not in (8, 16):
        raise InputError(f"bits: expected 8 or 16, got {bits}")
    levels = 2 ** bits - 1
    codes = np.rint(np.clip(frames, 0.0, 1.0) * levels)
    return codes.astype(np.uint8 if bits == 8 else np.uint16)


@dataclass(frozen=True)
class TwoClocks:
    """Timestamps two cameras wrote for frames shot at known true times.

    Attributes
    ----------
    sky_index, city_index : (.,) int64, indices into the true times of the frames each camera kept.
    sky_times, city_times : (.,) float64 POSIX seconds, each camera's clock reading.
    offset_s : float, city clock - sky clock (the truth :func:`stages.pair.estimate_clock_offset` recovers).
    """

    sky_index: np.ndarray
    city_index: np.ndarray
    sky_times: np.ndarray
    city_times: np.ndarray
    offset_s: float


def two_clocks(true_times, *, sky_error_s: float, city_error_s: float, jitter_s: float,
               drop_fraction: float, seed: int) -> TwoClocks:
    """Stamp frames shot simultaneously by both cameras with two unreliable clocks.

    Parameters
    ----------
    true_times : (N,) float POSIX seconds (true UTC) of the shots.
    sky_error_s, city_error_s : constant error of each clock (clock - true), seconds.
    jitter_s : each stamp also gets uniform noise in [-jitter_s, +jitter_s].
    drop_fraction : fraction of frames each camera loses (chosen independently per camera).
    seed : seed of the generator.

    Returns
    -------
    TwoClocks
    """
    t = check_array("true_times", true_times, ndim=1, finite=True).astype(np.float64)
    if not 0.0 <= drop_fraction < 1.0 or jitter_s < 0:
        raise InputError(f"drop_fraction/jitter_s: expected [0, 1) and >= 0, got {drop_fraction}, {jitter_s}")
    rng = np.random.default_rng(seed)
    n_drop = int(round(drop_fraction * t.size))

    def kept() -> np.ndarray:
        return np.sort(rng.permutation(t.size)[n_drop:])

    si, ci = kept(), kept()
    sky = t[si] + sky_error_s + rng.uniform(-jitter_s, jitter_s, si.size)
    city = t[ci] + city_error_s + rng.uniform(-jitter_s, jitter_s, ci.size)
    return TwoClocks(sky_index=si, city_index=ci, sky_times=sky, city_times=city,
                     offset_s=float(city_error_s - sky_error_s))
