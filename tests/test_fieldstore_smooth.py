"""The field store's smooth model (format version 2): basis and coefficient tiles round trip,
a resumed fit finds its basis, a version-1 kernel store still loads, mismatches are refused."""

import dataclasses
import json

import numpy as np
import pytest

from fitted import tiled_field
from pipeline.errors import FieldFormatError
from pipeline.fieldstore import HEADER_NAME, FieldStore, _header_json, load_field, new_meta
from stages.field import empty_field
from stages.fit.transport import KernelTile
from stages.smooth import SmoothField, SmoothParams, fit_smooth
from stages.smooth.diagnostics import pixel_error, transport_concentration, transport_map

#: Tiled and single-process fits sum float32 Gram products over other chunks of pixels
#: (1e-7 relative), which the basis's weak components amplify: 1.4e-5 of the largest
#: coefficient measured (float64 products in another order: under 1e-5).
TILED_TOLERANCE = 1e-4


def _scene(rng, n=24, h=6, w=7, map_height=8):
    lights = rng.exponential(1.0, (n, map_height, 2 * map_height, 3)).astype(np.float32)
    transport = rng.exponential(1.0, (h * w, map_height * 2 * map_height))
    images = np.einsum("pk,nkc->npc", transport, lights.reshape(n, -1, 3)).reshape(n, h, w, 3)
    return lights, (images / images.mean()).astype(np.float32)


PARAMS = SmoothParams(cell_rows=4, cell_cols=8, rank=6, lambdas=(0.1, 1.0), neighbours=0.0)
#: With the prior across pixels on, each tile's window (the tile and its halo) measures its own
#: noise and ends where the halo does: tiled and single-process coefficients then differ by
#: this much of the largest (measured 1.6e-3).
HALO_TOLERANCE = 5e-3


def test_tiled_fit_round_trips_and_matches_the_single_process_fit(rng, tmp_path):
    lights, images = _scene(rng)
    groups = np.repeat(np.arange(4), 6)
    tiled = tiled_field(lights, images, PARAMS, tmp_path / "s.relume", tile=(4, 3),
                             groups=groups, progress=False)
    single, basis = fit_smooth(lights, images, PARAMS, groups=groups)
    assert isinstance(tiled, SmoothField)
    store = FieldStore.open(tmp_path / "s.relume")
    assert store.meta.model == "smooth" and json.loads(
        (tmp_path / "s.relume" / HEADER_NAME).read_text())["model"] == "smooth"
    assert store.read_shared().lam == basis.lam
    np.testing.assert_allclose(tiled.coeffs.astype(np.float64) * tiled.scale[:, None, None],
                               single.coeffs.astype(np.float64) * single.scale[:, None, None],
                               rtol=TILED_TOLERANCE, atol=TILED_TOLERANCE * float(single.scale.max()))
    again, _ = load_field(tmp_path / "s.relume")
    np.testing.assert_array_equal(again.coeffs, tiled.coeffs)
    error = store.assemble_error()
    assert error.shape == (6, 7) and np.isfinite(error).all() and (error >= 0).all()


def test_tiles_with_the_prior_across_pixels_see_their_neighbours_through_the_halo(rng, tmp_path):
    lights, images = _scene(rng)
    params = dataclasses.replace(PARAMS, neighbours=1.0)
    tiled = tiled_field(lights, images, params, tmp_path / "s.relume", tile=(4, 3), progress=False)
    single, _ = fit_smooth(lights, images, params)
    alone, _ = fit_smooth(lights, images, PARAMS)
    got, want, plain = (f.coeffs.astype(np.float64) * f.scale[:, None, None] for f in (tiled, single, alone))
    assert FieldStore.open(tmp_path / "s.relume").meta.halo == 4
    np.testing.assert_allclose(got, want, atol=HALO_TOLERANCE * np.abs(want).max())
    assert np.abs(want - plain).max() > 3 * HALO_TOLERANCE * np.abs(want).max()   # the prior acts


def test_a_resumed_fit_reuses_its_basis_and_writes_only_missing_tiles(rng, tmp_path):
    lights, images = _scene(rng)
    path = tmp_path / "s.relume"
    first = tiled_field(lights, images, PARAMS, path, tile=(3, 3), progress=False)
    store = FieldStore.open(path)
    victim = store.tile_path((1, 1))
    victim.unlink()
    before = {k: store.tile_path(k).stat().st_mtime_ns for k in store.keys() if k != (1, 1)}
    again = tiled_field(lights, images, PARAMS, path, tile=(3, 3), progress=False)
    assert victim.is_file()
    assert {k: store.tile_path(k).stat().st_mtime_ns for k in before} == before
    np.testing.assert_array_equal(again.coeffs, first.coeffs)


def test_other_inputs_in_an_existing_store_are_refused(rng, tmp_path):
    lights, images = _scene(rng)
    tiled_field(lights, images, PARAMS, tmp_path / "s.relume", progress=False)
    with pytest.raises(FieldFormatError, match="another fit"):
        tiled_field(lights, images * 2, PARAMS, tmp_path / "s.relume", progress=False)


def test_a_corrupt_coefficient_tile_names_its_file(rng, tmp_path):
    lights, images = _scene(rng)
    tiled_field(lights, images, PARAMS, tmp_path / "s.relume", tile=(3, 4), progress=False)
    store = FieldStore.open(tmp_path / "s.relume")
    store.tile_path((0, 1)).write_bytes(b"not a zip")
    with pytest.raises(FieldFormatError, match="t0000_0001.npz"):
        store.assemble()


def test_a_version_1_kernel_store_still_loads(tmp_path):
    """Stores written before the smooth model have no 'model' key and version 1."""
    field = empty_field(3, 4, 4, 8)
    meta = new_meta(3, 4, 4, 8, fit_params={"kernels": 5})
    v1 = type(meta)(**{**meta.__dict__, "format_version": 1})
    store = FieldStore.create(tmp_path / "old.relume", v1)
    store.write_tile((0, 0), KernelTile(field, np.zeros((3, 4), np.float32)))
    doc = json.loads((tmp_path / "old.relume" / HEADER_NAME).read_text())
    del doc["model"]
    assert doc == {k: v for k, v in _header_json(v1).items() if k != "model"}
    (tmp_path / "old.relume" / HEADER_NAME).write_text(json.dumps(doc))
    loaded, meta_back = load_field(tmp_path / "old.relume")
    assert meta_back.model == "kernels" and meta_back.format_version == 1
    assert loaded.n_kernels == 0


def test_diagnostics_against_direct_evaluation(rng):
    lights, images = _scene(rng)
    params = SmoothParams(cell_rows=4, cell_cols=8, rank=32, lam=0.01)
    field, basis = fit_smooth(lights, images, params)
    from stages.smooth import cell_integrals
    cells = cell_integrals(lights, basis.grid)
    err = pixel_error(basis, cells, images, field.coeffs, field.scale)
    # slow reference: the transport of each pixel, dotted with each frame's cell integrals
    coeffs = field.coeffs.astype(np.float64) * field.scale[:, None, None]
    t = np.einsum("kr,pcr->pkc", basis.basis.astype(np.float64), coeffs)
    pred = np.einsum("nkc,pkc->npc", cells, t)
    obs = images.reshape(len(images), -1, 3)
    ref = np.sqrt(((pred - obs) ** 2).sum(axis=(0, 2)) / (obs ** 2).sum(axis=(0, 2)))
    # from the Grams (float32 L'b cancelling against b.b): absolute on the relative RMS
    np.testing.assert_allclose(err.reshape(-1), ref, rtol=0, atol=1e-4)
    tmap = transport_map(field, 5)
    r0, r1, c0, c1 = basis.grid.rects()[3]
    np.testing.assert_allclose(tmap[r0, c0], t[5, 3], rtol=1e-5)
    conc = transport_concentration(field)
    pos = np.maximum(t.sum(axis=2), 0)
    np.testing.assert_allclose(conc.reshape(-1), pos.max(axis=1) / pos.sum(axis=1), rtol=1e-9)


def test_covered_pixels_come_from_the_tiles_small_arrays(rng, tmp_path):
    lights, images = _scene(rng)
    mask = np.ones((6, 7), bool)
    mask[2, 3] = mask[5, 0] = False
    tiled_field(lights, images, PARAMS, tmp_path / "s.relume", mask=mask, tile=(4, 3),
                     progress=False)
    np.testing.assert_array_equal(FieldStore.open(tmp_path / "s.relume").covered(), mask)
    kernels = empty_field(3, 4, 4, 8)
    store = FieldStore.create(tmp_path / "k.relume", new_meta(3, 4, 4, 8))
    store.write_tile((0, 0), KernelTile(kernels, np.zeros((3, 4), np.float32)))
    assert not store.covered().any()
