"""Settings of the smooth shared light-transport model (issue 10)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.errors import InputError, check_at_most
from stages.fit.params import validate_method

#: Which part of the sphere the cells cover, by name.
COVERAGES = ("upper", "full")
#: Frame weightings of this model, by name (see :func:`stages.smooth.model.frame_weights`).
SMOOTH_FRAME_WEIGHTINGS = ("median_norm", "none")


def _check_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise InputError(f"{name}: expected an integer >= {low}, got {value!r}")


def _check_positive(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not np.isfinite(value) or value <= 0:
        raise InputError(f"{name}: expected a finite number > 0, got {value!r}")


#: Upper bounds of the smooth model's settings (cells of a 4096-row map, a usable basis).
SMOOTH_LIMITS = {"cell_rows": 1024, "cell_cols": 2048, "rank": 4096, "lambdas": 1e6, "lam": 1e6,
                 "ridge": 1.0, "cv_blocks": 100, "sharp_window": 64, "sharp_factor": 1e6,
                 "neighbours": 1e3, "gram_budget": 1e10}


@dataclass(frozen=True)
class SmoothParams:
    """Parameters of the smooth model: sky cells, smoothness prior, shared basis.

    Attributes
    ----------
    cell_rows : int
        Cells in latitude over the covered band (16 over the upper hemisphere: 5.625
        degrees each). Clamped to the map's resolution by :func:`stages.smooth.grid.cell_grid`.
    cell_cols : int
        Cells in longitude round the full circle (64: 5.625 degrees each). Clamped to the
        map's resolution by :func:`stages.smooth.grid.cell_grid`.
    coverage : {"upper", "full"}
        Cells over the upper hemisphere (light from below the horizon is not modelled)
        or the whole sphere.
    rank : int
        r, the number of components of the shared basis (clamped to the number of cells).
    lambdas : tuple of float
        Cross-validation grid of the smoothness weight lambda (each > 0).
    lam : float or None
        A fixed lambda (> 0): skips cross-validation.
    frame_weighting : {"median_norm", "none"}
        ``median_norm``: frame i weighs ``median(n) / n_i`` with ``n_i = ||B_i||`` over
        the fitted pixels, so each frame's relative error counts the same.
    ridge : float
        Relative ridge (> 0) added to the light metric S: ``ridge * tr(S) / n_cells``
        (S is singular when there are fewer frames than cells).
    cv_blocks : int
        Folds of the cross-validation, >= 2: contiguous blocks of frames (in frame order)
        when no groups (days) are given; with groups, one per group up to this many, runs
        of consecutive groups beyond (a campaign of 40 days: 5 folds of 8 days).
    sharp_window : int
        Side in texels of the window in which pixels sharper than a cell (mirror-like) are
        refined at the training maps' resolution (:mod:`stages.smooth.sharp`); 0: no
        refinement.
    sharp_factor : float
        A pixel is a candidate for that refinement when its training residual exceeds
        this many times the median fitted pixel's (> 0); it keeps the refinement only
        if its held-out error drops.
    sharp_max_fraction : float
        At most this share (0 < x <= 1) of the fitted pixels, those of largest residual,
        are candidates: it bounds the refinement's cost (about 0.1 ms of CPU per
        candidate at 180 frames).
    neighbours : float
        Weight (>= 0) of the prior across pixels (:mod:`stages.smooth.neighbours`): pixels
        of a 5x5 window whose training responses agree share their evidence, edges kept;
        0: every pixel on its own.
    gram_budget : float
        Frames^2 x fitted megapixels (> 0) up to which the image Gram is summed over every
        fitted pixel; above it, over a weighted sample of about ``1e6 gram_budget / N^2``
        pixels (:mod:`stages.smooth.gramsample`): 1e6 is about a minute of a 2-core
        machine, 2,000 frames of 0.25 MP or 200 frames of 25 MP.

    The fit is deterministic: it draws no random numbers, so it takes no seed.
    """

    cell_rows: int = 16
    cell_cols: int = 64
    coverage: str = "upper"
    rank: int = 50
    lambdas: tuple[float, ...] = (0.01, 0.03, 0.1, 0.3, 1.0)
    lam: float | None = None
    frame_weighting: str = "median_norm"
    ridge: float = 1e-6
    cv_blocks: int = 5
    sharp_window: int = 3
    sharp_factor: float = 2.0
    sharp_max_fraction: float = 0.15
    neighbours: float = 1.0
    gram_budget: float = 1e6

    def __post_init__(self) -> None:
        _check_int("cell_rows", self.cell_rows, 1)
        _check_int("cell_cols", self.cell_cols, 1)
        validate_method("coverage", self.coverage, COVERAGES)
        _check_int("rank", self.rank, 1)
        if not isinstance(self.lambdas, tuple) or not self.lambdas:
            raise InputError(f"lambdas: expected a non-empty tuple of numbers > 0, got {self.lambdas!r}")
        for value in self.lambdas:
            _check_positive("lambdas", value)
        if len(set(self.lambdas)) != len(self.lambdas):
            raise InputError(f"lambdas: expected distinct values, got {self.lambdas!r}")
        if self.lam is not None:
            _check_positive("lam", self.lam)
        validate_method("frame_weighting", self.frame_weighting, SMOOTH_FRAME_WEIGHTINGS)
        _check_positive("ridge", self.ridge)
        _check_int("cv_blocks", self.cv_blocks, 2)
        _check_int("sharp_window", self.sharp_window, 0)
        _check_positive("sharp_factor", self.sharp_factor)
        _check_positive("sharp_max_fraction", self.sharp_max_fraction)
        if self.sharp_max_fraction > 1:
            raise InputError(f"sharp_max_fraction: expected a share in (0, 1], got {self.sharp_max_fraction!r}")
        if isinstance(self.neighbours, bool) or not isinstance(self.neighbours, (int, float, np.floating, np.integer)) \
                or not np.isfinite(self.neighbours) or self.neighbours < 0:
            raise InputError(f"neighbours: expected a finite number >= 0, got {self.neighbours!r}")
        _check_positive("gram_budget", self.gram_budget)
        for name, high in SMOOTH_LIMITS.items():
            check_at_most(name, getattr(self, name), high)
