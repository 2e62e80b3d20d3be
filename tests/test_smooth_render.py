"""The smooth render's kernels (issue 22, item 2) against a float64 reference.

The field is built by hand (random basis, float16 coefficients with subnormals and
large per-pixel scales, sharp pixels with windows that wrap in longitude), lit by random
skies with a 1e5 sun; the reference decodes the float16 coefficients with numpy,
integrates the cells and texels with plain float64 loops and applies the sharp
refinement pixel by pixel. Both render paths (one pass for a few frames, float32
products on decoded chunks for batches) must match it, and a float16 infinity or NaN in
the stored coefficients must be refused by name, never rendered.
"""

import numpy as np
import pytest

from stages import latlong
from stages.errors import InputError
from stages.relight import relighter
from stages.smooth import SharpPixels, SmoothField, SmoothParams, cell_grid, render_smooth, render_smooth_batch
from stages.smooth.render import _FUSED_FRAMES, _GEMM_CHUNK, _RENDER_CHUNK

#: |render - float64 reference| per value, relative to the sum of the absolute terms that
#: make the value (float32 products of r = 24 terms, float32 texel powers; measured 3e-7).
KERNEL_RTOL = 1e-5

MAP_H = 16
RANK = 24
WINDOW = 3
HEIGHT, WIDTH = 37, 150        # 5550 pixels: more than one chunk of every kernel


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(22)
    grid = cell_grid(MAP_H, SmoothParams(cell_rows=4, cell_cols=8))
    n_pix = HEIGHT * WIDTH
    assert n_pix > max(_RENDER_CHUNK, _GEMM_CHUNK)
    basis = rng.normal(0, 1, (grid.n_cells, RANK)).astype(np.float32)
    coeffs = rng.uniform(-1, 1, (n_pix, 3, RANK))
    coeffs[rng.random(coeffs.shape) < 0.05] *= 1e-6          # float16 subnormals
    coeffs[:, :, 0] = np.abs(coeffs[:, :, 0]) + 0.5          # mostly positive values
    coeffs = coeffs.astype(np.float16)
    scale = rng.uniform(0.01, 3e4, n_pix).astype(np.float32)  # large values: products up to 1e9
    scale[::97] = 0.0                                          # masked pixels
    band = int(grid.row_edges[-1])
    k = 300
    pixels = np.sort(rng.choice(n_pix, k, replace=False)).astype(np.int64)
    origin = np.stack([rng.integers(0, band - WINDOW + 1, k),
                       rng.integers(0, 2 * MAP_H, k)], axis=1).astype(np.int32)
    origin[:20, 1] = 2 * MAP_H - 1                             # windows that wrap in longitude
    sharp = SharpPixels(pixels, origin, rng.uniform(0, 1, (k, 3, WINDOW * WINDOW)).astype(np.float32),
                        rng.uniform(0, 1, (k, 3)).astype(np.float32), WINDOW)
    field = SmoothField(height=HEIGHT, width=WIDTH, map_height=MAP_H, map_width=2 * MAP_H, grid=grid,
                        basis=basis, coeffs=coeffs, scale=scale, lam=0.1, sharp=sharp)
    lights = rng.gamma(2.0, 0.5, (7, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    lights[2, 3, 9] = 1e5                                      # a sun
    return field, lights


def reference(field: SmoothField, lights: np.ndarray):
    """(F, P, 3) float64 values and (F, P, 3) sums of the absolute terms behind each."""
    grid = field.grid
    omega = latlong.solid_angles(field.map_height)
    band = int(grid.row_edges[-1])
    lit = lights.astype(np.float64)
    cells = np.zeros((len(lights), grid.n_cells, 3))
    for i in range(grid.rows):
        for j in range(grid.cols):
            for r in range(grid.row_edges[i], grid.row_edges[i + 1]):
                cells[:, i * grid.cols + j] += \
                    lit[:, r, grid.col_edges[j]:grid.col_edges[j + 1]].sum(axis=1) * omega[r]
    v = np.einsum("fmc,mk->fck", cells, field.basis.astype(np.float64))     # (F, 3, r)
    coeffs = field.coeffs.astype(np.float64) * field.scale[:, None, None].astype(np.float64)
    value = np.einsum("pck,fck->fpc", coeffs, v)
    size = np.einsum("pck,fck->fpc", np.abs(coeffs), np.abs(v))
    value = np.maximum(value, 0.0)
    texels = lit[:, :band] * omega[:band, None, None]
    s = field.sharp
    for q, p in enumerate(s.pixels):
        rows = s.origin[q, 0] + np.arange(s.window)
        cols = (s.origin[q, 1] + np.arange(s.window)) % field.map_width
        window = texels[:, rows][:, :, cols].reshape(len(lights), -1, 3)           # (F, w*w, 3)
        terms = s.weights[q].T.astype(np.float64)[None] * window                    # (F, w*w, 3)
        gain = s.gain[q].astype(np.float64)
        value[:, p] = gain * value[:, p] + terms.sum(axis=1)
        size[:, p] = gain * size[:, p] + np.abs(terms).sum(axis=1)
    return value, size


@pytest.mark.parametrize("batch", [1, _FUSED_FRAMES, 7])   # one pass, one pass, products
def test_kernels_equal_the_float64_reference(case, batch):
    field, lights = case
    ref, size = reference(field, lights)
    got = render_smooth_batch(field, lights, batch=batch)
    assert got.shape == (len(lights), HEIGHT, WIDTH, 3) and got.dtype == np.float32
    err = np.abs(got.reshape(ref.shape).astype(np.float64) - ref)
    assert (err <= KERNEL_RTOL * size + 1e-30).all(), float((err / np.maximum(size, 1e-300)).max())
    masked = np.setdiff1d(np.arange(0, HEIGHT * WIDTH, 97), field.sharp.pixels)
    assert (got >= 0).all() and not got.reshape(ref.shape)[:, masked].any()
    # the sharp pixels were refined in the same pass (not left at their smooth values)
    refined = got.reshape(ref.shape)[:, field.sharp.pixels]
    np.testing.assert_allclose(refined, ref[:, field.sharp.pixels], rtol=1e-4, atol=0)


def test_single_frames_and_the_relighter_agree_with_the_batch(case):
    field, lights = case
    batch = render_smooth_batch(field, lights, batch=_FUSED_FRAMES)
    out = np.empty((HEIGHT, WIDTH, 3), np.float32)
    for f in (0, 2):
        assert render_smooth(field, lights[f], out=out) is out
        np.testing.assert_array_equal(out, batch[f])
    relit = relighter(field, batch=16)(lights)           # the product path
    np.testing.assert_allclose(relit, batch, rtol=KERNEL_RTOL, atol=KERNEL_RTOL * float(batch.max()))


@pytest.mark.parametrize("bits", [0x7C00, 0xFC00, 0x7E00, 0xFE01, 0x7C01])   # +-inf, NaNs
@pytest.mark.parametrize("batch", [1, 7])
def test_float16_infinities_and_nans_are_refused_not_rendered(case, bits, batch):
    field, lights = case
    coeffs = field.coeffs.copy()
    flat = coeffs.reshape(-1).view(np.uint16)
    index = 5000 * 3 * RANK + 7                           # pixel 5000: past the first chunks
    flat[index] = bits
    bad = SmoothField(height=HEIGHT, width=WIDTH, map_height=MAP_H, map_width=2 * MAP_H,
                      grid=field.grid, basis=field.basis, coeffs=coeffs, scale=field.scale, lam=0.1,
                      sharp=field.sharp)
    with pytest.raises(InputError, match=f"field.coeffs: 1 float16 infinities or NaNs "
                                         f"\\(first: flat index {index}, bits {bits:#06x}\\)"):
        render_smooth_batch(bad, lights, batch=batch)


def test_bad_fields_and_texels_are_refused(case):
    field, lights = case
    wide = SmoothField(height=HEIGHT, width=WIDTH, map_height=MAP_H, map_width=2 * MAP_H, grid=field.grid,
                       basis=field.basis, coeffs=field.coeffs.astype(np.float32), scale=field.scale,
                       lam=0.1)
    with pytest.raises(InputError, match="field.coeffs: expected"):
        render_smooth(wide, lights[0])
    short = SmoothField(height=HEIGHT, width=WIDTH, map_height=MAP_H, map_width=2 * MAP_H, grid=field.grid,
                        basis=field.basis, coeffs=field.coeffs, scale=field.scale[:-1], lam=0.1)
    with pytest.raises(InputError, match="field.scale: expected"):
        render_smooth_batch(short, lights)
    with pytest.raises(InputError, match="out: expected"):
        render_smooth_batch(field, lights, out=np.empty((len(lights), HEIGHT, WIDTH, 3), np.float64))
