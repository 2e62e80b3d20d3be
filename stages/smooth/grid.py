"""Sky cells of the smooth model: integer map-pixel rectangles over the lit band (issue 10, item 1).

A cell's value under a lat-long map is the sum of radiance x pixel solid angle over
its pixels (radiance x sr), summed in float64, so the model's
unknowns are transport densities per unit of incident power and smoothness across
cells of different solid angle means something. Cells are numbered row-major: cell
``k = i * cols + j`` is cell row i (from the zenith down) and column j (left to
right, the map's column order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import check_latlong_shape, solid_angles
from stages.smooth.params import SmoothParams


@dataclass(frozen=True)
class CellGrid:
    """A grid of cells on an ``(map_height, map_width)`` lat-long map.

    Attributes
    ----------
    map_height, map_width : int
        The lat-long size the cells index.
    row_edges : (rows + 1,) int64, map-pixel row bounds of the cell rows (half-open).
    col_edges : (cols + 1,) int64, map-pixel column bounds of the cell columns.
    """

    map_height: int
    map_width: int
    row_edges: np.ndarray
    col_edges: np.ndarray

    @property
    def rows(self) -> int:
        """Cell rows."""
        return len(self.row_edges) - 1

    @property
    def cols(self) -> int:
        """Cell columns."""
        return len(self.col_edges) - 1

    @property
    def n_cells(self) -> int:
        """Number of cells, ``rows * cols``."""
        return self.rows * self.cols

    def rects(self) -> np.ndarray:
        """(n_cells, 4) int64 ``(row0, row1, col0, col1)`` of every cell, row-major."""
        r0, c0 = np.meshgrid(self.row_edges[:-1], self.col_edges[:-1], indexing="ij")
        r1, c1 = np.meshgrid(self.row_edges[1:], self.col_edges[1:], indexing="ij")
        return np.stack([r0.ravel(), r1.ravel(), c0.ravel(), c1.ravel()], axis=1)

    def laplacian(self) -> np.ndarray:
        """Graph Laplacian of the 4-neighbour cell grid, wrapping in longitude.

        The Kronecker sum of a path over the cell rows and a cycle over the cell
        columns (two columns: one edge; one column: none).

        Returns
        -------
        (n_cells, n_cells) float64, symmetric positive semi-definite; its null space
        is the constant vector (the grid is connected).
        """
        return (np.kron(_path_laplacian(self.rows), np.eye(self.cols))
                + np.kron(np.eye(self.rows), _cycle_laplacian(self.cols)))

    def laplacian_eigen(self) -> tuple[np.ndarray, np.ndarray]:
        """Eigen-decomposition of :meth:`laplacian` from those of its two factors.

        Returns
        -------
        values : (n_cells,) float64, ascending; ``values[0] == 0`` (the constant vector).
        vectors : (n_cells, n_cells) float64 orthonormal columns, ``vectors[:, 0]``
            the constant ``1 / sqrt(n_cells)``.
        """
        er, qr = np.linalg.eigh(_path_laplacian(self.rows))
        ec, qc = np.linalg.eigh(_cycle_laplacian(self.cols))
        values = (er[:, None] + ec[None, :]).ravel()
        vectors = np.kron(qr, qc)
        order = np.argsort(values, kind="stable")
        values, vectors = values[order], vectors[:, order]
        values[0] = 0.0
        vectors[:, 0] = 1.0 / np.sqrt(self.n_cells)
        return values, vectors


def _path_laplacian(n: int) -> np.ndarray:
    lap = np.zeros((n, n))
    i = np.arange(n - 1)
    lap[i, i + 1] = lap[i + 1, i] = -1.0
    lap[np.diag_indices(n)] = -lap.sum(axis=1)
    return lap


def _cycle_laplacian(n: int) -> np.ndarray:
    if n <= 2:
        return _path_laplacian(n)
    lap = _path_laplacian(n)
    lap[0, n - 1] = lap[n - 1, 0] = -1.0
    lap[0, 0] = lap[n - 1, n - 1] = 2.0
    return lap


def cell_grid(map_height: int, params: SmoothParams) -> CellGrid:
    """The cell grid of ``params`` on ``(map_height, 2 map_height)`` maps.

    The covered band is the upper half of the rows (``map_height // 2``: an odd
    middle row, straddling the horizon, is left out) or every row; rows and columns
    are split as evenly as whole map pixels allow, and their counts are clamped to
    the band's rows and the map's columns (a 64x32 map's upper hemisphere holds at
    most 16 cell rows).

    Parameters
    ----------
    map_height : int, lat-long height h (width 2h).
    params : SmoothParams

    Returns
    -------
    CellGrid
    """
    if isinstance(map_height, bool) or not isinstance(map_height, (int, np.integer)) or map_height < 2:
        raise InputError(f"map_height: expected an integer >= 2, got {map_height!r}")
    if not isinstance(params, SmoothParams):
        raise InputError(f"params: expected SmoothParams, got {type(params).__name__}")
    h, w = int(map_height), 2 * int(map_height)
    band = h // 2 if params.coverage == "upper" else h
    rows = min(params.cell_rows, band)
    cols = min(params.cell_cols, w)
    row_edges = np.round(np.linspace(0, band, rows + 1)).astype(np.int64)
    col_edges = np.round(np.linspace(0, w, cols + 1)).astype(np.int64)
    return CellGrid(h, w, row_edges, col_edges)


def check_grid_maps(lights, grid: CellGrid) -> np.ndarray:
    """``lights`` as an (N, h, 2h, 3) finite array of the grid's map size, or InputError."""
    if not isinstance(grid, CellGrid):
        raise InputError(f"grid: expected a CellGrid, got {type(grid).__name__}")
    arr = check_array("lights", lights, ndim=4, last=3, finite=True)
    h, w = check_latlong_shape("lights", arr.shape)
    if (h, w) != (grid.map_height, grid.map_width):
        raise InputError(f"lights: the cell grid is on {grid.map_width}x{grid.map_height} maps, "
                         f"got {w}x{h} (shape {arr.shape})")
    return arr


@numba.njit(cache=True)
def _cell_sums(lights, omega, row_edges, col_edges, out):
    """out[f, i cols + j, ch] = sum over the cell's map pixels of lights[f, row, col, ch]
    x omega[row], float64: per map row the column sums of each cell, times that row's
    solid angle. out (F, n_cells, 3) float64, zeroed. Serial: about 0.1 ms a 512x256 map,
    less than a parallel launch costs on a busy machine."""
    rows, cols = row_edges.shape[0] - 1, col_edges.shape[0] - 1
    for f in range(lights.shape[0]):
        for i in range(rows):
            for r in range(row_edges[i], row_edges[i + 1]):
                o = omega[r]
                for j in range(cols):
                    a0 = 0.0
                    a1 = 0.0
                    a2 = 0.0
                    for c in range(col_edges[j], col_edges[j + 1]):
                        a0 += np.float64(lights[f, r, c, 0])
                        a1 += np.float64(lights[f, r, c, 1])
                        a2 += np.float64(lights[f, r, c, 2])
                    k = i * cols + j
                    out[f, k, 0] += a0 * o
                    out[f, k, 1] += a1 * o
                    out[f, k, 2] += a2 * o


def cell_integrals(lights: np.ndarray, grid: CellGrid) -> np.ndarray:
    """Power of every cell of every map: sum of radiance x pixel solid angle.

    Parameters
    ----------
    lights : (N, h, w, 3) finite float, linear radiance lat-long maps of the grid's size.
    grid : CellGrid

    Returns
    -------
    (N, n_cells, 3) float64, radiance x sr, cells row-major; summed in float64 straight
    from the maps (one serial numba pass over the covered rows, no summed-area table: issue 22
    measured 0.24 ms against 31 ms for one 512x256 map).
    """
    arr = check_grid_maps(lights, grid)
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    omega = solid_angles(grid.map_height)
    out = np.zeros((arr.shape[0], grid.n_cells, 3))
    _cell_sums(arr, omega, np.ascontiguousarray(grid.row_edges, dtype=np.int64),
               np.ascontiguousarray(grid.col_edges, dtype=np.int64), out)
    return out
