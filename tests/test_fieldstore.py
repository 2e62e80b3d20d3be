"""The field store: exact round trip, tile-by-tile writing, corrupt and newer files refused, no pickle."""

import json
import pickle
import zipfile

import numpy as np
import pytest

from pipeline.errors import FieldFormatError
from pipeline.fieldstore import (FORMAT_VERSION, FieldStore, load_field, new_meta, save_field)
from stages.errors import InputError
from stages.field import KernelField, assemble_tiles, crop_field, empty_field
from stages.fit.transport import KernelTile

#: float16 weights are stored relative to the tile's largest weight: error bound of that share.
FLOAT16_RELATIVE_TOLERANCE = 1e-3


def random_field(rng, height=7, width=9, map_height=8, max_kernels=5) -> KernelField:
    """A field with 0..max_kernels valid random kernels per pixel."""
    counts = rng.integers(0, max_kernels + 1, size=height * width)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    m = int(offsets[-1])
    mw = 2 * map_height
    r0 = rng.integers(0, map_height, m)
    r1 = r0 + 1 + rng.integers(0, map_height - r0)
    c0 = rng.integers(0, mw, m)
    c1 = c0 + 1 + rng.integers(0, mw - c0)
    rects = np.stack([r0, r1, c0, c1], axis=1).astype(np.int32)
    weights = rng.exponential(1e-4, size=(m, 3)).astype(np.float32)
    return KernelField(height, width, map_height, mw, offsets, rects, weights)


def assert_same_field(a: KernelField, b: KernelField) -> None:
    assert (a.height, a.width, a.map_height, a.map_width) == (b.height, b.width, b.map_height, b.map_width)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.rects, b.rects)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.rects.dtype == b.rects.dtype and a.weights.dtype == b.weights.dtype


def meta_for(field, **kw):
    return new_meta(field.height, field.width, field.map_height, field.map_width,
                    fit_params={"kernels": 5, "split": "energy", "tolerance": (0.01, None)}, **kw)


# ---------------------------------------------------------------- stages.field helpers

def test_crop_field_matches_per_pixel_slices(rng):
    f = random_field(rng)
    c = crop_field(f, 2, 5, 3, 8)
    for i, r in enumerate(range(2, 5)):
        for j, col in enumerate(range(3, 8)):
            p, q = r * f.width + col, i * c.width + j
            np.testing.assert_array_equal(c.rects[c.offsets[q]:c.offsets[q + 1]],
                                          f.rects[f.offsets[p]:f.offsets[p + 1]])
            np.testing.assert_array_equal(c.weights[c.offsets[q]:c.offsets[q + 1]],
                                          f.weights[f.offsets[p]:f.offsets[p + 1]])


def test_assemble_tiles_inverts_crop(rng):
    f = random_field(rng, height=10, width=11)
    tiles = [((r, c), crop_field(f, r, min(r + 4, 10), c, min(c + 3, 11)))
             for r in range(0, 10, 4) for c in range(0, 11, 3)]
    assert_same_field(assemble_tiles(10, 11, f.map_height, f.map_width, reversed(tiles)), f)


def test_assemble_tiles_one_pass_with_known_counts(rng):
    f = random_field(rng, height=10, width=11)
    windows = [(r, c) for r in range(0, 10, 4) for c in range(0, 11, 3)]
    tiles = (((r, c), crop_field(f, r, min(r + 4, 10), c, min(c + 3, 11))) for r, c in windows)
    assert_same_field(assemble_tiles(10, 11, f.map_height, f.map_width, tiles,
                                     counts=f.kernels_per_pixel()), f)
    wrong = f.kernels_per_pixel().copy()
    wrong[0, 0] += 1
    tiles = (((r, c), crop_field(f, r, min(r + 4, 10), c, min(c + 3, 11))) for r, c in windows)
    with pytest.raises(InputError, match="differ from counts"):
        assemble_tiles(10, 11, f.map_height, f.map_width, tiles, counts=wrong)


def test_assemble_tiles_refuses_gaps(rng):
    f = random_field(rng)
    with pytest.raises(InputError, match="not covered"):
        assemble_tiles(7, 9, f.map_height, f.map_width, [((0, 0), crop_field(f, 0, 7, 0, 8))])


def test_empty_field_has_no_kernels():
    e = empty_field(3, 4, 8, 16)
    assert e.n_kernels == 0 and e.kernels_per_pixel().shape == (3, 4)


# ---------------------------------------------------------------- store

@pytest.mark.parametrize("tile", [None, (3, 4)])
def test_round_trip_exact(tmp_path, rng, tile):
    f = random_field(rng)
    err = rng.random((f.height, f.width)).astype(np.float32)
    save_field(tmp_path / "f.relume", f, meta_for(f, tile=tile, input_hashes={"lights": "abc"}),
               error=err)
    g, meta = load_field(tmp_path / "f.relume")
    assert_same_field(g, f)
    np.testing.assert_array_equal(FieldStore.open(tmp_path / "f.relume").assemble_error(), err)
    assert meta.fit_params == {"kernels": 5, "split": "energy", "tolerance": [0.01, None]}
    assert meta.provenance["input_hashes"] == {"lights": "abc"}
    assert meta.provenance["code_version"].startswith("relume")


def test_header_is_self_describing_json(tmp_path, rng):
    f = random_field(rng)
    save_field(tmp_path / "f.relume", f, meta_for(f, tile=(4, 4)))
    doc = json.loads((tmp_path / "f.relume" / "header.json").read_text())
    assert doc["format"] == "relume-field" and doc["version"] == FORMAT_VERSION
    assert doc["image"] == {"height": 7, "width": 9}
    assert doc["latlong"]["width"] == 16 and "zenith" in doc["latlong"]["convention"]
    assert (doc["tiles"]["rows"], doc["tiles"]["cols"]) == (2, 3)
    assert "created_utc" in doc["provenance"]


def test_float16_weights_within_tolerance(tmp_path, rng):
    f = random_field(rng)
    save_field(tmp_path / "h.relume", f, meta_for(f, weights_dtype="float16"))
    g, _ = load_field(tmp_path / "h.relume")
    np.testing.assert_array_equal(g.rects, f.rects)
    assert g.weights.dtype == np.float32 and (g.weights >= 0).all()
    np.testing.assert_allclose(g.weights, f.weights, rtol=0,
                               atol=FLOAT16_RELATIVE_TOLERANCE * f.weights.max())
    s32 = (tmp_path / "s.relume")
    save_field(s32, f, meta_for(f))
    assert FieldStore.open(tmp_path / "h.relume").nbytes_on_disk() < FieldStore.open(s32).nbytes_on_disk()


def test_no_pickle_in_tiles(tmp_path, rng):
    f = random_field(rng)
    store = save_field(tmp_path / "f.relume", f, meta_for(f, tile=(4, 4)))
    for key in store.keys():
        with np.load(store.tile_path(key), allow_pickle=False) as z:
            for name in z.files:
                assert z[name].dtype != object, name


def test_tile_by_tile_and_done_tiles(tmp_path, rng):
    f = random_field(rng)
    store = FieldStore.create(tmp_path / "t.relume", meta_for(f, tile=(4, 4)))
    assert store.done_tiles() == set() and len(store.keys()) == 6
    for key in store.keys()[:4]:
        r0, r1, c0, c1 = store.bounds(key)
        store.write_tile(key, KernelTile(crop_field(f, r0, r1, c0, c1), np.zeros((r1 - r0, c1 - c0))))
    assert store.done_tiles() == set(store.keys()[:4])
    with pytest.raises(FieldFormatError, match="missing"):
        store.assemble()
    again = FieldStore.create(tmp_path / "t.relume", meta_for(f, tile=(4, 4)), exist_ok=True)
    assert again.missing_tiles() == store.keys()[4:]
    for key in again.missing_tiles():
        r0, r1, c0, c1 = again.bounds(key)
        again.write_tile(key, KernelTile(crop_field(f, r0, r1, c0, c1), np.zeros((r1 - r0, c1 - c0))))
    assert_same_field(load_field(tmp_path / "t.relume")[0], f)
    assert not list((tmp_path / "t.relume" / "tiles").glob(".*"))  # no temporaries left


def test_create_refuses_other_fit_and_existing(tmp_path, rng):
    f = random_field(rng)
    FieldStore.create(tmp_path / "t.relume", meta_for(f, tile=(4, 4)))
    with pytest.raises(FieldFormatError, match="already exists"):
        FieldStore.create(tmp_path / "t.relume", meta_for(f, tile=(4, 4)))
    with pytest.raises(FieldFormatError, match="tile_height"):
        FieldStore.create(tmp_path / "t.relume", meta_for(f, tile=(3, 4)), exist_ok=True)
    with pytest.raises(FieldFormatError, match="input_hashes"):
        FieldStore.create(tmp_path / "t.relume", meta_for(f, tile=(4, 4), input_hashes={"a": "b"}),
                          exist_ok=True)


def test_truncated_tile_is_refused_and_not_done(tmp_path, rng):
    f = random_field(rng)
    store = save_field(tmp_path / "f.relume", f, meta_for(f, tile=(4, 4)))
    path = store.tile_path((1, 2))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FieldFormatError, match="t0001_0002.npz: unreadable"):
        load_field(tmp_path / "f.relume")
    assert (1, 2) not in store.done_tiles()


def test_tile_with_bad_content_is_refused(tmp_path, rng):
    f = random_field(rng)
    store = save_field(tmp_path / "f.relume", f, meta_for(f, tile=(4, 4)))
    path = store.tile_path((0, 0))
    with np.load(path) as z:
        arrays = {n: z[n] for n in z.files}
    arrays["rects"] = arrays["rects"].copy()
    arrays["rects"][0, 3] = 999
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(FieldFormatError, match="outside"):
        load_field(tmp_path / "f.relume")


def test_pickled_tile_is_refused(tmp_path, rng):
    f = random_field(rng)
    store = save_field(tmp_path / "f.relume", f, meta_for(f))
    path = store.tile_path((0, 0))
    with np.load(path) as z:
        arrays = {n: z[n] for n in z.files}
    arrays["weights"] = np.array([object()], dtype=object)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(FieldFormatError, match="needs pickle"):
        load_field(tmp_path / "f.relume")


def test_newer_version_refused(tmp_path, rng):
    f = random_field(rng)
    save_field(tmp_path / "f.relume", f, meta_for(f))
    hpath = tmp_path / "f.relume" / "header.json"
    doc = json.loads(hpath.read_text())
    doc["version"] = FORMAT_VERSION + 1
    hpath.write_text(json.dumps(doc))
    with pytest.raises(FieldFormatError, match=rf"header.json: format version {FORMAT_VERSION + 1} "
                                               rf"is newer .*up to {FORMAT_VERSION}"):
        load_field(tmp_path / "f.relume")


@pytest.mark.parametrize("damage, match", [
    (lambda p: (p / "header.json").unlink(), "header.json: missing"),
    (lambda p: (p / "header.json").write_text("{not json"), "not JSON"),
    (lambda p: (p / "header.json").write_text('{"format": "other", "version": 1}'), "'other'"),
])
def test_damaged_header_refused(tmp_path, rng, damage, match):
    f = random_field(rng)
    save_field(tmp_path / "f.relume", f, meta_for(f))
    damage(tmp_path / "f.relume")
    with pytest.raises(FieldFormatError, match=match):
        load_field(tmp_path / "f.relume")


def test_missing_store_and_overwrite(tmp_path, rng):
    with pytest.raises(FieldFormatError, match="no field store"):
        load_field(tmp_path / "absent.relume")
    f, g = random_field(rng), random_field(rng)
    save_field(tmp_path / "f.relume", f, meta_for(f))
    with pytest.raises(FieldFormatError, match="already exists"):
        save_field(tmp_path / "f.relume", g, meta_for(g))
    save_field(tmp_path / "f.relume", g, meta_for(g), overwrite=True)
    assert_same_field(load_field(tmp_path / "f.relume")[0], g)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.relume"]


def test_bytes_per_pixel_reports_storage(tmp_path, rng):
    f = random_field(rng, height=20, width=20, max_kernels=10)
    store = save_field(tmp_path / "f.relume", f, meta_for(f))
    # kernels dominate: 16 bytes rect + 12 bytes weight each, 8 offset + 4 error per pixel
    expect = (f.n_kernels * 28 + 400 * 12) / 400
    assert expect < store.bytes_per_pixel() < expect + 10
    assert isinstance(pickle.dumps(store.meta), bytes)  # metadata travels to Dask workers
    assert zipfile.is_zipfile(store.tile_path((0, 0)))


def test_create_after_a_kill_before_the_header(tmp_path, rng):
    f = random_field(rng)
    (tmp_path / "t.relume" / "tiles").mkdir(parents=True)
    store = FieldStore.create(tmp_path / "t.relume", meta_for(f), exist_ok=True)
    assert store.missing_tiles() == [(0, 0)]
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("a user's folder")
    with pytest.raises(FieldFormatError, match="header.json: missing"):
        FieldStore.create(tmp_path / "other", meta_for(f), exist_ok=True)
