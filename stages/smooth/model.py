"""The smooth shared light-transport model: one regularised solve for every pixel (issue 10).

Per channel c, with A_c the (N, n_cells) cell integrals of the training lights
(:func:`stages.smooth.grid.cell_integrals`), F the diagonal frame weights and B_c the
(N, P) observations of the fitted pixels, the transport of every pixel is

    T_c = K_c B_c,    K_c = (G_c + lam s_c R)^-1 A_c' F^2,    G_c = A_c' F^2 A_c,

with R the graph Laplacian of the cell grid and ``s_c = tr(G_c) / tr(R)`` (so lambda
is dimensionless): one operator K_c serves every pixel. It is computed in closed form
in the Laplacian's eigenbasis (known from its two 1-D factors), where the normal
equations reduce to an N x N ridge problem, eigen-decomposed once per channel and
fold for every lambda (:class:`_Solver`); this equals the Cholesky solution of
``G_c + lam s_c R`` (positive definite for every lam > 0) without any n_cells x n_cells
factorisation. Lambda is chosen by cross-validation over blocks of time (days), scored by the
median held-out image relative RMS computed from the N x N image Grams
``B_c B_c'`` alone. The transports are then compressed to a shared basis in the light
metric ``S`` (mean of ``f_i^2 a a'`` over the weighted training rows, plus a ridge):
the top r eigenvectors U of ``sum_c S^1/2 K_c (B_c B_c') K_c' S^1/2`` give the basis
``V = S^-1/2 U`` and each pixel's coefficients ``C_c = U' S^1/2 K_c B_c``, stored as
float16 with a per-pixel float32 scale. Rendering a light l is then ``max(0, C_c . V' l_c)``
(:mod:`stages.smooth.render`).

Everything per pixel is one matrix product against N x r or N x N matrices, so the
image side parallelises by tiles: :func:`image_gram` of disjoint tiles add up, and
:func:`pixel_coefficients` runs per tile with the shared :class:`SmoothBasis`
(:mod:`stages.smooth.fit` puts the whole fit together).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from stages.errors import InputError, check_array
from stages.latlong import check_latlong_shape
from stages.smooth._half import from_half, to_half
from stages.smooth.grid import CellGrid, cell_grid, cell_integrals
from stages.smooth.params import SmoothParams
from stages.threads import blas_on_all_cores

if TYPE_CHECKING:
    from stages.smooth.sharp import SharpPixels  # noqa: F401 (annotation only: sharp imports this module)

_PIXEL_CHUNK = 8192  # pixels per matrix product (bounds the float64 temporaries)
#: Bytes of one channel's float32 values in a chunk: 8192 pixels up to 256 frames, 1198 at
#: 1750 (issue 17: a sample of thousands of frames is not copied whole per channel).
_CHUNK_BYTES = 8 * 2 ** 20
_MIN_CHUNK = 256
#: Bound on ``max |G32 - G64| / max |G64|`` of :func:`image_gram`'s float32 chunk products
#: against the float64 Gram (float32's 6e-8 grown by the sums over a chunk's pixels).
GRAM_RTOL = 1e-5


@dataclass(frozen=True)
class SmoothBasis:
    """The shared part of the smooth fit (from the lights and the N x N image Grams).

    Attributes
    ----------
    grid : CellGrid
    basis : (n_cells, r) float32, ``V = S^-1/2 U``: component k's transport density per cell.
    projector : (3, r, N) float64, ``U' S^1/2 K_c``: a pixel's coefficients in channel c
        are ``projector[c] @ B_c`` (B_c: its N training values of channel c).
    lam : float, the lambda used.
    cv_curve : dict float -> float, median held-out image relative RMS per lambda
        (empty when lambda was fixed).
    component_energy : (r,) float64, share of the weighted transport energy (trace of
        the compressed Gram) each component holds, descending.
    frame_weights : (N,) float64, the frame weights f used.
    sharp_cut : float, training residual above which a pixel is a candidate for the
        sharp refinement (:func:`stages.smooth.sharp.sharp_cut`); inf: none is.
    """

    grid: CellGrid
    basis: np.ndarray
    projector: np.ndarray
    lam: float
    cv_curve: dict
    component_energy: np.ndarray
    frame_weights: np.ndarray
    sharp_cut: float = float("inf")

    @property
    def rank(self) -> int:
        """r, the number of components."""
        return int(self.basis.shape[1])


@dataclass(frozen=True)
class SmoothField:
    """A fitted smooth reflectance field of an ``(height, width)`` image.

    Attributes
    ----------
    height, width : int, image size.
    map_height, map_width : int, lat-long size of the training maps (the grid's).
    grid : CellGrid
    basis : (n_cells, r) float32, the shared basis V.
    coeffs : (height * width, 3, r) float16, per pixel and channel, divided by ``scale``
        (masked pixels zero); pixels row-major.
    scale : (height * width,) float32, per-pixel scale: coefficients = ``coeffs * scale``.
    lam : float, the smoothness weight of the fit.
    sharp : SharpPixels or None, the pixels refined at texel resolution
        (:mod:`stages.smooth.sharp`, image indices); None: none.
    """

    height: int
    width: int
    map_height: int
    map_width: int
    grid: CellGrid
    basis: np.ndarray
    coeffs: np.ndarray
    scale: np.ndarray
    lam: float
    sharp: SharpPixels | None = None

    @property
    def rank(self) -> int:
        """r, the number of components."""
        return int(self.basis.shape[1])

    def nbytes(self) -> int:
        """Bytes of the field's arrays (coefficients, scales, basis, cell edges, sharp pixels)."""
        return int(self.coeffs.nbytes + self.scale.nbytes + self.basis.nbytes
                   + self.grid.row_edges.nbytes + self.grid.col_edges.nbytes
                   + (0 if self.sharp is None else self.sharp.nbytes()))


def _progress(progress: Callable[[str], None] | None, message: str) -> None:
    if progress is not None:
        progress(message)


def _pixel_index(shape: tuple[int, int], mask: np.ndarray | None) -> np.ndarray | None:
    """Flat indices of the mask's pixels, or None for every pixel."""
    if mask is None:
        return None
    m = check_array("mask", mask, ndim=2)
    if m.dtype != np.bool_ or m.shape != shape:
        raise InputError(f"mask: expected a {shape} bool array, got {m.dtype} of shape {m.shape}")
    return np.flatnonzero(m)


def _chunks(n_pixels: int, index: np.ndarray | None, n_frames: int):
    """Yield selections (slices, or index arrays of the mask) of at most _PIXEL_CHUNK pixels,
    fewer when one channel of ``n_frames`` frames would pass :data:`_CHUNK_BYTES` in float32."""
    total = n_pixels if index is None else len(index)
    step = max(_MIN_CHUNK, min(_PIXEL_CHUNK, _CHUNK_BYTES // (4 * max(n_frames, 1))))
    for p0 in range(0, total, step):
        p1 = min(p0 + step, total)
        yield slice(p0, p1) if index is None else index[p0:p1]


def _channel_blocks(flat: np.ndarray, sel, name: str) -> list[np.ndarray]:
    """Per channel the (N, P) contiguous values (float32, or float64 for float64 images) of
    the selected pixels, raising on NaN/inf."""
    dtype = np.float64 if flat.dtype == np.float64 else np.float32
    blocks = [np.ascontiguousarray(flat[:, sel, c], dtype=dtype) for c in range(3)]
    for block in blocks:
        if not np.isfinite(block).all():
            bad = np.flatnonzero(~np.isfinite(block).all(axis=0))
            first = (sel.start + bad[0]) if isinstance(sel, slice) else sel[bad[0]]
            raise InputError(f"{name}: NaN/inf values at {len(bad)} pixels (first: flat pixel {first}); "
                             "mask them before the fit")
    return blocks


def _check_images(images) -> np.ndarray:
    arr = check_array("images", images, ndim=4, last=3)
    if not np.issubdtype(arr.dtype, np.floating):
        raise InputError(f"images: expected float linear radiance, got {arr.dtype}")
    return arr


def image_gram(images: np.ndarray, mask: np.ndarray | None = None,
               rows: np.ndarray | None = None, weights: np.ndarray | None = None,
               dtype=np.float64) -> np.ndarray:
    """Per-channel Gram matrices ``B_c B_c'`` of a stack of images over the mask's pixels.

    Parameters
    ----------
    images : (N, H, W, 3) float, linear radiance of the scene (or one tile of it).
    mask : (H, W) bool, optional, True = pixel fitted (default: every pixel).
    rows : (n,) int, optional, the frames whose rows are wanted (default: all): a refit
        with appended frames computes only theirs.
    weights : (H, W) float, optional, instead of ``mask``: ``sum_j w_j b_j b_j'`` over the
        pixels of non-zero weight (a sampled Gram, :mod:`stages.smooth.gramsample`, or the
        signed difference of two weightings).
    dtype : the sums' dtype: float64, or float32 for one block's partial of a Gram whose
        blocks are then summed in float64 (half the memory of a partial at thousands of
        frames).

    Returns
    -------
    (3, n, N) ``dtype`` (n = N without ``rows``), the chunks of pixels (:func:`_chunks`)
    summed. Each chunk's product is in the images' precision: float32 images
    (the training stack's) take SGEMM, half DGEMM's time, within :data:`GRAM_RTOL` of the
    float64 Gram (issue 22: 2e-7 measured, lambda unchanged); float64 images a float64 product.
    Grams of disjoint tiles add up to the Gram of their union.
    """
    arr = _check_images(images)
    n, h, w, _ = arr.shape
    if weights is None:
        index, scale = _pixel_index((h, w), mask), None
    else:
        if mask is not None:
            raise InputError("image_gram: give mask or weights, not both")
        scale = check_array("weights", weights, ndim=2, finite=True)
        if scale.shape != (h, w):
            raise InputError(f"weights: expected ({h}, {w}) to match the images, got {scale.shape}")
        index = np.flatnonzero(scale.ravel())
        scale = scale.ravel()
    picked = None if rows is None else np.asarray(rows, dtype=np.int64)
    if picked is not None and picked.size and (picked.min() < 0 or picked.max() >= n):
        raise InputError(f"rows: frame indices must lie in 0..{n - 1}")
    flat = arr.reshape(n, h * w, 3)
    gram = np.zeros((3, n if picked is None else len(picked), n), dtype)
    for sel in _chunks(h * w, index, n):
        for c, block in enumerate(_channel_blocks(flat, sel, "images")):
            left = block if picked is None else block[picked]
            if scale is not None:
                left = left * scale[sel].astype(block.dtype)
            gram[c] += left @ block.T
    return gram


def frame_weights(gram: np.ndarray, method: str) -> np.ndarray:
    """Frame weights from the image Grams (issue 10, item 2).

    Parameters
    ----------
    gram : (3, N, N) float64 from :func:`image_gram`.
    method : {"median_norm", "none"}
        ``median_norm``: ``f_i = median(n) / n_i`` with ``n_i = ||B_i||`` over the
        fitted pixels and channels (median over the frames with n_i > 0); a black
        frame gets 0. ``none``: all ones.

    Returns
    -------
    (N,) float64, finite, >= 0.
    """
    norms = np.sqrt(np.maximum(np.einsum("cii->i", gram), 0.0))
    if method == "none":
        return np.ones_like(norms)
    if method != "median_norm":
        raise InputError(f"frame_weighting: unknown method {method!r}; expected median_norm or none")
    lit = norms > 0
    out = np.zeros_like(norms)
    if lit.any():
        out[lit] = np.median(norms[lit]) / norms[lit]
    return out


def _scaled(aq: np.ndarray, evals: np.ndarray) -> np.ndarray:
    """(k, m - 1) ``aq[:, 1:] e+^-1/2``: rows in the Laplacian's eigenbasis, scaled."""
    return aq[:, 1:] / np.sqrt(evals[1:])


def _thin_svd(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``S^2``, ``U`` and ``V S`` of the thin SVD ``z = U S V'`` of a (n, q) matrix, from the
    eigen-decomposition of the smaller of ``z z'`` and ``z' z`` (far cheaper than an SVD
    when n and q differ a lot); components with ``S^2 <= eps max(S^2)`` are dropped when
    ``U`` has to be recovered by dividing by S (they carry nothing: ``V S`` vanishes)."""
    n, q = z.shape
    if n <= q:
        s2, u = np.linalg.eigh(z @ z.T)
        return np.maximum(s2, 0.0), u, z.T @ u
    s2, v = np.linalg.eigh(z.T @ z)
    keep = s2 > np.finfo(float).eps * max(float(s2.max()), np.finfo(float).tiny)
    s2, v = s2[keep], v[:, keep]
    sigma = np.sqrt(s2)
    return s2, (z @ v) / sigma, v * sigma


class _Solver:
    """Closed-form smooth least squares of one channel on a set of frames, for any lambda.

    Minimises ``||F (A t - b)||^2 + lam s t' R t`` with ``s = tr(G) / tr(R)`` in the
    eigenbasis ``R = Q diag(e) Q'`` of the Laplacian: ``t = u a + Q+ e+^-1/2 w``, with
    ``u`` the constant direction (unpenalised, eliminated in closed form) and ``w`` the
    other coordinates scaled so that the prior is ``lam s ||w||^2``. With
    ``Zs = P F A Q+ e+^-1/2`` (P projects out ``x = F A u``) the minimiser is the ridge
    solution ``w = Zs' (Zs Zs' + lam s I)^-1 F b`` (push-through of the normal equations
    ``(G + lam s R) t = A' F^2 b``), and ``a = x' (F b - F A Q+ e+^-1/2 w) / x'x``; every
    lambda then costs products with the thin SVD ``Zs = U S V'`` (p = min(N, m - 1)
    components): ``Zs' (Zs Zs' + lam s I)^-1 = V S (S^2 + lam s)^-1 U'`` exactly; once the
    frames outnumber the cells the SVD comes from the (m - 1) x (m - 1) cell-space matrix
    ``Zs' Zs``, so the cost grows linearly in the frames (issue 17, item 4). ``G + lam s R``
    is positive definite for every lam > 0 as soon as some weighted light has non-zero
    power (``x != 0``); a channel whose every weighted light is black gets the zero transport.

    Parameters
    ----------
    aq : (n, m) the frames' cell integrals in the eigenbasis, ``A Q``.
    f : (n,) frame weights.
    evals : (m,) eigenvalues e of R, ``e[0] == 0`` (the constant ``u = Q[:, 0]``).
    """

    def __init__(self, aq: np.ndarray, f: np.ndarray, evals: np.ndarray):
        self.f = f
        self.x = aq[:, 0] * f
        self.xx = float(self.x @ self.x)
        self.black = not self.xx > 0
        if self.black:
            return
        trace_g = float(((aq * f[:, None]) ** 2).sum())          # tr(A' F^2 A), Q orthonormal
        self.s = trace_g / float(evals.sum()) if evals.sum() > 0 else 1.0
        faqs = _scaled(aq, evals) * f[:, None]
        self.xfaqs = self.x @ faqs
        zs = faqs - np.outer(self.x, self.xfaqs) / self.xx
        self.sigma2, u, self.vs = _thin_svd(zs)
        self.uf = u * f[:, None]                                     # F U, (n, p)

    def project(self, lefts: np.ndarray) -> np.ndarray:
        """(k, p) ``lefts V S`` for rows ``lefts`` (k, m - 1) in the scaled coordinates
        (``lefts Zs' = lefts V S U'``)."""
        return lefts @ self.vs

    def operator(self, lam: float, left0: np.ndarray, projected: np.ndarray) -> np.ndarray:
        """(k, n) linear map from the frames' observations b (unweighted) to the values
        ``left . t`` of k linear functionals of the transport, ``left = (left0, lefts)``
        in the coordinates ``(a, w)``; ``projected = project(lefts)``."""
        if self.black:
            return np.zeros((len(left0), len(self.f)))
        core = 1.0 / (self.sigma2 + lam * self.s)                    # (p,)
        aop = (self.x * self.f - self.uf @ (self.project(self.xfaqs[None, :])[0] * core)) / self.xx
        return np.outer(left0, aop) + (projected * core) @ self.uf.T


def _folds(n: int, groups: np.ndarray | None, blocks: int) -> list[np.ndarray]:
    """Held-out frame sets: one per group (day), runs of consecutive groups when there are
    more than ``blocks`` of them (a campaign of weeks: every fold costs a solve per channel
    and lambda, so the folds stay ``blocks``), or ``blocks`` contiguous blocks in frame order."""
    if groups is None:
        if n < 2:
            raise InputError(f"cells: cross-validation needs at least 2 frames, got {n}; fix lam")
        return list(np.array_split(np.arange(n), min(blocks, n)))
    g = check_array("groups", groups, ndim=1)
    if g.shape[0] != n or not np.issubdtype(g.dtype, np.integer):
        raise InputError(f"groups: expected ({n},) integers (a time block per frame), "
                         f"got {g.dtype} of shape {g.shape}")
    labels = np.unique(g)
    if len(labels) < 2:
        raise InputError(f"groups: cross-validation needs at least 2 groups, got {labels.tolist()}; "
                         "give more days, groups=None (contiguous blocks) or a fixed lam")
    return [np.flatnonzero(np.isin(g, run)) for run in np.array_split(labels, min(blocks, len(labels)))]


def fold_labels(n: int, groups: np.ndarray | None, blocks: int) -> np.ndarray:
    """(n,) int64 cross-validation block of each frame, 0 .. n_blocks - 1: one per group
    (day), or ``blocks`` contiguous blocks in frame order (as the choice of lambda)."""
    labels = np.empty(n, np.int64)
    for k, held in enumerate(_folds(n, groups, blocks)):
        labels[held] = k
    return labels


def _held_out_errors(aq, evals, f, gram, lambdas, train, held) -> dict:
    """Per lambda, (len(held),) image relative RMS of the held-out frames of the fit on ``train``.

    The prediction of the held frames is ``P B_train`` (P: (held, train)), so the residual
    energy ``||B_h - P B_t||^2`` needs only the Grams: ``G_hh - 2 P G_th + P G_tt P'``;
    ``P G_tt`` is taken from ``P`` padded to every frame times the whole Gram, without a
    copy of ``G_tt`` (150 MB a channel at 4,000 frames).
    """
    energy = {lam: np.zeros(len(held)) for lam in lambdas}
    norm = np.zeros(len(held))
    padded = np.zeros((len(held), gram.shape[1]))
    for c in range(3):
        solver = _Solver(aq[c][train], f[train], evals)
        left0 = aq[c][held, 0]
        projected = None if solver.black else solver.project(_scaled(aq[c][held], evals))
        g_hh = gram[c][held, held]
        g_th = gram[c][np.ix_(train, held)]
        norm += g_hh
        for lam in lambdas:
            if solver.black:
                energy[lam] += g_hh
                continue
            P = solver.operator(lam, left0, projected)
            padded[:, train] = P
            energy[lam] += (g_hh - 2.0 * np.einsum("ht,th->h", P, g_th)
                            + np.einsum("ht,ht->h", (padded @ gram[c])[:, train], P))
    lit = norm > 0
    return {lam: np.sqrt(np.maximum(e[lit], 0.0) / norm[lit]) for lam, e in energy.items()}


def _cv_curve(aq, evals, f, gram, lambdas, folds, progress) -> dict:
    """{lambda: median over every held-out frame of its image relative RMS}."""
    n = aq.shape[1]
    parts = {float(lam): [] for lam in lambdas}
    for held in folds:
        train = np.setdiff1d(np.arange(n), held)
        for lam, errors in _held_out_errors(aq, evals, f, gram, list(parts), train, held).items():
            parts[lam].append(errors)
    curve = {}
    for lam, errors in parts.items():
        pooled = np.concatenate(errors)
        curve[lam] = float(np.median(pooled)) if len(pooled) else float("inf")
        _progress(progress, f"smooth fit: lambda {lam:g}: median held-out relative RMS {curve[lam]:.4f}")
    return curve


class _Metric:
    """The light metric ``S = mean(f^2 a a') + rho I`` over the weighted rows of every
    channel (``rho = ridge tr(S0) / m``), applied as ``S^1/2 X`` and ``S^-1/2 X``.

    Its eigenbasis comes from the smaller side of the stacked weighted rows (3N, m): the
    thin SVD of the rows while they are fewer than the cells, else the eigen-decomposition
    of their m x m Gram summed channel by channel (the rows are never stacked: issue 17's
    memory at thousands of frames; the eigenvalues below ``eps`` of the largest, which
    the Gram cannot resolve, are far under the ridge ``rho`` that replaces them)."""

    def __init__(self, A: np.ndarray, f: np.ndarray, ridge: float):
        n, m = A.shape[1], A.shape[2]
        if 3 * n <= m:
            rows = np.concatenate([A[c] * f[:, None] for c in range(3)])  # (3N, m)
            _, sigma, self.vt = np.linalg.svd(rows, full_matrices=False)
            s2 = sigma ** 2
        else:
            gram = np.zeros((m, m))
            for c in range(3):
                fa = A[c] * f[:, None]
                gram += fa.T @ fa
            s2, v = np.linalg.eigh(gram)
            s2, self.vt = np.maximum(s2, 0.0), np.ascontiguousarray(v.T)
        d = s2 / max(3 * int(np.count_nonzero(f)), 1)
        self.rho = ridge * max(float(d.sum()) / m, np.finfo(float).tiny)
        self.d = d

    def _apply(self, X: np.ndarray, power: float) -> np.ndarray:
        inside = self.vt @ X
        return (self.vt.T @ (((self.d + self.rho) ** power)[:, None] * inside)
                + self.rho ** power * (X - self.vt.T @ inside))

    def half(self, X: np.ndarray) -> np.ndarray:
        """``S^1/2 X``."""
        return self._apply(X, 0.5)

    def inverse_half(self, X: np.ndarray) -> np.ndarray:
        """``S^-1/2 X``."""
        return self._apply(X, -0.5)


def _principal(W: np.ndarray, gram: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Top r eigenvectors (m, r) of ``M = sum_c W_c G_c W_c'`` and its eigenvalues (m,),
    descending: the left singular vectors and squared singular values of
    ``[W_c G_c^1/2]_c`` without any N x N root or (m, 3N) stack (issue 17's memory).

    Parameters
    ----------
    W : (3, m, N) float64, ``S^1/2 K_c``.
    gram : (3, N, N) float64 image Grams G_c.
    r : components kept (<= m).
    """
    m = W.shape[1]
    M = np.zeros((m, m))
    for c in range(3):
        M += (W[c] @ gram[c]) @ W[c].T
    energies, U = np.linalg.eigh((M + M.T) / 2.0)
    energies, U = np.maximum(energies[::-1], 0.0), U[:, ::-1][:, :r]
    U = U * np.where(U[np.abs(U).argmax(axis=0), np.arange(r)] < 0, -1.0, 1.0)  # deterministic signs
    return np.ascontiguousarray(U), energies


@blas_on_all_cores()  # one big factorisation, run alone (stages.threads)
def fit_basis(cells: np.ndarray, gram: np.ndarray, params: SmoothParams, *, grid: CellGrid,
              groups: np.ndarray | None = None, cv_gram: np.ndarray | None = None,
              previous: SmoothBasis | None = None,
              progress: Callable[[str], None] | None = None) -> SmoothBasis:
    """The shared part of the smooth fit: frame weights, lambda, transport operator, basis.

    Parameters
    ----------
    cells : (N, n_cells, 3) float64 cell integrals of the training lights
        (:func:`stages.smooth.grid.cell_integrals` on ``grid``).
    gram : (3, N, N) float64 image Grams of the fitted pixels (:func:`image_gram`,
        summed over tiles).
    params : SmoothParams
    grid : CellGrid, the grid ``cells`` was integrated on.
    groups : (N,) int, optional, time block (e.g. day) of each frame for
        leave-one-group-out cross-validation; None: ``params.cv_blocks`` contiguous
        blocks in frame order. Unused when ``params.lam`` is set.
    cv_gram : (3, N, N) float64, optional, the Grams that score the cross-validation
        (default ``gram``): e.g. those of the pixels the smooth model is meant for.
    previous : SmoothBasis, optional, fitted before on these same ``cells``, ``gram`` and
        ``params`` (another ``cv_gram``): when the cross-validation picks its lambda again,
        it is returned with the new curve instead of fitting the same basis twice.
    progress : callable(str), optional, receives one line per lambda tried.

    Returns
    -------
    SmoothBasis with rank ``min(params.rank, n_cells)``.
    """
    if not isinstance(params, SmoothParams):
        raise InputError(f"params: expected SmoothParams, got {type(params).__name__}")
    if not isinstance(grid, CellGrid):
        raise InputError(f"grid: expected a CellGrid, got {type(grid).__name__}")
    cells = check_array("cells", cells, ndim=3, last=3, finite=True).astype(np.float64, copy=False)
    n, m = cells.shape[:2]
    if m != grid.n_cells:
        raise InputError(f"cells: expected {grid.n_cells} cells of the grid, got shape {cells.shape}")
    gram = check_array("gram", gram, ndim=3, finite=True).astype(np.float64, copy=False)
    if gram.shape != (3, n, n):
        raise InputError(f"gram: expected (3, {n}, {n}) to match cells' {n} frames, got {gram.shape}")
    f = frame_weights(gram, params.frame_weighting)
    A = np.ascontiguousarray(cells.transpose(2, 0, 1))            # (3, N, m)
    evals, Q = grid.laplacian_eigen()
    aq = A @ Q                                                      # (3, N, m)
    if all(_Solver(aq[c], f, evals).black for c in range(3)):
        raise InputError("cells/gram: every weighted training light is black (or every frame "
                         "of the fitted pixels is); nothing to fit")
    if params.lam is None:
        curve = _cv_curve(aq, evals, f, gram if cv_gram is None else cv_gram, params.lambdas,
                          _folds(n, groups, params.cv_blocks), progress)
        lam = min(curve, key=curve.get)
        _progress(progress, f"smooth fit: chose lambda {lam:g}")
    else:
        lam, curve = float(params.lam), {}
    if previous is not None and previous.lam == lam:
        _progress(progress, f"smooth fit: lambda {lam:g} again: the basis is the one fitted")
        return replace(previous, cv_curve=curve)
    metric = _Metric(A, f, params.ridge)
    cells_scaled = _scaled(Q, evals)                                # each cell's functional
    W = np.empty((3, m, n))
    for c in range(3):
        solver = _Solver(aq[c], f, evals)
        K = solver.operator(lam, Q[:, 0], None if solver.black else solver.project(cells_scaled))
        W[c] = metric.half(K)                                       # S^1/2 K_c
    r = min(params.rank, m)
    U, energies = _principal(W, gram, r)
    total = float(energies.sum())
    share = np.zeros(r)
    share[:min(r, len(energies))] = energies[:r] / total if total > 0 else 0.0
    return SmoothBasis(grid=grid, basis=metric.inverse_half(U).astype(np.float32),
                       projector=np.einsum("mk,cmn->ckn", U, W), lam=float(lam),
                       cv_curve=curve, component_energy=share, frame_weights=f)


def pixel_coefficients(basis: SmoothBasis, images: np.ndarray, mask: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients of every pixel of a tile in the shared basis: one matrix product.

    Parameters
    ----------
    basis : SmoothBasis
    images : (N, h, w, 3) float, the tile under the N training lights of the basis.
    mask : (h, w) bool, optional, True = fitted (others get zeros).

    Returns
    -------
    coeffs : (h * w, 3, r) float16, ``C_c = projector[c] @ B_c`` (a float32 product: the
        result is stored to float16's 5e-4 anyway) divided by the scale.
    scale : (h * w,) float32, per pixel ``max |C|`` (0 for masked or black pixels).
    """
    coeffs, scale, _ = _coefficients(basis, None, images, mask)
    return coeffs, scale


def pixel_fit(basis: SmoothBasis, cells: np.ndarray, images: np.ndarray,
              mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`pixel_coefficients` and each pixel's training residual in one pass (issue 22).

    One float32 product per chunk and channel, ``[projector_c; L_c'] @ B_c`` with
    ``L_c = A_c V`` (N, r), gives the coefficients and ``L_c' b``; the residual of the
    stored (float16) coefficients c then comes from the Grams alone,
    ``||L_c c - b||^2 = c' (L_c' L_c) c - 2 c . (L_c' b) + b . b`` (float64), without
    materialising the (N, P) prediction (:func:`residual_energy`).

    Parameters
    ----------
    basis : SmoothBasis
    cells : (N, n_cells, 3) float64 cell integrals of the training lights.
    images : (N, h, w, 3) float, the tile.
    mask : (h, w) bool, optional.

    Returns
    -------
    coeffs, scale : as :func:`pixel_coefficients`.
    error : (h, w) float32 relative training residual ``||A_c V C_c - b_c|| / ||b||`` over
        frames and channels, unweighted and without the render's clipping at 0 (0 for
        black or masked pixels; :func:`stages.smooth.diagnostics.pixel_error`).
    """
    cells = check_array("cells", cells, ndim=3, last=3)
    coeffs, scale, error = _coefficients(basis, cells, images, mask)
    return coeffs, scale, error


def basis_lights(basis: SmoothBasis, cells: np.ndarray) -> np.ndarray:
    """(3, N, r) float64 ``L_c = A_c V``: the training lights' coordinates on the basis."""
    v = basis.basis.astype(np.float64)
    return np.stack([cells[:, :, c] @ v for c in range(3)])


def residual_energy(c: np.ndarray, lb: np.ndarray, bb: np.ndarray, lgram: np.ndarray) -> np.ndarray:
    """(k,) float64 ``||L c - b||^2`` of k pixels of one channel from Grams alone.

    Parameters
    ----------
    c : (k, r) coefficients (as stored: decoded float16).
    lb : (k, r) ``L' b`` of each pixel's observations b.
    bb : (k,) ``b . b``.
    lgram : (r, r) float64 ``L' L``.

    Clipped at 0 (the float32 ``L' b`` cancels against ``b . b`` for a near-exact pixel).
    """
    c64 = c.astype(np.float64)
    quad = np.einsum("kr,kr->k", c64 @ lgram, c64)
    return np.maximum(quad - 2.0 * np.einsum("kr,kr->k", c64, lb) + bb, 0.0)


def _coefficients(basis, cells, images, mask):
    """The loop of :func:`pixel_coefficients` (``cells`` None) and :func:`pixel_fit`."""
    if not isinstance(basis, SmoothBasis):
        raise InputError(f"basis: expected a SmoothBasis, got {type(basis).__name__}")
    arr = _check_images(images)
    n, h, w, _ = arr.shape
    if n != basis.projector.shape[2]:
        raise InputError(f"images: the basis was fitted on {basis.projector.shape[2]} frames, got {n}")
    if cells is not None and cells.shape[0] != n:
        raise InputError(f"cells: expected {n} frames to match images, got shape {cells.shape}")
    index = _pixel_index((h, w), mask)
    flat = arr.reshape(n, h * w, 3)
    r = basis.rank
    coeffs = np.zeros((h * w, 3, r), dtype=np.float16)
    scale = np.zeros(h * w, dtype=np.float32)
    error = None if cells is None else np.zeros(h * w)
    operator = basis.projector.astype(np.float32)                        # (3, r, N)
    if cells is not None:
        lights = basis_lights(basis, cells)                               # (3, N, r)
        lgrams = np.einsum("cnr,cns->crs", lights, lights)
        operator = np.concatenate([operator, lights.transpose(0, 2, 1).astype(np.float32)], axis=1)
    for sel in _chunks(h * w, index, n):
        blocks = _channel_blocks(flat, sel, "images")
        k = blocks[0].shape[1]
        C = np.empty((k, 3, r), dtype=np.float32)
        lb = None if cells is None else np.empty((k, 3, r), dtype=np.float32)
        for c, block in enumerate(blocks):
            product = (operator[c] @ block.astype(np.float32, copy=False)).T  # (k, r or 2r)
            C[:, c, :] = product[:, :r]
            if cells is not None:
                lb[:, c, :] = product[:, r:]
        top = np.abs(C).max(axis=(1, 2))
        C /= np.where(top > 0, top, 1.0)[:, None, None]
        coeffs[sel] = to_half(C)
        scale[sel] = top
        if cells is not None:
            stored = from_half(coeffs[sel], top[:, None, None])          # (k, 3, r) float32
            resid = np.zeros(k)
            ref = np.zeros(k)
            for c, block in enumerate(blocks):
                bb = np.einsum("nk,nk->k", block, block, dtype=np.float64)
                resid += residual_energy(stored[:, c], lb[:, c], bb, lgrams[c])
                ref += bb
            lit = ref > 0
            error[sel] = np.where(lit, np.sqrt(resid / np.where(lit, ref, 1.0)), 0.0)
    return coeffs, scale, None if error is None else error.reshape(h, w).astype(np.float32)
