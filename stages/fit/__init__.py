"""Kernel fit of the reflectance field (paper §5): subdivision, NNLS, spatial correction."""

from stages.fit.params import FitParams, TileFit
from stages.fit.subdivision import fit_field, fit_tile
from stages.fit.weighting import auto_mask, frame_weights

__all__ = ["FitParams", "TileFit", "auto_mask", "fit_field", "fit_tile", "frame_weights"]
