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
from pipeline.bounded import NpzDeclared, parse_json, read_json, read_npz
from pipeline.digests import text_digest
from pipeline.errors import FieldFormatError
from pipeline.jsonable import jsonable
from stages.errors import InputError
from stages.field import KernelField, assemble_tiles, crop_field
from stages.smooth import CellGrid, SharpPixels, SmoothBasis, SmoothField, assemble_field
from stages.smooth.sharp import check_sharp

log = logging.getLogger(__name__)

FORMAT_NAME = "relume-field"
FORMAT_VERSION = 3
HEADER_NAME = "header.json"
BASIS_NAME = "basis.npz"
TILE_DIR = "tiles"
#: Models a store can hold: the paper's per-pixel kernels, or the shared smooth transport.
MODELS = ("kernels", "smooth")
LATLONG_CONVENTION = (
    "openexr-latlong: width = 2 x height; top row +y (zenith), bottom row -y; image centre +z; "
    "longitude atan2(x, z) decreases left to right; pixel (col, row) centre at "
    "((col + 0.5) / W, (row + 0.5) / H); rects (row0, row1, col0, col1) half-open map pixels"
)
WEIGHT_DTYPES = ("float32", "float16")
TILE_FILE = "t{row:04d}_{col:04d}.npz"
#: Limits on what a store may make relume read: the header's bytes and JSON nesting, an
#: image's or map's side, the tiles of one store, an ``.npz`` file's bytes (on disk and
#: decompressed), the training frames a basis holds.
MAX_HEADER_BYTES = 16 << 20
MAX_HEADER_DEPTH = 16
MAX_SIDE = 1 << 16
MAX_TILES = 1 << 20
MAX_NPZ_BYTES = 1 << 30
MAX_FRAMES = 1 << 20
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
    model: str = "kernels"

    def __post_init__(self) -> None:
        for name in ("height", "width", "map_height", "tile_height", "tile_width"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"FieldMeta.{name}: expected a positive size, got {getattr(self, name)}")
        if self.map_width != 2 * self.map_height:
            raise InputError(f"FieldMeta: map {self.map_width}x{self.map_height} is not 2:1")
        if self.halo < 0:
            raise InputError(f"FieldMeta.halo: expected >= 0, got {self.halo}")
        if self.model not in MODELS:
            raise InputError(f"FieldMeta.model: expected one of {MODELS}, got {self.model!r}")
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
        if self.model != "kernels":  # absent for kernels, so version-1 fingerprints still verify
            key["model"] = self.model
        return text_digest(json.dumps(jsonable(key), sort_keys=True, separators=(",", ":")))


def new_meta(height: int, width: int, map_height: int, map_width: int, *,
             tile: tuple[int, int] | None = None, halo: int = 0, weights_dtype: str = "float32",
             fit_params: Any = None, input_hashes: dict[str, str] | None = None,
             provenance: dict[str, Any] | None = None, model: str = "kernels") -> FieldMeta:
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
             "model": doc.get("model", "kernels")}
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

def _cv_curve(path: Path, text: str) -> dict[float, float]:
    """The cross-validation curve from its JSON text (JSON keys are strings): finite errors
    by lambda (none for a fixed lambda)."""
    curve = parse_json(text, 1, FieldFormatError, f"{path}: cv_curve")
    try:
        out = {float(k): float(v) for k, v in curve.items()}
    except (AttributeError, TypeError, ValueError):
        out = None
    if out is None or not np.isfinite([*out, *out.values()]).all():
        raise FieldFormatError(f"{path}: cv_curve {text[:60]!r} is no map of lambdas to finite errors")
    return out


#: What an array of a store's ``.npz`` file must be: its dtype names ("str": any text) and
#: its shape, each axis a size or a letter (the same letter is the same size in one file).
ArraySpec = tuple[tuple[str, ...], tuple[int | str, ...]]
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


def _check_offsets(path: Path, offsets: np.ndarray, kernels: int | None = None) -> None:
    """CSR offsets: from 0, never decreasing, ending at ``kernels`` (when known)."""
    end = int(offsets[-1]) if kernels is None else kernels
    if offsets[0] != 0 or offsets[-1] != end or (np.diff(offsets) < 0).any():
        raise FieldFormatError(f"{path}: offsets must rise monotonically from 0 to the {end} kernels "
                               f"(got {offsets[0]} .. {offsets[-1]}, "
                               f"{int((np.diff(offsets) < 0).sum())} decreasing)")


class FieldStore:
    """A field store on disk, written and read tile by tile.

    Use :meth:`create` or :meth:`open`; the constructor does no I/O.
    """

    def __init__(self, path: Path, meta: FieldMeta) -> None:
        self.path = Path(path)
        self.meta = meta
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

    # ---- tiles
    def write_tile(self, key: TileKey, tile_field: KernelField, error: np.ndarray) -> Path:
        """Write one tile atomically.

        Parameters
        ----------
        key : (i, j) tile key.
        tile_field : KernelField of exactly the tile's pixels, on the store's map size.
        error : (th, tw) per-pixel fit error (stored float32).
        """
        r0, r1, c0, c1 = self.bounds(key)
        th, tw = r1 - r0, c1 - c0
        if (tile_field.height, tile_field.width) != (th, tw):
            raise InputError(f"tile {key}: field of {tile_field.height}x{tile_field.width} pixels, "
                             f"expected {th}x{tw}")
        if (tile_field.map_height, tile_field.map_width) != (self.meta.map_height, self.meta.map_width):
            raise InputError(f"tile {key}: map {tile_field.map_width}x{tile_field.map_height}, expected "
                             f"{self.meta.map_width}x{self.meta.map_height}")
        err = np.asarray(error, dtype=np.float32)
        if err.shape != (th, tw):
            raise InputError(f"tile {key}: error of shape {err.shape}, expected {(th, tw)}")
        w = tile_field.weights
        if w.size and not (np.isfinite(w).all() and (w >= 0).all()):
            raise InputError(f"tile {key}: weights must be finite and non-negative")
        arrays = {
            "format_version": np.int64(FORMAT_VERSION),
            "fingerprint": np.array(self._fingerprint),
            "bounds": np.array([r0, r1, c0, c1], dtype=np.int64),
            "offsets": tile_field.offsets,
            "rects": tile_field.rects,
            "error": err,
        }
        if self.meta.weights_dtype == "float16":
            scale = np.float32(w.max()) if w.size and w.max() > 0 else np.float32(1)
            arrays["weights"] = (w / scale).astype(np.float16)
            arrays["weight_scale"] = scale
        else:
            arrays["weights"] = w
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return atomic_write_bytes(self.tile_path(key), buffer.getvalue())

    def _tile_spec(self, key: TileKey) -> tuple[dict[str, ArraySpec], dict[str, int]]:
        """The arrays tile ``key`` must hold (this store's model, version and weights dtype),
        and the bounds of their free sizes."""
        r0, r1, c0, c1 = self.bounds(key)
        th, tw = r1 - r0, c1 - c0
        n, texels = th * tw, self.meta.map_height * self.meta.map_width
        spec = {**_HEAD, "bounds": (("int64",), (4,)), "error": (("float32",), (th, tw))}
        if self.meta.model == "kernels":
            spec.update(offsets=(("int64",), (n + 1,)), rects=(("int32",), ("M", 4)),
                        weights=((self.meta.weights_dtype,), ("M", 3)))
            if self.meta.weights_dtype == "float16":
                spec["weight_scale"] = (("float32",), ())
            return spec, {"M": n * texels}
        spec.update(coeffs=(("float16",), (n, 3, "r")), scale=(("float32",), (n,)))
        if self.meta.format_version >= 3:
            spec.update(sharp_pixels=(("int64",), ("k",)), sharp_origin=(("int32",), ("k", 2)),
                        sharp_weights=(("float32",), ("k", 3, "w2")), sharp_gain=(("float32",), ("k", 3)),
                        sharp_window=(("int64",), ()))
        return spec, {"r": texels, "k": n, "w2": texels}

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

    def read_tile(self, key: TileKey) -> tuple[KernelField, np.ndarray]:
        """Read and check one tile: ``(KernelField of the tile, (th, tw) float32 error)``.

        Raises
        ------
        FieldFormatError
            If the file is missing, not a regular file inside the store, truncated, holds
            other arrays or values than the header announces, or needs pickle.
        """
        self._check_model("kernels")
        path = self.tile_path(key)
        r0, r1, c0, c1 = self.bounds(key)
        data = self._tile_arrays(key)
        weights = data["weights"]
        if self.meta.weights_dtype == "float16":
            scale = data["weight_scale"]
            if not (np.isfinite(scale) and scale > 0):
                raise FieldFormatError(f"{path}: weight_scale {scale}, expected a finite number > 0")
            weights = weights.astype(np.float32) * scale
        if not (np.isfinite(weights).all() and (weights >= 0).all()):
            raise FieldFormatError(f"{path}: weights must be finite and non-negative")
        rects = data["rects"]
        mh, mw = self.meta.map_height, self.meta.map_width
        if rects.size and ((rects[:, 0] < 0).any() or (rects[:, 1] > mh).any() or (rects[:, 2] < 0).any()
                           or (rects[:, 3] > mw).any() or (rects[:, 1] <= rects[:, 0]).any()
                           or (rects[:, 3] <= rects[:, 2]).any()):
            raise FieldFormatError(f"{path}: rectangles outside the {mw}x{mh} map or empty")
        _check_offsets(path, data["offsets"], len(rects))
        _check_error(path, data["error"])
        try:
            tf = KernelField(height=r1 - r0, width=c1 - c0, map_height=mh, map_width=mw,
                             offsets=data["offsets"], rects=rects, weights=weights)
        except InputError as exc:
            raise FieldFormatError(f"{path}: {exc}") from None
        return tf, data["error"]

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

    def assemble(self) -> KernelField | SmoothField:
        """The whole field from every tile (each read and checked): a :class:`KernelField`
        for ``model: kernels``, a :class:`~stages.smooth.SmoothField` for ``smooth``.

        Raises
        ------
        FieldFormatError
            If a tile is missing or corrupt (naming the file).
        """
        if self.meta.model == "smooth":
            return self._assemble_smooth()
        # two passes: kernel counts from the (small) offsets arrays, then one tile at a
        # time into the result, so memory holds the field once, not twice
        counts = np.zeros((self.meta.height, self.meta.width), dtype=np.int64)
        for key in self.keys():
            r0, r1, c0, c1 = self.bounds(key)
            offsets = self._tile_arrays(key, ("offsets",))["offsets"]
            _check_offsets(self.tile_path(key), offsets)
            counts[r0:r1, c0:c1] = np.diff(offsets).reshape(r1 - r0, c1 - c0)

        def tiles():
            for key in self.keys():
                r0, _, c0, _ = self.bounds(key)
                yield (r0, c0), self.read_tile(key)[0]

        try:
            return assemble_tiles(self.meta.height, self.meta.width, self.meta.map_height,
                                  self.meta.map_width, tiles(), counts=counts)
        except InputError as exc:  # a tile changed between the passes, or negative counts
            raise FieldFormatError(f"{self.path}: tiles inconsistent ({exc})") from None

    def assemble_error(self) -> np.ndarray:
        """(height, width) float32 per-pixel fit error from every tile."""
        out = np.empty((self.meta.height, self.meta.width), dtype=np.float32)
        for key in self.keys():
            r0, r1, c0, c1 = self.bounds(key)
            out[r0:r1, c0:c1] = (self.read_tile(key)[-1] if self.meta.model == "kernels"
                                 else self.read_smooth_tile(key)[2])
        return out

    # ---- the smooth model's shared basis and coefficient tiles
    def _check_model(self, model: str) -> None:
        if self.meta.model != model:
            raise FieldFormatError(f"{self.path}: holds a {self.meta.model!r} field, not {model!r}")

    def write_basis(self, basis: SmoothBasis) -> Path:
        """Write the smooth model's shared part (``basis.npz``) atomically."""
        self._check_model("smooth")
        g = basis.grid
        if (g.map_height, g.map_width) != (self.meta.map_height, self.meta.map_width):
            raise InputError(f"basis: cell grid over a {g.map_width}x{g.map_height} map, the store's "
                             f"map is {self.meta.map_width}x{self.meta.map_height}")
        arrays = {"format_version": np.int64(FORMAT_VERSION), "fingerprint": np.array(self._fingerprint),
                  "row_edges": np.asarray(g.row_edges, np.int64),
                  "col_edges": np.asarray(g.col_edges, np.int64),
                  "basis": np.asarray(basis.basis, np.float32),
                  "projector": np.asarray(basis.projector, np.float64),
                  "component_energy": np.asarray(basis.component_energy, np.float64),
                  "frame_weights": np.asarray(basis.frame_weights, np.float64),
                  "lam": np.float64(basis.lam), "sharp_cut": np.float64(basis.sharp_cut),
                  "cv_curve": np.array(json.dumps(jsonable(basis.cv_curve)))}
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return atomic_write_bytes(self.path / BASIS_NAME, buffer.getvalue())

    def _basis_arrays(self, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Arrays of ``basis.npz`` (all, or ``names``), checked against what the header implies
        before they are read, and its fingerprint against the header's."""
        self._check_model("smooth")
        path = self.path / BASIS_NAME
        if not (path.exists() or path.is_symlink()):
            raise FieldFormatError(f"{path}: missing (fit not finished? resume it)")
        mh, mw = self.meta.map_height, self.meta.map_width
        spec = {**_HEAD, "row_edges": (("int64",), ("rows",)), "col_edges": (("int64",), ("cols",)),
                "basis": (("float32",), ("cells", "r")), "projector": (("float64",), (3, "r", "N")),
                "component_energy": (("float64",), ("r",)), "frame_weights": (("float64",), ("N",)),
                "lam": (("float64",), ()), "cv_curve": (("str",), ())}
        if self.meta.format_version >= 3:
            spec["sharp_cut"] = (("float64",), ())
        limits = {"rows": mh + 1, "cols": mw + 1, "cells": mh * mw, "r": mh * mw, "N": MAX_FRAMES}
        data = _read_arrays(self.path, path, spec, limits, names)
        if str(data["fingerprint"]) != self._fingerprint:
            raise FieldFormatError(f"{path}: belongs to another fit (fingerprint differs from "
                                   f"{self.path / HEADER_NAME})")
        return data

    def has_basis(self) -> bool:
        """True when ``basis.npz`` exists, is well formed and belongs to this fit."""
        try:
            self._basis_arrays(("fingerprint",))
        except FieldFormatError:
            return False
        return True

    def read_basis(self) -> SmoothBasis:
        """The smooth model's shared part, checked against the header: a cell grid on the
        map, finite arrays of matching sizes."""
        path = self.path / BASIS_NAME
        d = self._basis_arrays()
        rows, cols = d["row_edges"], d["col_edges"]
        for edges, end in ((rows, self.meta.map_height), (cols, self.meta.map_width)):
            if len(edges) < 2 or edges[0] != 0 or edges[-1] > end or (np.diff(edges) <= 0).any():
                raise FieldFormatError(f"{path}: cell edges {edges.tolist()} do not rise from 0 "
                                       f"within the map's {end}")
        if d["basis"].shape[0] != (len(rows) - 1) * (len(cols) - 1):
            raise FieldFormatError(f"{path}: basis of {d['basis'].shape[0]} cells, the grid has "
                                   f"{(len(rows) - 1) * (len(cols) - 1)}")
        arrays = ("basis", "projector", "component_energy", "frame_weights", "lam")
        bad = [n for n in arrays if not np.isfinite(d[n]).all()]
        cut = float(d["sharp_cut"]) if "sharp_cut" in d else float("inf")
        if bad or np.isnan(cut) or cut < 0:
            raise FieldFormatError(f"{path}: non-finite {bad} or sharp_cut {cut} (expected >= 0)")
        grid = CellGrid(map_height=self.meta.map_height, map_width=self.meta.map_width,
                        row_edges=rows, col_edges=cols)
        return SmoothBasis(grid=grid, basis=d["basis"], projector=d["projector"], lam=float(d["lam"]),
                           cv_curve=_cv_curve(path, str(d["cv_curve"])),
                           component_energy=d["component_energy"], frame_weights=d["frame_weights"],
                           sharp_cut=cut)

    def write_smooth_tile(self, key: TileKey, coeffs: np.ndarray, scale: np.ndarray,
                          error: np.ndarray, sharp: SharpPixels) -> Path:
        """Write one tile of smooth-model coefficients atomically.

        Parameters
        ----------
        key : (i, j) tile key.
        coeffs : (th*tw, 3, r) float16, per pixel and channel the coefficients on the basis.
        scale : (th*tw,) float32, per-pixel scale (coefficient = coeffs * scale).
        error : (th, tw) per-pixel fit error (stored float32).
        sharp : SharpPixels of the tile, tile-local indices.
        """
        self._check_model("smooth")
        r0, r1, c0, c1 = self.bounds(key)
        n = (r1 - r0) * (c1 - c0)
        if coeffs.ndim != 3 or coeffs.shape[:2] != (n, 3) or coeffs.dtype != np.float16:
            raise InputError(f"tile {key}: coeffs {coeffs.shape} {coeffs.dtype}, expected ({n}, 3, r) "
                             "float16")
        if scale.shape != (n,) or scale.dtype != np.float32 or not np.isfinite(scale).all():
            raise InputError(f"tile {key}: scale {scale.shape} {scale.dtype}, expected ({n},) finite "
                             "float32")
        err = np.asarray(error, dtype=np.float32)
        if err.shape != (r1 - r0, c1 - c0):
            raise InputError(f"tile {key}: error of shape {err.shape}, expected {(r1 - r0, c1 - c0)}")
        if not isinstance(sharp, SharpPixels) or (sharp.count and sharp.pixels.max() >= n):
            raise InputError(f"tile {key}: sharp pixels must be SharpPixels with tile-local indices "
                             f"below {n}")
        arrays = {"format_version": np.int64(FORMAT_VERSION), "fingerprint": np.array(self._fingerprint),
                  "bounds": np.array([r0, r1, c0, c1], dtype=np.int64), "coeffs": coeffs,
                  "scale": scale, "error": err, "sharp_pixels": sharp.pixels,
                  "sharp_origin": sharp.origin, "sharp_weights": sharp.weights,
                  "sharp_gain": sharp.gain, "sharp_window": np.int64(sharp.window)}
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return atomic_write_bytes(self.tile_path(key), buffer.getvalue())

    def read_smooth_tile(self, key: TileKey
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, SharpPixels]:
        """``(coeffs (th*tw, 3, r) float16, scale (th*tw,) float32, error (th, tw) float32,
        sharp pixels (tile-local indices; none in a version 2 tile))``."""
        self._check_model("smooth")
        path = self.tile_path(key)
        data = self._tile_arrays(key)
        coeffs, scale, error = data["coeffs"], data["scale"], data["error"]
        if not (np.isfinite(coeffs).all() and np.isfinite(scale).all()):
            raise FieldFormatError(f"{path}: non-finite coefficients or scale")
        _check_error(path, error)
        return coeffs, scale, error, _tile_sharp(path, data, len(scale), self.meta.map_height,
                                                 self.meta.map_width)

    def _assemble_smooth(self) -> SmoothField:
        basis = self.read_basis()
        r = basis.basis.shape[1]
        n = self.meta.height * self.meta.width
        coeffs = np.zeros((n, 3, r), dtype=np.float16)
        scale = np.zeros(n, dtype=np.float32)
        pixel = np.arange(n).reshape(self.meta.height, self.meta.width)
        sharp = []
        for key in self.keys():
            r0, r1, c0, c1 = self.bounds(key)
            c, s, _, tile_sharp = self.read_smooth_tile(key)
            if c.shape[2] != r:
                raise FieldFormatError(f"{self.tile_path(key)}: rank {c.shape[2]}, the basis has {r}")
            idx = pixel[r0:r1, c0:c1].ravel()
            coeffs[idx] = c
            scale[idx] = s
            sharp.append(dataclasses.replace(tile_sharp, pixels=idx[tile_sharp.pixels]))
        windows = {p.window for p in sharp if p.count}
        if len(windows) > 1:
            raise FieldFormatError(f"{self.path}: tiles hold sharp windows of sizes {sorted(windows)}")
        field = assemble_field(basis, self.meta.height, self.meta.width, coeffs, scale, sharp,
                               windows.pop() if windows else 0)
        if field.sharp is not None and field.sharp.count:
            try:
                check_sharp(field.sharp, n, int(field.grid.row_edges[-1]), field.grid.map_width)
            except InputError as exc:
                raise FieldFormatError(f"{self.path}: {exc}") from None
        return field

    def covered(self) -> np.ndarray:
        """(height, width) bool: pixels the field models (own kernels, or a non-zero
        coefficient scale), read from each tile's small arrays only."""
        out = np.zeros((self.meta.height, self.meta.width), dtype=bool)
        for key in self.keys():
            r0, r1, c0, c1 = self.bounds(key)
            if self.meta.model == "kernels":
                offsets = self._tile_arrays(key, ("offsets",))["offsets"]
                _check_offsets(self.tile_path(key), offsets)
                counts = np.diff(offsets)
            else:
                counts = self._tile_arrays(key, ("scale",))["scale"]
            out[r0:r1, c0:c1] = (counts > 0).reshape(r1 - r0, c1 - c0)
        return out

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
            store.write_tile(key, crop_field(field, r0, r1, c0, c1), error[r0:r1, c0:c1])
    return FieldStore(path, meta)


def _tile_sharp(path: Path, data: dict[str, np.ndarray], n: int, map_height: int,
                map_width: int) -> SharpPixels:
    """The sharp pixels of a smooth tile's arrays (none in a version 2 tile), checked: ascending
    pixels of the tile, windows on the map, finite non-negative weights and gains."""
    from stages.smooth.sharp import no_sharp_pixels

    if "sharp_pixels" not in data:
        return no_sharp_pixels(0)
    sharp = SharpPixels(data["sharp_pixels"], data["sharp_origin"], data["sharp_weights"],
                        data["sharp_gain"], int(data["sharp_window"]))
    k, w, p, o = sharp.count, sharp.window, sharp.pixels, sharp.origin
    if (sharp.weights.shape[2] != w * w or w < 0 or (k and (
            w < 1 or p[0] < 0 or p[-1] >= n or (np.diff(p) <= 0).any()
            or (o[:, 0] < 0).any() or (o[:, 0] > map_height - w).any()
            or (o[:, 1] < 0).any() or (o[:, 1] >= map_width).any()))
            or not (np.isfinite(sharp.weights).all() and np.isfinite(sharp.gain).all()
                    and (sharp.weights >= 0).all() and (sharp.gain >= 0).all())):
        raise FieldFormatError(f"{path}: sharp pixel arrays do not match ({k} pixels, window {w}): "
                               f"expected ascending pixels below {n}, windows on the "
                               f"{map_width}x{map_height} map, finite weights and gains >= 0")
    return sharp


def load_field(path: str | os.PathLike) -> tuple[KernelField | SmoothField, FieldMeta]:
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
