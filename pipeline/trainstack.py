"""The training stack on disk, chunked for the fit (issue 17).

A fit reads its training frames many times (the smooth model's image Grams and pixel
sample, then every tile's coefficients; the paper's kernels once per tile), and a real
camera's frames do not fit in memory: a 4K city at 200 frames is 20 GB of float32. So
when a fit starts, every usable pair's city frame and sky map is written once into a
Zarr store laid out for the fit, and every pass of the fit reads chunks of it::

    NAME.stack/
      manifest.json        format, sizes, chunk edge, and one entry per frame slot:
                           the pair's key and the digest of its source files
      city/                (N, H, W, 3) float32, chunks of (F, C, C, 3): F frames (at most
                           16, fewer for big frames) x one block of C x C pixels (C a
                           multiple of the fit's tile)
      clipped/             (N, H, W) uint8, 1 where a city pixel is clipped, chunks (F, C, C)
      sky/                 (N, h, 2h, 3) float32, one chunk per frame: the filled sky map

Frames are written F at a time (a buffer of whole frames), so appending frames (a
capture campaign that keeps going) only writes the new chunks of frames; a slot enters
the manifest only after all its chunks are written, so a killed write is redone by the
next sync. Every chunk carries a CRC-32C checksum and missing chunks read as NaN
(never as zeros), so a corrupt, truncated or deleted chunk is refused by name
(:class:`StackError`) instead of entering a fit.

Readers (:meth:`TrainingStack.read_city`, :meth:`TrainingStack.iter_sky`) take frame
positions, so a fit may use any subset of the slots (its training pairs) and Dask
workers open the store themselves and read their own chunks.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_write_text
from pipeline.errors import RelumeError, StackError

log = logging.getLogger(__name__)

FORMAT_NAME = "relume-training-stack"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
#: Pixels per chunk edge (rounded up to a multiple of the fit's tile).
CHUNK_EDGE = 128
#: Frames per chunk at most, and the bytes of whole frames a sync buffers at most.
MAX_FRAMES_PER_CHUNK = 16
WRITE_BUFFER_BYTES = 192 * 2 ** 20
#: The digest of a slot being rewritten (matches no source, so a killed rewrite is redone).
_UNWRITTEN = "unwritten"
#: A manifest larger than this is not a manifest (bounded read).
_MAX_MANIFEST_BYTES = 64 * 2 ** 20


@dataclass(frozen=True)
class StackSource:
    """One training pair as the sync sees it.

    Attributes
    ----------
    key : str, the pair's identity (e.g. ``"sky-key|city-key"`` or a file stem).
    digest : str, digest of its source files; a slot whose digest differs is rewritten.
    """

    key: str
    digest: str


#: Reads one pair's frames: ``(sky (h, 2h, 3) float32, city (H, W, 3) float32,
#: clipped (H, W) bool)``; raises a RelumeError naming the file when one is unusable.
PairReader = Callable[[StackSource], tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class SyncReport:
    """What :meth:`TrainingStack.sync` did: slots reused as they were, written anew."""

    reused: int
    written: int


def frames_per_chunk(height: int, width: int) -> int:
    """Frames per chunk: as many as :data:`MAX_FRAMES_PER_CHUNK`, while that many whole
    frames (the write buffer) stay under :data:`WRITE_BUFFER_BYTES`. A chunk's cost is
    mostly per chunk: 16 frames of 128 x 128 pixels read 6x faster than one."""
    return int(max(1, min(MAX_FRAMES_PER_CHUNK, WRITE_BUFFER_BYTES // (12 * height * width))))


def chunk_edge(tile: int) -> int:
    """The stack's chunk edge for a fit tile of ``tile`` pixels: a multiple of it, about
    :data:`CHUNK_EDGE`."""
    return max(1, round(CHUNK_EDGE / tile)) * tile


class TrainingStack:
    """A training stack on disk (see the module docstring). Open with :meth:`open` or
    :meth:`create`; the frame positions used by readers index :attr:`keys`."""

    def __init__(self, path: Path, manifest: dict) -> None:
        import zarr

        self.path = path
        self._manifest = manifest
        self._group = zarr.open_group(str(path), mode="r+")
        self._city = self._group["city"]
        self._clipped = self._group["clipped"]
        self._sky = self._group["sky"]

    # --- creation and opening ---

    @classmethod
    def create(cls, path: str | os.PathLike, height: int, width: int, map_height: int,
               chunk: int) -> "TrainingStack":
        """An empty stack for city frames of ``height x width`` and sky maps of
        ``map_height x 2 map_height``, in chunks of ``chunk`` pixels."""
        import zarr
        from zarr.codecs import BloscCodec, Crc32cCodec

        path = Path(path)
        if path.exists():
            raise StackError(f"{path}: already exists")
        path.parent.mkdir(parents=True, exist_ok=True)
        group = zarr.open_group(str(path), mode="w")
        codecs = dict(compressors=[BloscCodec(cname="lz4", clevel=1, shuffle="shuffle"),
                                   Crc32cCodec()],
                      config={"write_empty_chunks": True})
        group_of = frames_per_chunk(height, width)
        group.create_array("city", shape=(0, height, width, 3), chunks=(group_of, chunk, chunk, 3),
                           dtype="float32", fill_value=np.nan, **codecs)
        group.create_array("clipped", shape=(0, height, width), chunks=(group_of, chunk, chunk),
                           dtype="uint8", fill_value=255, **codecs)
        group.create_array("sky", shape=(0, map_height, 2 * map_height, 3),
                           chunks=(1, map_height, 2 * map_height, 3), dtype="float32",
                           fill_value=np.nan, **codecs)
        manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "height": int(height),
                    "width": int(width), "map_height": int(map_height), "chunk": int(chunk),
                    "frames_per_chunk": group_of, "frames": []}
        atomic_write_text(path / MANIFEST_NAME, json.dumps(manifest))
        return cls(path, manifest)

    @classmethod
    def open(cls, path: str | os.PathLike) -> "TrainingStack":
        """Open an existing stack, checking its manifest."""
        path = Path(path)
        manifest_path = path / MANIFEST_NAME
        if not manifest_path.is_file():
            raise StackError(f"{path}: not a training stack (no {MANIFEST_NAME})")
        if manifest_path.stat().st_size > _MAX_MANIFEST_BYTES:
            raise StackError(f"{manifest_path}: larger than {_MAX_MANIFEST_BYTES} bytes")
        try:
            manifest = json.loads(manifest_path.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise StackError(f"{manifest_path}: not valid JSON ({exc})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
            raise StackError(f"{manifest_path}: not a {FORMAT_NAME} manifest")
        if manifest.get("version") != FORMAT_VERSION:
            raise StackError(f"{manifest_path}: version {manifest.get('version')!r}, this relume "
                             f"reads version {FORMAT_VERSION}")
        try:
            stack = cls(path, manifest)
        except (KeyError, FileNotFoundError, ValueError) as exc:
            raise StackError(f"{path}: its Zarr arrays are missing or unreadable ({exc})") from None
        if stack._city.shape[0] < len(stack.keys):
            raise StackError(f"{path}: the manifest lists {len(stack.keys)} frames, the city array "
                             f"holds {stack._city.shape[0]}")
        return stack

    @classmethod
    def open_for(cls, path: str | os.PathLike, height: int, width: int, map_height: int,
                 chunk: int) -> "TrainingStack":
        """The stack at ``path`` when it holds frames of these sizes; a new one otherwise
        (a stack of other sizes is replaced, with a message)."""
        path = Path(path)
        if path.exists():
            try:
                stack = cls.open(path)
            except StackError as exc:
                log.warning("training stack %s: %s; writing it anew", path, exc)
            else:
                if stack.shape == (height, width, map_height, chunk):
                    return stack
                log.info("training stack %s: holds frames of another size; writing it anew", path)
            _remove_tree(path)
        return cls.create(path, height, width, map_height, chunk)

    # --- what it holds ---

    @property
    def keys(self) -> list[str]:
        """Key of every frame slot, in slot order."""
        return [f["key"] for f in self._manifest["frames"]]

    @property
    def digests(self) -> list[str]:
        """Source digest of every frame slot, in slot order."""
        return [f["digest"] for f in self._manifest["frames"]]

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(height, width, map_height, chunk)``."""
        m = self._manifest
        return int(m["height"]), int(m["width"]), int(m["map_height"]), int(m["chunk"])

    def positions(self, keys: Sequence[str]) -> np.ndarray:
        """(n,) int64 slot of each key (a key not in the stack is an error)."""
        slots = {k: i for i, k in enumerate(self.keys)}
        missing = [k for k in keys if k not in slots]
        if missing:
            raise StackError(f"{self.path}: no frame for {missing[:3]} ({len(missing)} missing)")
        return np.array([slots[k] for k in keys], dtype=np.int64)

    # --- writing ---

    def sync(self, sources: Sequence[StackSource], read: PairReader, *,
             progress: Callable[[int, int], None] | None = None,
             failed: list[tuple[StackSource, RelumeError]] | None = None) -> SyncReport:
        """Make the stack hold every source's frames: reuse slots whose digest matches,
        rewrite those whose digest changed, append the new ones (one frame in memory at a
        time).

        Parameters
        ----------
        sources : the pairs, in any order.
        read : reads one pair's frames (:data:`PairReader`).
        progress : called with ``(done, total)`` after each frame tried.
        failed : when given, a source whose read raises a RelumeError is appended here
            with the error and left out; otherwise the error propagates.
        """
        frames = self._manifest["frames"]
        slot_of = {f["key"]: i for i, f in enumerate(frames)}
        todo = [s for s in sources if s.key not in slot_of or frames[slot_of[s.key]]["digest"] != s.digest]
        appends = _AppendBuffer(self, int(self._manifest.get("frames_per_chunk", 1)))
        for done, source in enumerate(todo, 1):
            try:
                sky, city, clipped = read(source)
                self._check_sizes(source, sky, city, clipped)
            except RelumeError as exc:
                if failed is None:
                    raise
                failed.append((source, exc))
                if progress is not None:
                    progress(done, len(todo))
                continue
            entry = {"key": source.key, "digest": source.digest}
            slot = slot_of.get(source.key)
            if slot is None:  # appended a chunk of frames at a time, then listed
                slot_of[source.key] = len(frames) + len(appends)
                appends.add(entry, sky, city, clipped)
            else:  # rewritten: a save before its chunks are all written marks it for the next sync
                frames[slot] = {"key": source.key, "digest": _UNWRITTEN}
                self._save()
                self._write(slot, sky[None], city[None], clipped[None])
                frames[slot] = entry
                self._save()
            if progress is not None:
                progress(done, len(todo))
        appends.flush()
        self._save()
        return SyncReport(reused=len(sources) - len(todo), written=len(todo) - len(failed or ()))

    def _write(self, slot: int, sky: np.ndarray, city: np.ndarray, clipped: np.ndarray) -> None:
        """Write frames ``slot .. slot + len(city)`` (growing the arrays as needed)."""
        end = slot + len(city)
        self._grow(end)
        self._city[slot:end] = city
        self._clipped[slot:end] = clipped.astype(np.uint8)
        self._sky[slot:end] = sky

    def _grow(self, n: int) -> None:
        if self._city.shape[0] < n:
            h, w, mh, _ = self.shape
            self._city.resize((n, h, w, 3))
            self._clipped.resize((n, h, w))
            self._sky.resize((n, mh, 2 * mh, 3))

    def _check_sizes(self, source: StackSource, sky, city, clipped) -> None:
        h, w, mh, _ = self.shape
        if city.shape != (h, w, 3) or clipped.shape != (h, w):
            raise StackError(f"pair {source.key}: city frame {city.shape[1]}x{city.shape[0]}, "
                             f"the stack holds {w}x{h}")
        if sky.shape != (mh, 2 * mh, 3):
            raise StackError(f"pair {source.key}: sky map {sky.shape[1]}x{sky.shape[0]}, the stack "
                             f"holds {2 * mh}x{mh}")

    def _save(self) -> None:
        atomic_write_text(self.path / MANIFEST_NAME, json.dumps(self._manifest))

    # --- reading ---

    def read_city(self, frames: np.ndarray, rows: tuple[int, int], cols: tuple[int, int], *,
                  clipped: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """City radiance and clipped pixels of a window under the given frames.

        Parameters
        ----------
        frames : (n,) int slot positions.
        rows, cols : half-open pixel ranges of the window.
        clipped : also read the clipped pixels (else None is returned for them).

        Returns
        -------
        (n, h, w, 3) float32 linear radiance and (n, h, w) bool clipped (or None).
        """
        sel = (np.asarray(frames, np.int64), slice(*rows), slice(*cols))
        city = self._read(self._city, "city", sel)
        # a missing chunk reads as NaN throughout: one value per chunk tells
        edge = self.shape[3]
        r_at = np.arange(0, rows[1] - rows[0], edge) if rows[0] % edge == 0 else \
            np.concatenate([[0], np.arange(edge - rows[0] % edge, rows[1] - rows[0], edge)])
        c_at = np.arange(0, cols[1] - cols[0], edge) if cols[0] % edge == 0 else \
            np.concatenate([[0], np.arange(edge - cols[0] % edge, cols[1] - cols[0], edge)])
        probe = city[:, r_at][:, :, c_at, 0]
        if np.isnan(probe).any():
            raise self._missing_chunk("city", int(sel[0][np.isnan(probe).any(axis=(1, 2)).argmax()]),
                                      rows, cols)
        if not clipped:
            return city, None
        mask = self._read(self._clipped, "clipped", sel)
        if (mask[:, r_at][:, :, c_at] > 1).any():
            raise self._missing_chunk("clipped", int(sel[0][(mask > 1).any(axis=(1, 2)).argmax()]),
                                      rows, cols)
        return city, mask.astype(bool)

    def iter_city_groups(self, frames: np.ndarray, rows: tuple[int, int], cols: tuple[int, int], *,
                         clipped: bool = True
                         ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        """A window under the given frames, one chunk of the stack's frames at a time, so a
        pass can read a whole chunk column once with a few frames in memory.

        Yields
        ------
        where : (k,) int64 positions in ``frames`` of the frames read (those of one chunk).
        city, clipped : as :meth:`read_city` for ``frames[where]``.
        """
        frames = np.asarray(frames, np.int64)
        for where in _by_chunk(frames, self._city.chunks[0]):
            city, mask = self.read_city(frames[where], rows, cols, clipped=clipped)
            yield where, city, mask

    def iter_city(self, frames: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Each frame's whole city image and clipped mask, one at a time (as :meth:`read_city`)."""
        h, w = self.shape[:2]
        for f in np.asarray(frames, np.int64):
            city, clipped = self.read_city(np.array([f]), (0, h), (0, w))
            yield city[0], clipped[0]

    def iter_sky(self, frames: np.ndarray) -> Iterator[np.ndarray]:
        """Each frame's (h, 2h, 3) float32 sky map, one at a time."""
        for f in np.asarray(frames, np.int64):
            sky = self._read(self._sky, "sky", (int(f),))
            if not np.isfinite(sky).all():
                raise self._missing_chunk("sky", int(f), None, None)
            yield sky

    def _read(self, array, name: str, selection) -> np.ndarray:
        try:
            if isinstance(selection[0], np.ndarray):
                return _read_frames(array, selection)
            return array[selection]
        except Exception as exc:  # zarr raises its codecs' errors as they are (checksum, decode)
            raise StackError(f"{self.path}: a chunk of {name!r} is corrupt or truncated "
                             f"({type(exc).__name__}: {exc}); "
                             f"{_corrupt_chunks(array, name, selection)}; delete the stack to have "
                             "it written again") from None

    def _missing_chunk(self, name: str, frame: int, rows, cols) -> StackError:
        key = self.keys[frame] if frame < len(self.keys) else "?"
        where = "" if rows is None else f" at rows {rows[0]}-{rows[1]}, columns {cols[0]}-{cols[1]}"
        return StackError(f"{self.path}: frame {frame} ({key}) of {name!r}{where} has a missing "
                          "chunk; delete the stack to have it written again")


def _read_frames(array, selection) -> np.ndarray:
    """``array`` at a selection whose first axis is an array of frames: one slice per chunk of
    frames, the wanted frames taken from it (zarr's orthogonal indexing by an index array
    reads 2-3x slower than slices of the same chunks)."""
    frames = np.asarray(selection[0], np.int64)
    rest = tuple(selection[1:])
    out = np.empty((len(frames),) + array[(slice(0, 0),) + rest].shape[1:], array.dtype)
    for where in _by_chunk(frames, array.chunks[0]):
        lo, hi = int(frames[where].min()), int(frames[where].max()) + 1
        out[where] = array[(slice(lo, hi),) + rest][frames[where] - lo]
    return out


def _by_chunk(frames: np.ndarray, edge: int) -> Iterator[np.ndarray]:
    """Positions in ``frames`` (int slots) of the frames of each chunk of ``edge`` frames,
    chunk by chunk in slot order."""
    chunk = frames // edge
    for c in np.unique(chunk):
        yield np.flatnonzero(chunk == c)


def _corrupt_chunks(array, name: str, selection) -> str:
    """Which chunks of the selection fail to decode (the slow search, only after a failure)."""
    import itertools

    ranges = []
    for axis, (sel, size, edge) in enumerate(zip(selection, array.shape, array.chunks)):
        if isinstance(sel, np.ndarray):
            ranges.append(sorted({int(i) // edge for i in sel}))
        else:
            start, stop, _ = (sel if isinstance(sel, slice) else slice(sel, sel + 1)).indices(size)
            ranges.append(range(start // edge, max(start, stop - 1) // edge + 1))
    ranges += [range(-(-n // c)) for n, c in zip(array.shape[len(ranges):], array.chunks[len(ranges):])]
    bad = []
    for coords in itertools.product(*ranges):
        index = tuple(slice(c * e, (c + 1) * e) for c, e in zip(coords, array.chunks))
        try:
            array[index]
        except Exception:
            bad.append(f"{name}/c/" + "/".join(map(str, coords)))
            if len(bad) >= 5:
                break
    return "bad chunk(s): " + (", ".join(bad) if bad else "none found on a second read")


def _remove_tree(path: Path) -> None:
    import shutil

    shutil.rmtree(path)


class _AppendBuffer:
    """New frames held until a chunk's worth of frames is there, then written together and
    listed in the manifest (a chunk of frames is one write, not one per frame)."""

    def __init__(self, stack: TrainingStack, size: int) -> None:
        self.stack, self.size = stack, size
        self.entries: list[dict] = []
        self.skies: list[np.ndarray] = []
        self.cities: list[np.ndarray] = []
        self.clipped: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.entries)

    def add(self, entry: dict, sky: np.ndarray, city: np.ndarray, clipped: np.ndarray) -> None:
        self.entries.append(entry)
        self.skies.append(sky)
        self.cities.append(city)
        self.clipped.append(clipped)
        frames = self.stack._manifest["frames"]
        if (len(frames) + len(self.entries)) % self.size == 0:  # a chunk boundary: no partial chunk
            self.flush()

    def flush(self) -> None:
        if not self.entries:
            return
        frames = self.stack._manifest["frames"]
        self.stack._write(len(frames), np.stack(self.skies), np.stack(self.cities),
                          np.stack(self.clipped))
        frames.extend(self.entries)
        self.stack._save()
        self.entries, self.skies, self.cities, self.clipped = [], [], [], []
