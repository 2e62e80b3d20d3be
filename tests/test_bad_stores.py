"""Field stores are untrusted (issue 18): real stores written by the real fits (both models),
tampered, must be refused by ``relume render`` naming the file and what is wrong, every read
bounded, and a store changed in place after the pipeline recorded it must not pass as unchanged."""

import dataclasses
import io
import json
import os
import re
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from pipeline.catalog import Catalog
from pipeline.cli import main
from pipeline.fitting import fit_arrays
from pipeline.fieldstore import HEADER_NAME, MAX_HEADER_BYTES, MAX_HEADER_DEPTH, FieldStore
from pipeline.imageio import write_latlong_exr
from stages.fit import FitParams
from stages.smooth import SmoothParams
from stages.smooth.transport import SmoothTransport
from tiny_site import site_config, write_inbox

BASIS = SmoothTransport.shared_file

#: The test scene: city pixels, lat-long map height (width 2x), frames, tile side.
IMG, MAP_H, FRAMES, TILE = 16, 4, 12, 8
TILE_00 = Path("tiles") / "t0000_0000.npz"


def _scene():
    rng = np.random.default_rng(18)
    lights = rng.exponential(1.0, (FRAMES, MAP_H, 2 * MAP_H, 3)).astype(np.float32)
    transport = rng.exponential(1.0, (IMG * IMG, 2 * MAP_H * MAP_H))
    images = np.einsum("pk,nkc->npc", transport, lights.reshape(FRAMES, -1, 3))
    return lights, (images / images.mean()).reshape(FRAMES, IMG, IMG, 3).astype(np.float32)


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, Path]:
    """One store per model, fitted once, and a light to render them under."""
    root = tmp_path_factory.mktemp("stores")
    lights, images = _scene()
    fit_arrays(lights, images, FitParams(kernels=4), root / "kernels.relume", tile=(TILE, TILE),
               workers=1, progress=False)
    fit_arrays(lights, images, SmoothParams(cell_rows=2, cell_cols=4, rank=4, lambdas=(0.1, 1.0)),
               root / "smooth.relume", tile=(TILE, TILE), workers=1, progress=False)
    write_latlong_exr(root / "light.exr", lights[0])
    return {"kernels": root / "kernels.relume", "smooth": root / "smooth.relume",
            "light": root / "light.exr"}


def _copy(stores, model: str, tmp_path: Path) -> Path:
    store = tmp_path / f"{model}.relume"
    shutil.copytree(stores[model], store)
    return store


def _render(stores, store: Path, tmp_path: Path, capsys) -> tuple[int, str]:
    code = main(["-q", "render", str(store), "--lights", str(stores["light"]),
                 "--out", str(tmp_path / "out")])
    return code, capsys.readouterr().err


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _rewrite(path: Path, **changes) -> None:
    """Write the ``.npz`` again with some arrays replaced (``None``: removed)."""
    arrays = {**_arrays(path), **changes}
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})


def _edit_header(store: Path, edit, **meta_changes) -> None:
    """Change ``header.json``; with ``meta_changes`` its fingerprint is recomputed for them
    (a tamperer can: the fingerprint is no secret)."""
    meta = FieldStore.open(store).meta
    doc = json.loads((store / HEADER_NAME).read_text())
    edit(doc)
    if meta_changes:
        doc["fingerprint"] = dataclasses.replace(meta, **meta_changes).fingerprint()
    (store / HEADER_NAME).write_text(json.dumps(doc))


def _elsewhere(store: Path, relative: Path) -> Path:
    """A copy of the store's file or folder ``relative`` outside the store."""
    target = store.parent / "elsewhere" / relative.name
    target.parent.mkdir(exist_ok=True)
    (shutil.copytree if (store / relative).is_dir() else shutil.copy)(store / relative, target)
    return target


def _link_out(store: Path, relative: Path) -> None:
    target = _elsewhere(store, relative)
    (shutil.rmtree if (store / relative).is_dir() else os.remove)(store / relative)
    (store / relative).symlink_to(target)


def _tile(store: Path, **changes) -> None:
    _rewrite(store / TILE_00, **changes)


def _tile_with(store: Path, name: str, change) -> None:
    arrays = _arrays(store / TILE_00)
    _tile(store, **{name: change(arrays[name])})


def _set(array: np.ndarray, index, value) -> np.ndarray:
    out = array.copy()
    out[index] = value
    return out


def _sharp_pixel(store: Path, origin) -> None:
    """One sharp pixel in tile (0, 0), its window at ``origin`` on the map."""
    w = int(_arrays(store / TILE_00)["sharp_window"])
    _tile(store, sharp_pixels=np.array([0], np.int64), sharp_origin=np.array([origin], np.int32),
          sharp_weights=np.zeros((1, 3, w * w), np.float32), sharp_gain=np.ones((1, 3), np.float32))


def _header_int(section: str, key: str, value):
    return lambda doc: doc[section].__setitem__(key, value)


TAMPERED = [
    # paths that leave the store
    ("kernels", "tiles dir ..", lambda s: _edit_header(s, _header_int("tiles", "directory", "../x")),
     "tiles.directory '../x'"),
    ("smooth", "tiles dir absolute", lambda s: _edit_header(s, _header_int("tiles", "directory", "/tmp")),
     "tiles.directory '/tmp'"),
    ("kernels", "tile file pattern", lambda s: _edit_header(s, _header_int("tiles", "file", "../{row}.npz")),
     "tiles.file"),
    ("kernels", "tiles folder linked elsewhere", lambda s: _link_out(s, Path("tiles")), "tiles: a symbolic link"),
    ("smooth", "tile linked elsewhere", lambda s: _link_out(s, TILE_00), "t0000_0000.npz: a symbolic link"),
    ("smooth", "basis linked elsewhere", lambda s: _link_out(s, Path(BASIS)), "basis.npz: a symbolic link"),
    # arrays: extra, shape, dtype
    ("kernels", "extra array", lambda s: _tile(s, extra=np.zeros(3)), "unexpected \\['extra'\\]"),
    ("smooth", "extra array", lambda s: _tile(s, notes=np.array("hi")), "unexpected \\['notes'\\]"),
    ("kernels", "version shaped (1,)", lambda s: _tile_with(s, "format_version", lambda a: a.reshape(1)),
     "'format_version' is \\(1,\\)"),
    ("smooth", "window shaped (1,)", lambda s: _tile_with(s, "sharp_window", lambda a: a.reshape(1)),
     "'sharp_window' is \\(1,\\)"),
    ("kernels", "rects int64", lambda s: _tile_with(s, "rects", lambda a: a.astype(np.int64)),
     "'rects' is .* int64, expected \\(M, 4\\) int32"),
    ("smooth", "version float", lambda s: _tile_with(s, "format_version", lambda a: a.astype(np.float64)),
     "'format_version' is \\(\\) float64"),
    # non-finite values
    ("kernels", "NaN error", lambda s: _tile_with(s, "error", lambda a: _set(a, (0, 0), np.nan)),
     "error holds NaN, inf or negative"),
    ("smooth", "inf error", lambda s: _tile_with(s, "error", lambda a: _set(a, (1, 1), np.inf)),
     "error holds NaN, inf or negative"),
    ("smooth", "NaN basis", lambda s: _rewrite(s / BASIS, basis=_set(_arrays(s / BASIS)["basis"],
                                                                         (0, 0), np.nan)),
     "basis.npz: non-finite \\['basis'\\]"),
    ("smooth", "inf projector", lambda s: _rewrite(
        s / BASIS, projector=_set(_arrays(s / BASIS)["projector"], (0, 0, 0), np.inf)),
     "basis.npz: non-finite \\['projector'\\]"),
    # unknown header keys, sizes that are no integers, a tile grid that is not the sizes'
    ("kernels", "unknown header key", lambda s: _edit_header(s, lambda d: d.__setitem__("extra", 1)),
     "unknown entries \\['extra'\\]"),
    ("smooth", "unknown section key", lambda s: _edit_header(s, _header_int("tiles", "extra", 1)),
     "tiles holds"),
    ("kernels", "fractional height", lambda s: _edit_header(s, _header_int("image", "height", 16.5)),
     "image.height is 16.5"),
    ("smooth", "tile rows", lambda s: _edit_header(s, _header_int("tiles", "rows", 99)), "tiles.rows/cols 99x2"),
    ("kernels", "huge image", lambda s: _edit_header(s, _header_int("image", "width", 10 ** 9), width=10 ** 9),
     "image.width is 1000000000"),
    # out-of-range indices, offsets not monotone
    ("smooth", "sharp window off the map", lambda s: _sharp_pixel(s, (MAP_H, 0)), "windows on the"),
    ("smooth", "negative sharp window", lambda s: _sharp_pixel(s, (0, -1)), "windows on the"),
    ("kernels", "offsets not monotone", lambda s: _tile_with(s, "offsets", lambda a: _set(a, 1, a[2] + 1)),
     "offsets must rise monotonically"),
]


@pytest.mark.parametrize("model, what, damage, match", TAMPERED, ids=[f"{m}-{w}" for m, w, *_ in TAMPERED])
def test_tampered_store_is_refused_by_render(stores, tmp_path, capsys, model, what, damage, match):
    store = _copy(stores, model, tmp_path)
    code, err = _render(stores, store, tmp_path, capsys)
    assert code == 0, err
    damage(store)
    code, err = _render(stores, store, tmp_path, capsys)
    assert code == 1
    assert str(store) in err and "Traceback" not in err
    assert re.search(match, err), err


# ------------------------------------------------------------------- bounded reads

def _fifo_header(store: Path) -> None:
    (store / HEADER_NAME).unlink()
    os.mkfifo(store / HEADER_NAME)


def _zero_header(store: Path) -> None:
    (store / HEADER_NAME).unlink()
    (store / HEADER_NAME).symlink_to("/dev/zero")


def _big_header(store: Path) -> None:
    with open(store / HEADER_NAME, "r+b") as fh:
        fh.truncate(MAX_HEADER_BYTES + 1)


def _deep_header(store: Path) -> None:
    text = (store / HEADER_NAME).read_text()
    deep = "[" * 100000 + "]" * 100000
    (store / HEADER_NAME).write_text(text.replace('"fit_params": {', f'"deep": {deep}, "fit_params": {{', 1))


def _npz(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buffer.getvalue()


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array)
    return buffer.getvalue()


def _bomb_member(store: Path) -> None:
    """An extra member of 256 MiB of zeros, a few hundred KiB compressed."""
    members = {f"{k}.npy": _npy(v) for k, v in _arrays(store / TILE_00).items()}
    members["junk.npy"] = _npy(np.zeros(1 << 26, np.float32))
    (store / TILE_00).write_bytes(_npz(members))


def _longer_member(store: Path) -> None:
    """``error`` followed by 64 MiB its header does not declare."""
    arrays = _arrays(store / TILE_00)
    members = {f"{k}.npy": _npy(v) for k, v in arrays.items()}
    members["error.npy"] += bytes(1 << 26)
    (store / TILE_00).write_bytes(_npz(members))


BOUNDED = [
    ("kernels", _fifo_header, "header.json: a FIFO, expected a regular file"),
    ("smooth", _zero_header, "header.json: a symbolic link"),
    ("kernels", _big_header, f"header.json: {MAX_HEADER_BYTES + 1} bytes, expected a regular file of at most"),
    ("smooth", _deep_header, f"nested deeper than {MAX_HEADER_DEPTH} levels"),
    ("kernels", _bomb_member, "unexpected \\['junk'\\]"),
    ("smooth", _longer_member, "'error' declares [0-9]+ bytes in the zip directory"),
]


@pytest.mark.parametrize("model, damage, match", BOUNDED, ids=[d.__name__ for _, d, _ in BOUNDED])
def test_unbounded_reads_are_refused(stores, tmp_path, capsys, model, damage, match):
    store = _copy(stores, model, tmp_path)
    damage(store)
    code, err = _render(stores, store, tmp_path, capsys)
    assert code == 1 and "Traceback" not in err
    assert re.search(match, err), err


def test_an_all_nan_error_is_no_tampering(stores, tmp_path, capsys):
    """An all-NaN error (unknown: ``save_field`` without errors) is no tampering."""
    store = _copy(stores, "kernels", tmp_path)
    _tile_with(store, "error", lambda a: np.full_like(a, np.nan))
    assert _render(stores, store, tmp_path, capsys)[0] == 0


# ------------------------------------------------------------------- the pipeline's record

@pytest.fixture(scope="module")
def inbox(tmp_path_factory) -> Path:
    return write_inbox(tmp_path_factory.mktemp("site") / "inbox")


def _run(config: Path, *args: str) -> int:
    return main(["-q", "run", str(config), "--no-progress", *args])


def test_a_store_changed_in_place_is_not_skipped_as_unchanged(tmp_path, inbox, capsys):
    config = site_config(tmp_path, inbox, fit={"model": "smooth", "tile_size": 8, "workers": 1,
                                                "holdout_pairs": 2},
                         render={"batch_size": 4, "sequences": [{"kind": "bars", "name": "bars",
                                                                  "positions": 2}]})
    assert _run(config, "--to", "render") == 0
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        store = Path(cat.latest_field().path)
    tile = store / TILE_00
    arrays = _arrays(tile)
    _rewrite(tile, scale=arrays["scale"] * np.float32(2))  # well formed, only not what was fitted
    capsys.readouterr()
    assert _run(config, "--to", "render") == 1
    err = capsys.readouterr().err
    assert f"{store} changed since the fit stage wrote it" in err
    assert _run(config, "--only", "export", "--force") == 0  # its report reads the store too
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        report = cat.stage_record("export", "report")
    assert report.status == "failed" and "changed since the fit stage wrote it" in report.reason
    assert _run(config, "--to", "render", "--force") == 1  # a forced fit would resume from it
    assert _run(config, "--only", "render", "--force") == 0  # render checks before loading:
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:  # its item fails, the batch goes on
        rendered = cat.stage_record("render", "bars")
    assert rendered.status == "failed" and "changed since the fit stage wrote it" in rendered.reason
    shutil.rmtree(store)
    assert _run(config, "--to", "render") == 0
    np.testing.assert_array_equal(_arrays(tile)["scale"], arrays["scale"])
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as cat:
        assert cat.stage_record("fit", "field").status == "done"
        assert cat.stage_record("render", "bars").status == "done"
