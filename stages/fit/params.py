"""Settings and result of the kernel fit (paper §5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.errors import InputError, check_at_most
from stages.field import KernelField

#: Split-selection strategies of §5.2, by name.
SPLIT_METHODS = ("energy", "exhaustive")
#: A split candidate beats the best so far only if it lowers the residual sum of
#: squares by more than this fraction of ``||b||^2``: exact ties (e.g. halves of a
#: uniformly lit ground region span the same space) go to the first candidate in
#: the order kernel, then rows before columns, whatever the rounding.
SPLIT_TIE = 1e-10
#: Tile edge in city pixels of a tiled fit, either model (the unit of work and of checkpointing).
TILE_SIZE = 32
#: Frame weightings, by name (see :func:`stages.fit.frame_weights`).
FRAME_WEIGHTINGS = ("none", "energy", "sqrt_energy")


def validate_method(name: str, value: str, allowed: tuple[str, ...]) -> str:
    """Return ``value`` if it is one of ``allowed``, else raise :class:`InputError`."""
    if value not in allowed:
        raise InputError(f"{name}: unknown method {value!r}; expected one of {', '.join(allowed)}")
    return value


#: Upper bounds of the fit settings (the paper uses 25 kernels and a few passes).
FIT_LIMITS = {"kernels": 1024, "tolerance": 1.0, "correction_threshold": 1e3,
              "correction_iterations": 100, "refine_passes": 100, "seed": 2**32 - 1}


@dataclass(frozen=True)
class FitParams:
    """Parameters of the per-pixel kernel fit (paper §5.2-5.3).

    Attributes
    ----------
    kernels : int
        K, the most kernels per pixel (paper: 25).
    split : {"energy", "exhaustive"}
        ``energy``: split the kernel of highest area x weight, trying both
        directions (O(K) NNLS solves per pixel, the paper's fast rule);
        ``exhaustive``: try every kernel in both directions (O(K^2)).
    tolerance : float
        A pixel stops splitting once its relative residual
        ``||A w - b|| / ||b||`` (weighted frames, all channels) is <= this.
    validation_fraction : float in [0, 1)
        If > 0, this fraction of the frames (chosen with ``seed``) is held out and
        a pixel stops splitting as soon as a split does not lower the held-out
        error by more than rounding (``SPLIT_TIE`` of the held-out ``||b||^2``; that
        split is undone), so a split that changes nothing, e.g. halving a uniformly
        lit region, always stops; the final weights use every frame.
    frame_weighting : {"none", "energy", "sqrt_energy"}
        ``energy`` divides each frame pair (row of A and b) by its illumination
        energy, so a sunny frame does not outweigh an overcast one by 1e4;
        ``sqrt_energy`` (default) divides by its square root. Measured on the
        demo site through the whole capture chain, held-out relative RMS was
        0.28 (sqrt_energy), 0.31 (none) and 4.9 (energy): full ``1/energy`` lets
        noisy dim frames decide the kernels that hold the sun's path.
    spatial_correction : bool
        Run §5.3 (neighbour layouts, then kernel position refinement).
    correction_threshold : float
        Relative error above which a pixel is corrected.
    correction_iterations : int
        Most passes of the neighbour-layout step.
    refine_positions : bool
        After the neighbour step, move kernels of still-bad pixels by one map
        pixel while the error decreases.
    refine_passes : int
        Most sweeps over a pixel's kernels in the position refinement.
    seed : int
        Seed of the validation split.
    """

    kernels: int = 25
    split: str = "energy"
    tolerance: float = 0.0
    validation_fraction: float = 0.0
    frame_weighting: str = "sqrt_energy"
    spatial_correction: bool = True
    correction_threshold: float = 0.05
    correction_iterations: int = 4
    refine_positions: bool = True
    refine_passes: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if int(self.kernels) != self.kernels or self.kernels < 1:
            raise InputError(f"kernels: expected an integer >= 1, got {self.kernels!r}")
        validate_method("split", self.split, SPLIT_METHODS)
        validate_method("frame_weighting", self.frame_weighting, FRAME_WEIGHTINGS)
        if not (self.tolerance >= 0.0):
            raise InputError(f"tolerance: expected >= 0, got {self.tolerance!r}")
        if not (0.0 <= self.validation_fraction < 1.0):
            raise InputError(
                f"validation_fraction: expected 0 <= value < 1, got {self.validation_fraction!r}")
        if not (self.correction_threshold >= 0.0):
            raise InputError(
                f"correction_threshold: expected >= 0, got {self.correction_threshold!r}")
        if int(self.correction_iterations) != self.correction_iterations or \
                self.correction_iterations < 0:
            raise InputError(
                f"correction_iterations: expected an integer >= 0, got {self.correction_iterations!r}")
        if int(self.refine_passes) != self.refine_passes or self.refine_passes < 0:
            raise InputError(f"refine_passes: expected an integer >= 0, got {self.refine_passes!r}")
        for name, high in FIT_LIMITS.items():
            check_at_most(name, getattr(self, name), high)


@dataclass(frozen=True)
class TileFit:
    """Result of fitting one tile.

    Attributes
    ----------
    field : KernelField
        Kernels of the tile's pixels (``th x tw``).
    error : (th, tw) float32
        Relative residual ``||A w - b|| / ||b||`` over the (weighted) frames and
        the three channels; 0 for masked or black pixels.
    """

    field: KernelField
    error: np.ndarray
