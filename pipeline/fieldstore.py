"""The reflectance field on disk: a versioned, self-describing, tile-by-tile store.

A store is a directory (by convention ``NAME.relume``)::

    NAME.relume/
      header.json            format name + version, image and lat-long sizes, the
                             lat-long convention, tile grid, fit parameters,
                             provenance (input hashes, code version, created time)
      tiles/t0000_0000.npz   one file per tile of city pixels (numpy ``.npz``,
      tiles/t0000_0001.npz   loadable with ``allow_pickle=False``)
      ...

Two models share the layout; ``header.json``'s ``model`` names which (format
version 1 stores have no ``model`` and hold kernels).

``model: kernels`` (the paper's). Each tile file holds the tile's kernels as compressed sparse rows (docs/FORMATS.md,
:class:`stages.field.KernelField`): ``offsets`` (th*tw+1,) int64 relative to the
tile, ``rects`` (M, 4) int32 half-open ``(row0, row1, col0, col1)`` on the
lat-long map, ``weights`` (M, 3) non-negative float32 (or float16 scaled by the
float32 ``weight_scale``), ``error`` (th, tw) float32 per-pixel fit error, plus
``bounds`` (its pixel window), ``format_version`` and the header's
``fingerprint``.

``model: smooth`` (:mod:`stages.smooth`, format version 2). ``basis.npz`` holds the
shared part: the cell grid (``row_edges``, ``col_edges``), the basis ``V`` (cells, r)
float32, the projector (3, r, N) float64 that gives a pixel's coefficients from its
observations (so a resumed fit computes the missing tiles), the chosen ``lam``, the
cross-validation curve, each component's energy share and (version 3) the residual
cut of the sharp refinement. Each tile file holds ``coeffs`` (th*tw, 3, r) float16,
their per-pixel float32 ``scale`` and ``error``, and (version 3) the tile's sharp pixels
(:class:`stages.smooth.SharpPixels`, tile-local indices): ``sharp_pixels`` (k,) int64,
``sharp_origin`` (k, 2) int32, ``sharp_weights`` (k, 3, w*w) float32, ``sharp_gain``
(k, 3) float32 and ``sharp_window``. Version 2 stores (no sharp pixels) still load.

Reading trusts nothing in a store (it may be downloaded or shared): every file is read
through :mod:`pipeline.bounded` as a regular file inside the store, with size and JSON depth
limits, every ``.npz`` member's dtype, shape and size checked against the header before it
is decompressed, and the values checked as read (docs/FORMATS.md, "Reading a store").

Every write is atomic (temporary name, then rename), so a tile is
done exactly when its file exists and matches the header; tiles of one store can
be written by several processes at once.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
from dataclasses import dataclass, field as dc_field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.atomic import atomic_directory, atomic_write_bytes, atomic_write_text
from pipeline.bounded import NpzDeclared, read_json, read_npz
from pipeline.digests import text_digest
from pipeline.errors import FieldFormatError
from pipeline.jsonable import jsonable
from stages.errors import InputError
from stages.field import KernelField, crop_field
from stages.fit.transport import KernelTile, KernelTransport
from stages.transport import MODEL_NAMES, ArraySpec, TileLayout, model_named

log = logging.getLogger(__name__)

FORMAT_NAME = "relume-field"
FORMAT_VERSION = 3
HEADER_NAME = "header.json"
TILE_DIR = "tiles"
#: The model of a format version 1 store (its header names none).
VERSION_1_MODEL = KernelTransport.name
LATLONG_CONVENTION = (
    "openexr-latlong: width = 2 x height; top row +y (zenith), bottom row -y; image centre +z; "
    "longitude atan2(x, z) decreases left to right; pixel (col, row) centre at "
    "((col + 0.5) / W, (row + 0.5) / H); rects (row0, row1, col0, col1) half-open map pixels"
)
WEIGHT_DTYPES = ("float32", "float16")
TILE_FILE = "t{row:04d}_{col:04d}.npz"
#: Limits on what a store may make relume read: the header's bytes and JSON nesting, an
#: image's or map's side, the tiles of one store, an ``.npz`` file's bytes (on disk and
#: decompressed) (a model's codec bounds what its own arrays may hold).
MAX_HEADER_BYTES = 16 << 20
MAX_HEADER_DEPTH = 16
MAX_SIDE = 1 << 16
MAX_TILES = 1 << 20
MAX_NPZ_BYTES = 1 << 30
#: The entries of ``header.json`` and of its sections; any other is refused.
HEADER_KEYS = frozenset({"format", "version", "model", "image", "latlong", "tiles", "weights_dtype",
                         "fit_params", "provenance", "fingerprint"})
SECTION_KEYS = {"image": frozenset({"height", "width"}),
                "latlong": frozenset({"height", "width", "convention"}),
                "tiles": frozenset({"height", "width", "rows", "cols", "halo", "directory", "file"})}

TileKey = tuple[int, int]


@dataclass(frozen=True)
class FieldMeta:
    """Everything ``header.json`` says about a stored field.

    Attributes
    ----------
    height, width : int          City image size in pixels.
    map_height, map_width : int  Lat-long map size the kernels index.
    tile_height, tile_width : int
        Tile grid: tile ``(i, j)`` covers rows ``i*tile_height`` .. and columns
        ``j*tile_width`` .. (the last row/column of tiles may be smaller).
    halo : int                   Pixels fitted around each tile and cropped away.
    weights_dtype : str          "float32" or "float16" (scaled per tile) on disk.
    fit_params : dict            The fit parameters (JSON values).
    provenance : dict            ``input_hashes``, ``code_version``, ``created_utc``, ...
    convention : str             The lat-long convention the rectangles use.
    format_version : int         Store format version.
    model : str                  "kernels" or "smooth" (see the module docstring).
    """

    height: int
    width: int
    map_height: int
    map_width: int
    tile_height: int
    tile_width: int
    halo: int = 0
    weights_dtype: str = "float32"
    fit_params: dict[str, Any] = dc_field(default_factory=dict)
    provenance: dict[str, Any] = dc_field(default_factory=dict)
    convention: str = LATLONG_CONVENTION
    format_version: int = FORMAT_VERSION
    model: str = VERSION_1_MODEL

    def __post_init__(self) -> None:
        for name in ("height", "width", "map_height", "tile_height", "tile_width"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"FieldMeta.{name}: expected a positive size, got {getattr(self, name)}")
        if self.map_width != 2 * self.map_height:
            raise InputError(f"FieldMeta: map {self.map_width}x{self.map_height} is not 2:1")
        if self.halo < 0:
            raise InputError(f"FieldMeta.halo: expected >= 0, got {self.halo}")
        if self.model not in MODEL_NAMES:
            raise InputError(f"FieldMeta.model: expected one of {MODEL_NAMES}, got {self.model!r}")
        if self.weights_dtype not in WEIGHT_DTYPES:
            raise InputError(f"FieldMeta.weights_dtype: expected one of {WEIGHT_DTYPES}, "
                             f"got {self.weights_dtype!r}")

    @property
    def grid(self) -> tuple[int, int]:
        """(rows, cols) of tiles."""
        return (-(-self.height // self.tile_height), -(-self.width // self.tile_width))

    def fingerprint(self) -> str:
        """Digest of what decides the tiles' content (not the creation time or code version).

        Two headers with the same fingerprint describe the same fit, so the tiles of
        one are valid for the other (a resumed fit).
        """
        key = {
            "format_version": self.format_version,
            "sizes": [self.height, self.width, self.map_height, self.map_width],
            "tile": [self.tile_height, self.tile_width, self.halo],
            "weights_dtype": self.weights_dtype,
            "fit_params": self.fit_params,
            "input_hashes": self.provenance.get("input_hashes", {}),
            "convention": self.convention,
        }
        if self.model != VERSION_1_MODEL:  # absent there, so version-1 fingerprints still verify
            key["model"] = self.model
        return text_digest(json.dumps(jsonable(key), sort_keys=True, separators=(",", ":")))


def new_meta(height: int, width: int, map_height: int, map_width: int, *,
             tile: tuple[int, int] | None = None, halo: int = 0, weights_dtype: str = "float32",
             fit_params: Any = None, input_hashes: dict[str, str] | None = None,
             provenance: dict[str, Any] | None = None, model: str = VERSION_1_MODEL) -> FieldMeta:
    """A :class:`FieldMeta` with provenance filled in (code version, creation time).

    Parameters
    ----------
    height, width, map_height, map_width : int
        City image and lat-long map sizes.
    tile : (tile_height, tile_width), optional
        Tile grid; default one tile for the whole image.
    halo : int
        Halo of the tiled fit in pixels (recorded; it changes the result).
    weights_dtype : "float32" or "float16"
    fit_params : dataclass or dict, optional
        The fit parameters (a ``stages.fit.FitParams`` is converted field by field).
    input_hashes : dict, optional
        Digest of every input (files or arrays), by name.
    provenance : dict, optional
        Further facts to record (e.g. the input folders).
    model : "kernels" or "smooth"
    """
    th, tw = tile if tile is not None else (height, width)
    prov = {"input_hashes": dict(input_hashes or {}), "code_version": code_version(),
            "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    prov.update(provenance or {})
    return FieldMeta(height=height, width=width, map_height=map_height, map_width=map_width,
                     tile_height=th, tile_width=tw, halo=halo, weights_dtype=weights_dtype,
                     fit_params=jsonable(params_dict(fit_params)), provenance=jsonable(prov),
                     model=model)


def params_dict(params: Any) -> dict[str, Any]:
    """Fit parameters as a plain dict (from a dataclass, a mapping or None)."""
    if params is None:
        return {}
    if dataclasses.is_dataclass(params) and not isinstance(params, type):
        return dataclasses.asdict(params)
    return dict(params)


def code_version() -> str:
    """The installed relume version string."""
    try:
        return f"relume {metadata.version('relume')}"
    except metadata.PackageNotFoundError:
        return "relume (not installed)"


# --------------------------------------------------------------------------- header

def _header_json(meta: FieldMeta) -> dict[str, Any]:
    rows, cols = meta.grid
    return {
        "format": FORMAT_NAME,
        "version": meta.format_version,
        "model": meta.model,
        "image": {"height": meta.height, "width": meta.width},
        "latlong": {"height": meta.map_height, "width": meta.map_width,
                    "convention": meta.convention},
        "tiles": {"height": meta.tile_height, "width": meta.tile_width, "rows": rows,
                  "cols": cols, "halo": meta.halo, "directory": TILE_DIR, "file": TILE_FILE},
        "weights_dtype": meta.weights_dtype,
        "fit_params": meta.fit_params,
        "provenance": meta.provenance,
        "fingerprint": meta.fingerprint(),
    }


def _no_links(root: Path, path: Path) -> Path:
    """``path`` (below the store ``root``) if no part of it below ``root`` is a symbolic link.

    Every file of a store lies inside it: a link to elsewhere (another store's tile, a
    device, a file of the user's) is refused, whatever it points to.
    """
    part = root
    for name in path.relative_to(root).parts:
        part = part / name
        if part.is_symlink():
            raise FieldFormatError(f"{part}: a symbolic link; every file of the field store {root} "
                                   "must lie inside it")
    return path


def _read_header(path: Path) -> FieldMeta:
    hpath = path / HEADER_NAME
    if not path.is_dir():
        raise FieldFormatError(f"{path}: no field store here (expected a directory with {HEADER_NAME})")
    if not (hpath.exists() or hpath.is_symlink()):
        raise FieldFormatError(f"{hpath}: missing; {path} is not a complete field store")
    doc = read_json(_no_links(path, hpath), MAX_HEADER_BYTES, MAX_HEADER_DEPTH, FieldFormatError,
                    follow_links=False)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise FieldFormatError(f"{hpath}: format {found!r}, expected {FORMAT_NAME!r}")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise FieldFormatError(f"{hpath}: format version {version!r} is not a positive integer")
    if version > FORMAT_VERSION:
        raise FieldFormatError(
            f"{hpath}: format version {version} is newer than this relume supports "
            f"(up to {FORMAT_VERSION}); upgrade relume to read it")
    _check_header_keys(hpath, doc)
    meta = _header_meta(hpath, doc, version)
    tiles = doc["tiles"]
    rows, cols = meta.grid
    if (tiles["rows"], tiles["cols"]) != (rows, cols) or rows * cols > MAX_TILES:
        raise FieldFormatError(f"{hpath}: tiles.rows/cols {tiles['rows']}x{tiles['cols']}, the sizes "
                               f"give {rows}x{cols} (at most {MAX_TILES} tiles)")
    if (tiles["directory"], tiles["file"]) != (TILE_DIR, TILE_FILE):
        raise FieldFormatError(f"{hpath}: tiles.directory {tiles['directory']!r} and tiles.file "
                               f"{tiles['file']!r}, expected {TILE_DIR!r} and {TILE_FILE!r} (tiles "
                               "lie inside the store)")
    if doc.get("fingerprint") != meta.fingerprint():
        raise FieldFormatError(f"{hpath}: fingerprint does not match its content (edited by hand?)")
    return meta


def _check_header_keys(hpath: Path, doc: dict[str, Any]) -> None:
    """Refuse entries of ``header.json`` (or of its sections) this format does not have."""
    required = HEADER_KEYS - ({"model"} if doc["version"] == 1 else set())
    problems = [f"unknown entries {sorted(set(doc) - HEADER_KEYS)}"] if set(doc) - HEADER_KEYS else []
    problems += [f"missing entries {sorted(required - set(doc))}"] if required - set(doc) else []
    for name, keys in SECTION_KEYS.items():
        section = doc.get(name)
        if not isinstance(section, dict) or set(section) != keys:
            got = sorted(section) if isinstance(section, dict) else type(section).__name__
            problems.append(f"{name} holds {got}, expected {sorted(keys)}")
    for name in ("fit_params", "provenance"):
        if name in doc and not isinstance(doc[name], dict):
            problems.append(f"{name} is {type(doc[name]).__name__}, expected an object")
    if problems:
        raise FieldFormatError(f"{hpath}: {'; '.join(problems)}")


def _header_int(hpath: Path, doc: dict[str, Any], section: str, key: str, low: int) -> int:
    """``doc[section][key]``, an integer in ``low`` .. :data:`MAX_SIDE`."""
    value = doc[section][key]
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= MAX_SIDE:
        raise FieldFormatError(f"{hpath}: {section}.{key} is {value!r}, expected an integer in "
                               f"{low}..{MAX_SIDE}")
    return value


def _header_meta(hpath: Path, doc: dict[str, Any], version: int) -> FieldMeta:
    """The :class:`FieldMeta` of a header whose keys are checked."""
    texts = {"weights_dtype": doc["weights_dtype"], "convention": doc["latlong"]["convention"],
             "model": doc.get("model", VERSION_1_MODEL)}
    wrong = [k for k, v in texts.items() if not isinstance(v, str)]
    if wrong:
        raise FieldFormatError(f"{hpath}: {', '.join(wrong)} must be text")
    try:
        return FieldMeta(
            height=_header_int(hpath, doc, "image", "height", 1),
            width=_header_int(hpath, doc, "image", "width", 1),
            map_height=_header_int(hpath, doc, "latlong", "height", 1),
            map_width=_header_int(hpath, doc, "latlong", "width", 1),
            tile_height=_header_int(hpath, doc, "tiles", "height", 1),
            tile_width=_header_int(hpath, doc, "tiles", "width", 1),
            halo=_header_int(hpath, doc, "tiles", "halo", 0), fit_params=doc["fit_params"],
            provenance=doc["provenance"], format_version=version, **texts)
    except InputError as exc:
        raise FieldFormatError(f"{hpath}: {exc}") from None


def _write_json_atomic(dest: Path, doc: dict[str, Any]) -> None:
    atomic_write_text(dest, json.dumps(doc, indent=2, sort_keys=False) + "\n")


def _unfinished_create(path: Path) -> bool:
    """True for a store directory left by a create killed before its header was written."""
    if not path.is_dir() or (path / HEADER_NAME).exists():
        return False
    return ({p.name for p in path.iterdir()} <= {TILE_DIR}
            and not any((path / TILE_DIR).glob("*.npz")))


def _diff_meta(a: FieldMeta, b: FieldMeta) -> list[str]:
    names = ["model", "height", "width", "map_height", "map_width", "tile_height", "tile_width",
             "halo", "weights_dtype", "fit_params", "convention", "format_version"]
    out = [f"{n}: {getattr(a, n)!r} vs {getattr(b, n)!r}" for n in names
           if getattr(a, n) != getattr(b, n)]
    ha, hb = a.provenance.get("input_hashes", {}), b.provenance.get("input_hashes", {})
    if ha != hb:
        out.append("input_hashes differ (other inputs)")
    return out


# --------------------------------------------------------------------------- store

_HEAD: dict[str, ArraySpec] = {"format_version": (("int64",), ()), "fingerprint": (("str",), ())}


def _spec_text(spec: ArraySpec) -> str:
    dtypes, shape = spec
    return f"({', '.join(map(str, shape))}{',' if len(shape) == 1 else ''}) {' or '.join(dtypes)}"


def _check_declared(path: Path, declared: NpzDeclared, spec: dict[str, ArraySpec],
                    limits: dict[str, int]) -> None:
    """Refuse an ``.npz`` whose arrays (their names, dtypes and shapes, as declared before
    decompression) are not exactly ``spec``; ``limits`` bounds each letter's size."""
    unknown, missing = sorted(set(declared) - set(spec)), sorted(set(spec) - set(declared))
    if unknown or missing:
        raise FieldFormatError(f"{path}: arrays {sorted(declared)}, expected {sorted(spec)} "
                               f"(unexpected {unknown}, missing {missing})")
    sizes: dict[str, int] = {}
    for name, (dtype, shape) in declared.items():
        dtypes, axes = spec[name]
        dtype_ok = dtype.kind == "U" if dtypes == ("str",) else any(dtype == np.dtype(d) for d in dtypes)
        shape_ok = len(shape) == len(axes) and all(
            n == a if isinstance(a, int) else sizes.setdefault(a, n) == n and n <= limits[a]
            for n, a in zip(shape, axes))
        if not (dtype_ok and shape_ok):
            bounds = ", ".join(f"{a} <= {limits[a]}" for a in axes if isinstance(a, str))
            raise FieldFormatError(f"{path}: array {name!r} is {shape} {dtype}, expected "
                                   f"{_spec_text(spec[name])}{f' with {bounds}' if bounds else ''}")


def _read_arrays(root: Path, path: Path, spec: dict[str, ArraySpec], limits: dict[str, int],
                 names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Arrays (all, or ``names``) of the store ``root``'s file ``path``: a regular file inside
    the store whose arrays, checked against ``spec`` before decompression, are read without
    pickle (:func:`pipeline.bounded.read_npz`)."""
    return read_npz(_no_links(root, path), MAX_NPZ_BYTES,
                    lambda declared: _check_declared(path, declared, spec, limits), FieldFormatError,
                    names=names, follow_links=False)


def _check_error(path: Path, error: np.ndarray) -> None:
    """A tile's per-pixel fit error: finite and >= 0, or all NaN (unknown)."""
    if not (np.isnan(error).all() or (np.isfinite(error).all() and (error >= 0).all())):
        raise FieldFormatError(f"{path}: error holds NaN, inf or negative values (expected finite "
                               "errors >= 0, or all NaN when unknown)")


class FieldStore:
    """A field store on disk, written and read tile by tile.

    Use :meth:`create` or :meth:`open`; the constructor does no I/O.
    """

    def __init__(self, path: Path, meta: FieldMeta) -> None:
        self.path = Path(path)
        self.meta = meta
        self.model = model_named(meta.model)
        self._fingerprint = meta.fingerprint()

    # ---- opening
    @classmethod
    def create(cls, path: str | os.PathLike, meta: FieldMeta, *, exist_ok: bool = False) -> "FieldStore":
        """Create a store (directory + ``header.json``).

        Parameters
        ----------
        path : the store directory (created; its parent must exist or is created).
        meta : FieldMeta
        exist_ok : bool
            If the store exists: with True it is opened when its header describes
            the same fit (same :meth:`FieldMeta.fingerprint`: resume), else
            :class:`FieldFormatError`; with False an existing path is an error.
        """
        path = Path(path)
        if exist_ok and _unfinished_create(path):
            (path / TILE_DIR).mkdir(exist_ok=True)
            _write_json_atomic(path / HEADER_NAME, _header_json(meta))
            return cls(path, meta)
        if path.exists():
            if not exist_ok:
                raise FieldFormatError(f"{path}: already exists; remove it or choose another path")
            old = _read_header(path)
            if old.fingerprint() != meta.fingerprint():
                raise FieldFormatError(
                    f"{path}: existing store describes another fit ({'; '.join(_diff_meta(old, meta))}); "
                    "remove it or choose another path")
            (path / TILE_DIR).mkdir(exist_ok=True)
            return cls(path, old)
        path.mkdir(parents=True)
        (path / TILE_DIR).mkdir()
        _write_json_atomic(path / HEADER_NAME, _header_json(meta))
        return cls(path, meta)

    @classmethod
    def open(cls, path: str | os.PathLike) -> "FieldStore":
        """Open an existing store (reads and checks ``header.json`` only)."""
        path = Path(path)
        return cls(path, _read_header(path))

    # ---- grid
    def keys(self) -> list[TileKey]:
        """All tile keys ``(i, j)`` in row-major order."""
        rows, cols = self.meta.grid
        return [(i, j) for i in range(rows) for j in range(cols)]

    def bounds(self, key: TileKey) -> tuple[int, int, int, int]:
        """Pixel window ``(row0, row1, col0, col1)`` (half-open) of tile ``key``."""
        i, j = key
        rows, cols = self.meta.grid
        if not (0 <= i < rows and 0 <= j < cols):
            raise InputError(f"tile key {key}: expected 0 <= i < {rows} and 0 <= j < {cols}")
        th, tw = self.meta.tile_height, self.meta.tile_width
        return (i * th, min((i + 1) * th, self.meta.height), j * tw, min((j + 1) * tw, self.meta.width))

    def tile_path(self, key: TileKey) -> Path:
        """File of tile ``key``."""
        return self.path / TILE_DIR / TILE_FILE.format(row=key[0], col=key[1])

    # ---- tiles, through the model's codec
    def layout(self, key: TileKey | None = None) -> TileLayout:
        """The :class:`~stages.transport.TileLayout` of tile ``key`` (None: the whole image)."""
        if key is None:
            height, width = self.meta.height, self.meta.width
        else:
            r0, r1, c0, c1 = self.bounds(key)
            height, width = r1 - r0, c1 - c0
        return TileLayout(height, width, self.meta.map_height, self.meta.map_width,
                          self.meta.format_version, self.meta.weights_dtype)

    def write_tile(self, key: TileKey, result: Any) -> Path:
        """Write one tile's result (what the model's ``fit_tile`` returned) atomically.

        Raises
        ------
        InputError
            A result that does not fit the tile, naming it (nothing is written).
        """
        layout = self.layout(key)
        error = np.asarray(result.error, dtype=np.float32)
        try:
            if error.shape != (layout.height, layout.width):
                raise InputError(f"error of shape {error.shape}, expected "
                                 f"{(layout.height, layout.width)}")
            arrays = self.model.encode_tile(result, layout)
        except InputError as exc:
            raise InputError(f"tile {key}: {exc}") from None
        arrays = {"format_version": np.int64(FORMAT_VERSION), "fingerprint": np.array(self._fingerprint),
                  "bounds": np.array(self.bounds(key), dtype=np.int64), "error": error, **arrays}
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return atomic_write_bytes(self.tile_path(key), buffer.getvalue())

    def _tile_spec(self, key: TileKey) -> tuple[dict[str, ArraySpec], dict[str, int]]:
        """The arrays tile ``key`` must hold (the store's own and the model's), and the
        bounds of their free sizes."""
        layout = self.layout(key)
        spec, limits = self.model.tile_spec(layout)
        return {**_HEAD, "bounds": (("int64",), (4,)),
                "error": (("float32",), (layout.height, layout.width)), **spec}, limits

    def _tile_arrays(self, key: TileKey, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Arrays of tile ``key`` (all, or ``names``), checked against :meth:`_tile_spec` before
        they are read; ``fingerprint`` and ``bounds`` are checked against the header whenever
        they are read."""
        path = self.tile_path(key)
        if not (path.exists() or path.is_symlink()):
            raise FieldFormatError(f"{path}: tile {key} missing (fit not finished? resume it)")
        data = _read_arrays(self.path, path, *self._tile_spec(key), names=names)
        if "fingerprint" in data and str(data["fingerprint"]) != self._fingerprint:
            raise FieldFormatError(f"{path}: tile belongs to another fit (fingerprint differs from "
                                   f"{self.path / HEADER_NAME})")
        if "bounds" in data and data["bounds"].tolist() != list(self.bounds(key)):
            raise FieldFormatError(f"{path}: tile bounds {data['bounds'].tolist()}, header expects "
                                   f"{list(self.bounds(key))}")
        if "format_version" in data and not 1 <= int(data["format_version"]) <= FORMAT_VERSION:
            raise FieldFormatError(f"{path}: tile format version {int(data['format_version'])}, this "
                                   f"relume reads 1 .. {FORMAT_VERSION}; upgrade relume")
        return data

    def read_tile(self, key: TileKey) -> Any:
        """Read and check one tile: the model's result for it (as ``fit_tile`` returned it).

        Raises
        ------
        FieldFormatError
            If the file is missing, not a regular file inside the store, truncated, holds
            other arrays or values than the header announces, or needs pickle.
        """
        path = self.tile_path(key)
        data = self._tile_arrays(key)
        _check_error(path, data["error"])
        try:
            return self.model.decode_tile(data, self.layout(key))
        except InputError as exc:
            raise FieldFormatError(f"{path}: {exc}") from None

    def done_tiles(self) -> set[TileKey]:
        """Keys of the tiles whose file exists and matches the header.

        A tile file that cannot be read or belongs to another fit counts as not
        done (logged as a warning) so that a resumed fit writes it again.
        """
        done = set()
        for key in self.keys():
            path = self.tile_path(key)
            if not (path.exists() or path.is_symlink()):
                continue
            try:
                self._tile_arrays(key, ("fingerprint", "bounds"))
            except FieldFormatError as exc:
                log.warning("%s; the tile will be fitted again", exc)
                continue
            done.add(key)
        return done

    def missing_tiles(self) -> list[TileKey]:
        """Keys of tiles not yet done, row-major."""
        done = self.done_tiles()
        return [k for k in self.keys() if k not in done]

    def sizes(self) -> np.ndarray:
        """(height, width) int64: how much of the field each pixel holds (kernels, or 1 for a
        modelled pixel), read from each tile's small arrays only; 0 where none."""
        out = np.zeros((self.meta.height, self.meta.width), dtype=np.int64)
        for key in self.keys():
            r0, r1, c0, c1 = self.bounds(key)
            data = self._tile_arrays(key, self.model.size_arrays)
            try:
                sizes = self.model.pixel_sizes(data, self.layout(key))
            except InputError as exc:
                raise FieldFormatError(f"{self.tile_path(key)}: {exc}") from None
            out[r0:r1, c0:c1] = sizes.reshape(r1 - r0, c1 - c0)
        return out

    def covered(self) -> np.ndarray:
        """(height, width) bool: pixels the field models (:meth:`sizes` > 0)."""
        return self.sizes() > 0

    def assemble(self) -> Any:
        """The whole field from every tile (each read and checked): a
        :class:`~stages.field.KernelField` or a :class:`~stages.smooth.SmoothField`, as the
        store's model assembles it.

        Raises
        ------
        FieldFormatError
            If a tile is missing or corrupt (naming the file).
        """
        shared = self.read_shared() if self.model.shared_file else None
        sizes = self.sizes()
        tiles = ((self.bounds(key), self.read_tile(key)) for key in self.keys())
        try:
            return self.model.assemble(self.layout(), shared, sizes, tiles)
        except InputError as exc:  # tiles that disagree with each other or with the sizes
            raise FieldFormatError(f"{self.path}: tiles inconsistent ({exc})") from None

    def assemble_error(self) -> np.ndarray:
        """(height, width) float32 per-pixel fit error from every tile."""
        out = np.empty((self.meta.height, self.meta.width), dtype=np.float32)
        for key in self.keys():
            r0, r1, c0, c1 = self.bounds(key)
            out[r0:r1, c0:c1] = self.read_tile(key).error
        return out

    # ---- the shared part of a model that has one (the smooth model's basis)
    def _shared_path(self) -> Path:
        if self.model.shared_file is None:
            raise FieldFormatError(f"{self.path}: a {self.meta.model!r} field has no shared part")
        return self.path / self.model.shared_file

    def write_shared(self, part: Any) -> Path:
        """Write the model's shared part (what its ``decode_shared`` reads back) atomically."""
        path = self._shared_path()
        arrays = {"format_version": np.int64(FORMAT_VERSION), "fingerprint": np.array(self._fingerprint),
                  **self.model.encode_shared(part, self.layout())}
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return atomic_write_bytes(path, buffer.getvalue())

    def _shared_arrays(self, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Arrays of the shared part's file (all, or ``names``), checked against the model's
        spec before they are read, and its fingerprint against the header's."""
        path = self._shared_path()
        if not (path.exists() or path.is_symlink()):
            raise FieldFormatError(f"{path}: missing (fit not finished? resume it)")
        spec, limits = self.model.shared_spec(self.layout())
        data = _read_arrays(self.path, path, {**_HEAD, **spec}, limits, names)
        if str(data["fingerprint"]) != self._fingerprint:
            raise FieldFormatError(f"{path}: belongs to another fit (fingerprint differs from "
                                   f"{self.path / HEADER_NAME})")
        return data

    def has_shared(self) -> bool:
        """True when the shared part's file exists, is well formed and belongs to this fit."""
        try:
            self._shared_arrays(("fingerprint",))
        except FieldFormatError:
            return False
        return True

    def read_shared(self) -> Any:
        """The model's shared part, checked against the header (e.g. the smooth model's
        :class:`~stages.smooth.SmoothBasis`)."""
        data = self._shared_arrays()
        try:
            return self.model.decode_shared(data, self.layout())
        except InputError as exc:
            raise FieldFormatError(f"{self._shared_path()}: {exc}") from None

    def nbytes_on_disk(self) -> int:
        """Bytes of the header and all tile files."""
        files = [self.path / HEADER_NAME] + [self.tile_path(k) for k in self.keys()]
        return sum(f.stat().st_size for f in files if f.is_file())

    def bytes_per_pixel(self) -> float:
        """Bytes of the tile files per city pixel (the header's fixed size left out)."""
        tiles = sum(f.stat().st_size for f in map(self.tile_path, self.keys()) if f.is_file())
        return tiles / (self.meta.height * self.meta.width)


def save_field(path: str | os.PathLike, field: KernelField, meta: FieldMeta, *,
               error: np.ndarray | None = None, overwrite: bool = False) -> FieldStore:
    """Write a whole field as a store, atomically (built under a temporary name, then renamed).

    Parameters
    ----------
    path : store directory.
    field : KernelField whose sizes match ``meta``.
    meta : FieldMeta (its tile grid splits the field into tile files).
    error : (height, width) per-pixel fit error, optional (stored as NaN if absent).
    overwrite : replace an existing store at ``path``.
    """
    path = Path(path)
    if (field.height, field.width, field.map_height, field.map_width) != (
            meta.height, meta.width, meta.map_height, meta.map_width):
        raise InputError(f"field {field.height}x{field.width} over map {field.map_width}x"
                         f"{field.map_height} does not match meta {meta.height}x{meta.width} over "
                         f"{meta.map_width}x{meta.map_height}")
    if error is None:
        error = np.full((field.height, field.width), np.nan, dtype=np.float32)
    if np.shape(error) != (field.height, field.width):
        raise InputError(f"error: shape {np.shape(error)}, expected {(field.height, field.width)}")
    if path.exists() and not overwrite:
        raise FieldFormatError(f"{path}: already exists; pass overwrite=True or choose another path")
    with atomic_directory(path) as tmp:
        store = FieldStore.create(tmp, meta)
        for key in store.keys():
            r0, r1, c0, c1 = store.bounds(key)
            store.write_tile(key, KernelTile(crop_field(field, r0, r1, c0, c1),
                                             np.asarray(error[r0:r1, c0:c1], np.float32)))
    return FieldStore(path, meta)


def load_field(path: str | os.PathLike) -> tuple[Any, FieldMeta]:
    """Read a complete store: ``(field, FieldMeta)``; no pickle involved. The field is a
    :class:`KernelField` or a :class:`~stages.smooth.SmoothField` (``meta.model``).

    Raises
    ------
    FieldFormatError
        Missing or corrupt header or tile, a tile of another fit, or a format
        version newer than :data:`FORMAT_VERSION`.
    """
    store = FieldStore.open(path)
    return store.assemble(), store.meta
