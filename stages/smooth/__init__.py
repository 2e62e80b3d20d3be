"""The smooth shared light-transport model (issue 10): sky cells, a smoothness prior,
one regularised solve shared by every pixel, compressed to a shared basis."""

from stages.smooth.grid import CellGrid, cell_grid, cell_integrals
from stages.smooth.fit import SharedFit, assemble_field, fit_pixels, fit_shared, fit_smooth
from stages.smooth.model import (SmoothBasis, SmoothField, fit_basis, frame_weights, image_gram,
                                 pixel_coefficients)
from stages.smooth.params import SmoothParams
from stages.smooth.sharp import SharpPixels
from stages.smooth.render import project_lights, render_smooth, render_smooth_batch

__all__ = ["CellGrid", "SharedFit", "SharpPixels", "SmoothBasis", "SmoothField", "SmoothParams", "cell_grid", "cell_integrals",
           "assemble_field", "fit_basis", "fit_pixels", "fit_shared", "fit_smooth", "frame_weights", "image_gram",
           "pixel_coefficients", "project_lights", "render_smooth",
           "render_smooth_batch"]
