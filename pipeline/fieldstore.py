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
import zipfile
from dataclasses import dataclass, field as dc_field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.atomic import atomic_directory, atomic_write_bytes, atomic_write_text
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
                  "cols": cols, "halo": meta.halo, "directory": TILE_DIR,
                  "file": "t{row:04d}_{col:04d}.npz"},
        "weights_dtype": meta.weights_dtype,
        "fit_params": meta.fit_params,
        "provenance": meta.provenance,
        "fingerprint": meta.fingerprint(),
    }


def _read_header(path: Path) -> FieldMeta:
    hpath = path / HEADER_NAME
    if not path.is_dir():
        raise FieldFormatError(f"{path}: no field store here (expected a directory with {HEADER_NAME})")
    try:
        doc = json.loads(hpath.read_text())
    except FileNotFoundError:
        raise FieldFormatError(f"{hpath}: missing; {path} is not a complete field store") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FieldFormatError(f"{hpath}: unreadable or not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise FieldFormatError(f"{hpath}: format {found!r}, expected {FORMAT_NAME!r}")
    version = doc.get("version")
    if not isinstance(version, int) or version < 1:
        raise FieldFormatError(f"{hpath}: format version {version!r} is not a positive integer")
    if version > FORMAT_VERSION:
        raise FieldFormatError(
            f"{hpath}: format version {version} is newer than this relume supports "
            f"(up to {FORMAT_VERSION}); upgrade relume to read it")
    try:
        meta = FieldMeta(
            height=int(doc["image"]["height"]), width=int(doc["image"]["width"]),
            map_height=int(doc["latlong"]["height"]), map_width=int(doc["latlong"]["width"]),
            tile_height=int(doc["tiles"]["height"]), tile_width=int(doc["tiles"]["width"]),
            halo=int(doc["tiles"]["halo"]), weights_dtype=str(doc["weights_dtype"]),
            fit_params=dict(doc["fit_params"]), provenance=dict(doc["provenance"]),
            convention=str(doc["latlong"]["convention"]), format_version=version,
            model=str(doc.get("model", "kernels")))
    except (KeyError, TypeError, ValueError) as exc:
        raise FieldFormatError(f"{hpath}: missing or invalid entry ({type(exc).__name__}: {exc})") from None
    except InputError as exc:
        raise FieldFormatError(f"{hpath}: {exc}") from None
    if doc.get("fingerprint") != meta.fingerprint():
        raise FieldFormatError(f"{hpath}: fingerprint does not match its content (edited by hand?)")
    return meta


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

def _cv_curve(text: str) -> dict[float, float]:
    """The cross-validation curve from its JSON text (JSON keys are strings)."""
    return {float(k): float(v) for k, v in json.loads(text).items()}


_NPZ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError)


def _load_npz(path: Path, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Arrays of an ``.npz`` file (all, or only ``names``), never unpickling."""
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
        return {name: z[name] for name in (z.files if names is None else names)}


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
        return self.path / TILE_DIR / f"t{key[0]:04d}_{key[1]:04d}.npz"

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

    def _tile_arrays(self, key: TileKey, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        path = self.tile_path(key)
        if not path.is_file():
            raise FieldFormatError(f"{path}: tile {key} missing (fit not finished? resume it)")
        try:
            return _load_npz(path, names)
        except _NPZ_ERRORS as exc:
            raise FieldFormatError(f"{path}: unreadable tile ({type(exc).__name__}: {exc})") from None

    def read_tile(self, key: TileKey) -> tuple[KernelField, np.ndarray]:
        """Read and check one tile: ``(KernelField of the tile, (th, tw) float32 error)``.

        Raises
        ------
        FieldFormatError
            If the file is missing, truncated, holds other data than the header
            announces, or needs pickle.
        """
        path = self.tile_path(key)
        r0, r1, c0, c1 = self.bounds(key)
        th, tw = r1 - r0, c1 - c0
        data = self._tile_arrays(key)
        need = ("format_version", "fingerprint", "bounds", "offsets", "rects", "weights", "error")
        missing = [n for n in need if n not in data]
        if missing:
            raise FieldFormatError(f"{path}: tile lacks {missing}")
        version = int(data["format_version"])
        if version > FORMAT_VERSION:
            raise FieldFormatError(f"{path}: tile format version {version} is newer than supported "
                                   f"({FORMAT_VERSION}); upgrade relume")
        if str(data["fingerprint"]) != self._fingerprint:
            raise FieldFormatError(f"{path}: tile belongs to another fit (fingerprint differs from "
                                   f"{self.path / HEADER_NAME})")
        if data["bounds"].tolist() != [r0, r1, c0, c1]:
            raise FieldFormatError(f"{path}: tile bounds {data['bounds'].tolist()}, header expects "
                                   f"{[r0, r1, c0, c1]}")
        weights = data["weights"]
        if self.meta.weights_dtype == "float16":
            if weights.dtype != np.float16 or "weight_scale" not in data:
                raise FieldFormatError(f"{path}: expected float16 weights with a weight_scale")
            weights = weights.astype(np.float32) * np.float32(data["weight_scale"])
        elif weights.dtype != np.float32:
            raise FieldFormatError(f"{path}: weights are {weights.dtype}, header says float32")
        try:
            tf = KernelField(height=th, width=tw, map_height=self.meta.map_height,
                             map_width=self.meta.map_width, offsets=data["offsets"],
                             rects=data["rects"], weights=weights)
        except InputError as exc:
            raise FieldFormatError(f"{path}: {exc}") from None
        rects = tf.rects
        if rects.size and ((rects[:, 0] < 0).any() or (rects[:, 1] > tf.map_height).any()
                           or (rects[:, 2] < 0).any() or (rects[:, 3] > tf.map_width).any()
                           or (rects[:, 1] <= rects[:, 0]).any() or (rects[:, 3] <= rects[:, 2]).any()):
            raise FieldFormatError(f"{path}: rectangles outside the {tf.map_width}x{tf.map_height} map "
                                   "or empty")
        if weights.size and not (np.isfinite(weights).all() and (weights >= 0).all()):
            raise FieldFormatError(f"{path}: weights must be finite and non-negative")
        error = data["error"]
        if error.shape != (th, tw) or error.dtype != np.float32:
            raise FieldFormatError(f"{path}: error is {error.shape} {error.dtype}, expected "
                                   f"{(th, tw)} float32")
        return tf, error

    def done_tiles(self) -> set[TileKey]:
        """Keys of the tiles whose file exists and matches the header.

        A tile file that cannot be read or belongs to another fit counts as not
        done (logged as a warning) so that a resumed fit writes it again.
        """
        done = set()
        for key in self.keys():
            path = self.tile_path(key)
            if not path.is_file():
                continue
            try:
                data = _load_npz(path, ("fingerprint", "bounds"))
                ok = (str(data["fingerprint"]) == self._fingerprint
                      and data["bounds"].tolist() == list(self.bounds(key)))
            except _NPZ_ERRORS as exc:
                log.warning("%s: unreadable tile, it will be fitted again (%s)", path, exc)
                continue
            if ok:
                done.add(key)
            else:
                log.warning("%s: tile does not match %s, it will be fitted again", path, HEADER_NAME)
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
            path = self.tile_path(key)
            offsets = self._tile_arrays(key, ("offsets",))["offsets"]
            if offsets.shape != ((r1 - r0) * (c1 - c0) + 1,) or offsets.dtype != np.int64:
                raise FieldFormatError(f"{path}: offsets {offsets.shape} {offsets.dtype}, expected "
                                       f"({(r1 - r0) * (c1 - c0) + 1},) int64")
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

    def has_basis(self) -> bool:
        """True when ``basis.npz`` exists and belongs to this fit."""
        path = self.path / BASIS_NAME
        try:
            return path.is_file() and str(_load_npz(path, ("fingerprint",))["fingerprint"]) == \
                self._fingerprint
        except _NPZ_ERRORS:
            return False

    def read_basis(self) -> SmoothBasis:
        """The smooth model's shared part, checked against the header."""
        self._check_model("smooth")
        path = self.path / BASIS_NAME
        if not path.is_file():
            raise FieldFormatError(f"{path}: missing (fit not finished? resume it)")
        try:
            d = _load_npz(path)
            if str(d["fingerprint"]) != self._fingerprint:
                raise FieldFormatError(f"{path}: belongs to another fit (fingerprint differs from "
                                       f"{self.path / HEADER_NAME})")
            grid = CellGrid(map_height=self.meta.map_height, map_width=self.meta.map_width,
                            row_edges=d["row_edges"], col_edges=d["col_edges"])
            basis = SmoothBasis(grid=grid, basis=d["basis"], projector=d["projector"],
                                lam=float(d["lam"]), cv_curve=_cv_curve(str(d["cv_curve"])),
                                component_energy=d["component_energy"],
                                frame_weights=d["frame_weights"],
                                sharp_cut=float(d["sharp_cut"]) if "sharp_cut" in d else float("inf"))
        except (_NPZ_ERRORS + (json.JSONDecodeError, InputError, TypeError)) as exc:
            raise FieldFormatError(f"{path}: unreadable basis ({type(exc).__name__}: {exc})") from None
        if basis.basis.dtype != np.float32 or basis.basis.ndim != 2 or \
                basis.basis.shape[0] != grid.n_cells:
            raise FieldFormatError(f"{path}: basis {basis.basis.shape} {basis.basis.dtype}, expected "
                                   f"({grid.n_cells}, r) float32")
        return basis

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
        r0, r1, c0, c1 = self.bounds(key)
        n = (r1 - r0) * (c1 - c0)
        data = self._tile_arrays(key)
        missing = [k for k in ("fingerprint", "bounds", "coeffs", "scale", "error") if k not in data]
        if missing:
            raise FieldFormatError(f"{path}: tile lacks {missing}")
        if str(data["fingerprint"]) != self._fingerprint:
            raise FieldFormatError(f"{path}: tile belongs to another fit (fingerprint differs from "
                                   f"{self.path / HEADER_NAME})")
        coeffs, scale, error = data["coeffs"], data["scale"], data["error"]
        if (data["bounds"].tolist() != [r0, r1, c0, c1] or coeffs.dtype != np.float16
                or coeffs.ndim != 3 or coeffs.shape[:2] != (n, 3) or scale.shape != (n,)
                or scale.dtype != np.float32 or error.shape != (r1 - r0, c1 - c0)
                or error.dtype != np.float32):
            raise FieldFormatError(f"{path}: tile arrays do not match the header ({coeffs.shape} "
                                   f"{coeffs.dtype} coeffs, {scale.shape} scale, {error.shape} error "
                                   f"for a {r1 - r0}x{c1 - c0} tile)")
        if not (np.isfinite(coeffs).all() and np.isfinite(scale).all()):
            raise FieldFormatError(f"{path}: non-finite coefficients")
        return coeffs, scale, error, _tile_sharp(path, data, n)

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
                counts = np.diff(self._tile_arrays(key, ("offsets",))["offsets"])
            else:
                counts = self._tile_arrays(key, ("scale",))["scale"]
            if counts.shape != ((r1 - r0) * (c1 - c0),):
                raise FieldFormatError(f"{self.tile_path(key)}: {counts.shape[0]} pixels, expected "
                                       f"{(r1 - r0) * (c1 - c0)}")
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


def _tile_sharp(path: Path, data: dict[str, np.ndarray], n: int) -> SharpPixels:
    """The sharp pixels of a smooth tile's arrays (none in a version 2 tile), checked."""
    from stages.smooth.sharp import no_sharp_pixels

    if "sharp_pixels" not in data:
        return no_sharp_pixels(0)
    try:
        sharp = SharpPixels(data["sharp_pixels"], data["sharp_origin"], data["sharp_weights"],
                            data["sharp_gain"], int(data["sharp_window"]))
    except KeyError as exc:
        raise FieldFormatError(f"{path}: tile lacks {exc.args[0]}") from None
    k, w = sharp.count, sharp.window
    if (sharp.pixels.dtype != np.int64 or sharp.origin.shape != (k, 2) or sharp.origin.dtype != np.int32
            or sharp.weights.shape != (k, 3, w * w) or sharp.weights.dtype != np.float32
            or sharp.gain.shape != (k, 3) or sharp.gain.dtype != np.float32
            or (k and (sharp.pixels.min() < 0 or sharp.pixels.max() >= n))
            or not (np.isfinite(sharp.weights).all() and np.isfinite(sharp.gain).all())):
        raise FieldFormatError(f"{path}: sharp pixel arrays do not match ({k} pixels, window {w})")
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
