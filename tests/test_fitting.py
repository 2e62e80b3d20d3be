"""The one fit orchestration (pipeline.fitting): a fit streamed from the training stack equals
the in-memory fit of the same frames, for both models; its training and held-out errors,
summed tile by tile, equal the relit errors of the assembled field; new frames are appended
to the stack and the refit equals a fresh one; a corrupt chunk stops the fit by name."""

import dataclasses

import numpy as np
import pytest

from pipeline.errors import StackError
from pipeline.fieldstore import FieldStore
from pipeline.fitting import fit_arrays, fit_stack, plan_blocks, write_stack
from pipeline.gramcache import GRAM_FILE, load_gram
from pipeline.trainstack import TrainingStack, chunk_edge
from stages.fit import FitParams, fit_field
from stages.metrics import relit_errors
from stages.smooth import SmoothParams, fit_smooth, gramsample
from stages.smooth.model import GRAM_RTOL
from stages.transport import model_named

#: One float16 step near 1: coefficients are stored as float16 of their value / scale.
FLOAT16_ULP = 2.0 ** -10
#: Errors summed per tile against the whole field's relit errors (float64 sums, other order).
ERROR_RTOL = 1e-6
N, HELD, H, W, MAP_H = 30, 6, 13, 11, 8
SMOOTH = SmoothParams(cell_rows=2, cell_cols=8, rank=8, lam=0.1, sharp_window=3)
GROUPS = np.tile(np.arange(6), 4)  # days interleaved: the texel tables reorder the frames


def _scene(seed: int = 3, n: int = N):
    """Diffuse pixels (the cells fit them) and two mirror pixels (refined at texel resolution)."""
    rng = np.random.default_rng(seed)
    lights = rng.random((n, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    lights[:, :2] *= 30
    albedo = rng.uniform(0.2, 1.0, (H, W, 1)).astype(np.float32)
    images = albedo * lights.mean(axis=(1, 2))[:, None, None]
    images[:, 2, 3] = 5 * lights[:, 1, 7]
    images[:, 9, 4] = 3 * lights[:, 2, 12]
    return lights, np.ascontiguousarray(images, np.float32)


def _assert_scores(result, field, lights, images):
    train_err, train_mse = relit_errors(field, lights[:N - HELD], images[:N - HELD], result.mask)
    held_err, held_mse = relit_errors(field, lights[N - HELD:], images[N - HELD:], result.mask)
    np.testing.assert_allclose(result.train_error, train_err, rtol=ERROR_RTOL)
    np.testing.assert_allclose(result.train_mse, train_mse, rtol=ERROR_RTOL)
    np.testing.assert_allclose(result.held_error, held_err, rtol=ERROR_RTOL)
    np.testing.assert_allclose(result.held_mse, held_mse, rtol=ERROR_RTOL)


def test_smooth_fit_from_the_stack_equals_the_in_memory_fit(tmp_path):
    lights, images = _scene()
    result = fit_arrays(lights, images, SMOOTH, tmp_path / "s.relume", held=HELD, groups=GROUPS,
                        tile=(4, 3), progress=False)
    field = FieldStore.open(tmp_path / "s.relume").assemble()
    assert not (tmp_path / "s.relume.tables").exists()   # the sky tables on disk are gone
    single, _ = fit_smooth(lights[:N - HELD], images[:N - HELD], SMOOTH, groups=GROUPS)
    assert single.sharp.count >= 2 and result.facts["sharp_pixels"] == single.sharp.count
    np.testing.assert_array_equal(field.sharp.pixels, single.sharp.pixels)
    np.testing.assert_array_equal(field.sharp.origin, single.sharp.origin)
    np.testing.assert_allclose(field.sharp.weights, single.sharp.weights, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(field.coeffs.astype(np.float64), single.coeffs.astype(np.float64),
                               rtol=FLOAT16_ULP, atol=FLOAT16_ULP)
    _assert_scores(result, field, lights, images)


def test_kernel_fit_from_the_stack_equals_the_in_memory_fit(tmp_path):
    lights, images = _scene(4)
    params = FitParams(kernels=4, spatial_correction=False)
    result = fit_arrays(lights, images, params, tmp_path / "k.relume", held=HELD, tile=(4, 4),
                        workers=1, progress=False)
    field = FieldStore.open(tmp_path / "k.relume").assemble()
    ref = fit_field(lights[:N - HELD], images[:N - HELD], params)
    np.testing.assert_array_equal(field.offsets, ref.field.offsets)
    np.testing.assert_array_equal(field.rects, ref.field.rects)
    np.testing.assert_array_equal(field.weights, ref.field.weights)
    assert result.facts["kernels"] == ref.field.n_kernels
    _assert_scores(result, field, lights, images)


def test_appended_frames_refit_as_a_fresh_fit(tmp_path):
    lights, images = _scene(5)
    stack = tmp_path / "site.stack"
    # fit_arrays' chunk edge: the image pass sums chunk columns in order, so the same bits
    # need the same layout
    first = write_stack(stack, lights[:20], images[:20], chunk=chunk_edge(4))
    keys = write_stack(stack, lights, images, chunk=chunk_edge(4))   # 10 more pairs arrive
    assert keys[:20] == first and len(TrainingStack.open(stack).keys) == N
    params = SmoothParams(cell_rows=2, cell_cols=8, rank=8, lam=0.1, sharp_window=0)
    model = model_named("smooth")
    grown = fit_stack(stack, keys[:N - HELD], keys[N - HELD:], model, params, tmp_path / "a.relume",
                      tile=(4, 4), progress=False)
    fresh = fit_arrays(lights, images, params, tmp_path / "b.relume", held=HELD, tile=(4, 4),
                       progress=False)
    a = FieldStore.open(tmp_path / "a.relume").assemble()
    b = FieldStore.open(tmp_path / "b.relume").assemble()
    np.testing.assert_array_equal(a.coeffs, b.coeffs)
    np.testing.assert_array_equal(grown.held_error, fresh.held_error)


def test_a_resumed_fit_reuses_its_tiles_and_scores_them(tmp_path):
    lights, images = _scene(6)
    path = tmp_path / "s.relume"
    first = fit_arrays(lights, images, SMOOTH, path, held=HELD, groups=GROUPS, tile=(4, 4),
                       progress=False)
    store = FieldStore.open(path)
    for key in store.keys()[1::2]:
        store.tile_path(key).unlink()
    again = fit_arrays(lights, images, SMOOTH, path, held=HELD, groups=GROUPS, tile=(4, 4),
                       progress=False)
    assert again.reused_tiles == len(store.keys()) - len(store.keys()[1::2])
    np.testing.assert_allclose(again.held_error, first.held_error, rtol=ERROR_RTOL)


def test_a_corrupt_chunk_stops_the_fit_by_name(tmp_path):
    lights, images = _scene(7)
    keys = write_stack(tmp_path / "c.stack", lights, images, chunk=8)
    chunk = next(p for p in sorted((tmp_path / "c.stack" / "city" / "c").rglob("*")) if p.is_file())
    raw = bytearray(chunk.read_bytes())
    raw[-3] ^= 0x55
    chunk.write_bytes(bytes(raw))
    with pytest.raises(StackError, match=r"city/c/0/0/0/0"):
        fit_stack(tmp_path / "c.stack", keys[:-2], keys[-2:], model_named("smooth"), SMOOTH,
                  tmp_path / "c.relume", groups=None, progress=False)


def test_blocks_cover_every_tile_once_and_stay_under_the_budget(tmp_path):
    from pipeline import fitting
    from pipeline.fieldstore import new_meta

    store = FieldStore.create(tmp_path / "p.relume", new_meta(300, 500, 8, 16, tile=(32, 32)))
    for frames in (10, 5000):
        blocks = plan_blocks(store, 128, frames, halo=2)
        keys = [k for b in blocks for k, _ in b.tiles]
        assert sorted(keys) == sorted(store.keys())
        for b in blocks:
            (r0, r1, c0, c1), (w0, w1, v0, v1) = b.bounds, b.window
            assert w0 == max(r0 - 2, 0) and v1 == min(c1 + 2, 500)
            assert len(b.tiles) == 1 or frames * 12 * (w1 - w0) * (v1 - v0) <= fitting.BLOCK_BYTES
    assert len(plan_blocks(store, 128, 10, halo=0)) >= fitting.MIN_BLOCKS


# -- the image Gram kept for the next fit (pipeline.gramcache) ----------------------------

#: A Gram updated from kept rows against the float64 Gram computed whole: the model's float32
#: chunk products (stages.smooth.model.GRAM_RTOL), summed in another order.
PLAIN = SmoothParams(cell_rows=2, cell_cols=8, rank=8, lam=0.1, sharp_window=0)


def _kept_gram(stack):
    kept = load_gram(stack, (H, W))
    assert kept is not None
    return kept


def _direct_gram(images, mask):
    """The reference: the Gram of the training images held in memory, summed in one go."""
    flat = images.astype(np.float64)[:, mask]                     # (N, P, 3)
    return np.einsum("npc,mpc->cnm", flat, flat)


def test_appended_frames_compute_only_their_gram_rows(tmp_path):
    lights, images = _scene(7)
    stack = tmp_path / "site.stack"
    model = model_named("smooth")
    keys = write_stack(stack, lights[:20], images[:20], chunk=8)
    first = fit_stack(stack, keys[:16], keys[16:], model, PLAIN, tmp_path / "a.relume",
                      tile=(4, 4), progress=False)
    assert first.reused_gram_frames == 0
    keys = write_stack(stack, lights, images, chunk=8)          # 10 more pairs arrive
    train, held = keys[:4] + keys[8:N - HELD], keys[N - HELD:]   # and two frames are held out
    grown = fit_stack(stack, train, held, model, PLAIN, tmp_path / "b.relume", tile=(4, 4),
                      progress=False)
    assert grown.reused_gram_frames == 12                          # keys 0-3 and 8-15 kept
    idx = [keys.index(k) for k in train]
    kept = _kept_gram(stack)
    np.testing.assert_allclose(kept.gram, _direct_gram(images[idx], grown.mask), rtol=GRAM_RTOL)
    fresh = fit_arrays(lights[idx + list(range(N - HELD, N))], images[idx + list(range(N - HELD, N))],
                       PLAIN, tmp_path / "c.relume", held=HELD, tile=(4, 4), progress=False)
    assert fresh.reused_gram_frames == 0
    np.testing.assert_allclose(grown.held_error, fresh.held_error, rtol=1e-6)


def _weighted_gram(images, weights):
    flat = images.astype(np.float64).reshape(images.shape[0], -1, 3)
    return np.einsum("npc,p,mpc->cnm", flat, weights.ravel().astype(np.float64), flat)


def test_a_sampled_gram_keeps_its_sample_when_frames_are_appended(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(gramsample, "MIN_GRAM_PIXELS", 10)
    lights, images = _scene(11)
    stack = tmp_path / "site.stack"
    model = model_named("smooth")
    params = dataclasses.replace(PLAIN, gram_budget=60e-6 * 16 ** 2)   # about 60 of 143 pixels
    keys = write_stack(stack, lights[:20], images[:20], chunk=8)
    with caplog.at_level("INFO"):
        fit_stack(stack, keys[:16], keys[16:], model, params, tmp_path / "a.relume", tile=(4, 4),
                  progress=False)
    assert any("weighted sample" in r.getMessage() for r in caplog.records)
    first = _kept_gram(stack)
    assert 50 <= np.count_nonzero(first.weights) <= 70 < first.mask.sum()
    np.testing.assert_allclose(first.gram, _weighted_gram(images[:16], first.weights), rtol=GRAM_RTOL)
    keys = write_stack(stack, lights, images, chunk=8)              # 10 more pairs arrive
    grown = fit_stack(stack, keys[:N - HELD], keys[N - HELD:], model, params, tmp_path / "b.relume",
                      tile=(4, 4), progress=False)
    assert grown.reused_gram_frames == 16
    again = _kept_gram(stack)
    np.testing.assert_array_equal(again.weights, first.weights)    # the sample stands
    np.testing.assert_allclose(again.gram, _weighted_gram(images[:N - HELD], first.weights),
                               rtol=GRAM_RTOL)


def test_a_changed_mask_updates_the_kept_gram(tmp_path):
    lights, images = _scene(8)
    stack = tmp_path / "site.stack"
    model = model_named("smooth")
    keys = write_stack(stack, lights, images, chunk=8)
    before = np.ones((H, W), bool)
    before[:3, :5] = False
    after = np.ones((H, W), bool)
    after[6:, 2:] = False
    fit_stack(stack, keys[:N - HELD], keys[N - HELD:], model, PLAIN, tmp_path / "a.relume",
              mask=before, tile=(4, 4), progress=False)
    again = fit_stack(stack, keys[:N - HELD], keys[N - HELD:], model, PLAIN, tmp_path / "b.relume",
                      mask=after, tile=(4, 4), progress=False)
    assert again.reused_gram_frames == N - HELD
    kept = _kept_gram(stack)
    np.testing.assert_array_equal(kept.mask, again.mask)
    np.testing.assert_allclose(kept.gram, _direct_gram(images[:N - HELD], again.mask),
                               rtol=GRAM_RTOL)


def test_a_rewritten_frame_or_an_unreadable_kept_gram_is_computed_anew(tmp_path, caplog):
    lights, images = _scene(9)
    stack = tmp_path / "site.stack"
    model = model_named("smooth")
    keys = write_stack(stack, lights, images, chunk=8)
    fit_stack(stack, keys[:N - HELD], keys[N - HELD:], model, PLAIN, tmp_path / "a.relume",
              tile=(4, 4), progress=False)
    changed = images.copy()
    changed[3] *= 1.5                                              # frame 3's source changed
    keys = write_stack(stack, lights, changed, chunk=8)
    again = fit_stack(stack, keys[:N - HELD], keys[N - HELD:], model, PLAIN, tmp_path / "b.relume",
                      tile=(4, 4), progress=False)
    assert again.reused_gram_frames == N - HELD - 1
    np.testing.assert_allclose(_kept_gram(stack).gram, _direct_gram(changed[:N - HELD], again.mask),
                               rtol=GRAM_RTOL)
    (stack / GRAM_FILE).write_bytes(b"PK\x03\x04 not a zip")
    with caplog.at_level("WARNING"):
        third = fit_stack(stack, keys[:N - HELD], keys[N - HELD:], model, PLAIN,
                          tmp_path / "c.relume", tile=(4, 4), progress=False)
    assert third.reused_gram_frames == 0
    assert any(GRAM_FILE in r.getMessage() and "computed whole" in r.getMessage()
               for r in caplog.records)
    np.testing.assert_allclose(_kept_gram(stack).gram, _direct_gram(changed[:N - HELD], third.mask),
                               rtol=GRAM_RTOL)
