"""Which pixels the smooth fit's image Gram is summed over, and with what weight (issue 17).

The image Gram ``B_c B_c'`` (:func:`stages.smooth.model.image_gram`) costs frames^2 x
pixels multiply-adds per channel: 1024x768 pixels at 5,000 frames is 6e13, most of a fit
and growing with the square of a campaign's frames. Above a budget of frames^2 x pixels
(:attr:`stages.smooth.params.SmoothParams.gram_budget`) it is estimated from a weighted
sample of the fitted pixels, ``sum_j w_j b_j b_j'`` (Horvitz-Thompson):

- pixel j is drawn with probability ``pi_j`` proportional to half its share of the images'
  energy ``e_j = ||b_j||^2`` and half an even share (length-squared sampling, which gives
  the Gram's bright pixels the draws their weight in it needs, mixed with an even share so
  that no pixel's weight exceeds twice the even one), and weighs ``1 / pi_j``;
- pixels whose ``pi_j`` would reach 1 are taken surely, with weight 1, and the rest drawn
  from what remains of the budget;
- the draws are systematic along raster order, from one fixed offset: deterministic (the
  fit draws no random numbers) and spread evenly over the image.

Everything below the budget is summed exactly: weight 1 on every fitted pixel.
"""

from __future__ import annotations

import numpy as np

from stages.errors import InputError, check_array

#: The fewest pixels a sampled Gram is summed over, whatever the budget.
MIN_GRAM_PIXELS = 16384


def gram_weights(mask: np.ndarray, energy: np.ndarray, n_frames: int, budget: float) -> np.ndarray:
    """Each pixel's weight in the image Gram: 1 on every fitted pixel, or a weighted sample.

    Parameters
    ----------
    mask : (H, W) bool, True = fitted pixel.
    energy : (H, W) float, >= 0, each pixel's ``sum over frames and channels of b^2``
        (linear radiance squared) over the training frames.
    n_frames : N, the training frames.
    budget : frames^2 x pixels the exact Gram may cost; above it, about
        ``budget / N^2`` pixels (at least :data:`MIN_GRAM_PIXELS`) are summed.

    Returns
    -------
    (H, W) float32, 0 off the sample, ``1 / pi_j`` on it (1 for the pixels taken surely);
    ``mask`` as 0/1 when the exact Gram fits the budget.
    """
    mask = check_array("mask", mask, ndim=2)
    if mask.dtype != np.bool_:
        raise InputError(f"mask: expected bool, got {mask.dtype}")
    energy = check_array("energy", energy, ndim=2, finite=True)
    if energy.shape != mask.shape:
        raise InputError(f"energy: expected {mask.shape} to match the mask, got {energy.shape}")
    if (energy < 0).any():
        raise InputError("energy: expected sums of squares >= 0")
    if not budget > 0:
        raise InputError(f"budget: expected frames^2 x pixels > 0, got {budget!r}")
    fitted = np.flatnonzero(mask.ravel())
    draws = max(MIN_GRAM_PIXELS, int(budget // max(n_frames, 1) ** 2))
    weights = np.zeros(mask.size, np.float32)
    if float(n_frames) ** 2 * len(fitted) <= budget or draws >= len(fitted):
        weights[fitted] = 1.0
        return weights.reshape(mask.shape)
    e = energy.ravel()[fitted].astype(np.float64)
    share = np.full(len(fitted), 1.0 / len(fitted))
    if e.sum() > 0:
        share = 0.5 * e / e.sum() + 0.5 * share
    pi = _inclusion(share, draws)
    sure = pi >= 1.0
    weights[fitted[sure]] = 1.0
    drawn = _systematic(pi[~sure])
    weights[fitted[~sure][drawn]] = (1.0 / pi[~sure][drawn]).astype(np.float32)
    return weights.reshape(mask.shape)


def _inclusion(share: np.ndarray, draws: int) -> np.ndarray:
    """Inclusion probabilities proportional to ``share`` summing to ``draws``, capped at 1
    (the capped pixels' excess spread over the rest until none passes 1)."""
    pi = np.zeros_like(share)
    sure = np.zeros(len(share), bool)
    while True:
        left = draws - int(sure.sum())
        rest = ~sure
        pi[rest] = share[rest] * (left / share[rest].sum())
        over = rest & (pi >= 1.0)
        if not over.any():
            pi[sure] = 1.0
            return pi
        sure |= over


def _systematic(pi: np.ndarray) -> np.ndarray:
    """(k,) bool: the pixels hit by points ``0.5, 1.5, ...`` along the cumulated ``pi``
    (each ``pi < 1``, so a pixel is hit at most once)."""
    upper = np.cumsum(pi)
    lower = upper - pi
    return np.floor(upper - 0.5) > np.floor(lower - 0.5)
