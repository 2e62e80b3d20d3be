"""The path-traced validation scene shipped in ``stages/data/validation`` (issue 10).

A small city block rendered by Mitsuba 3 (``tools/render_validation.py``) under
procedural skies of six training days and under held-out lights: skies of a
seventh day inside them, real HDR maps and white bars. The renderer knows nothing of relume's
transport representation, so fitting the training pairs and relighting the test
lights measures a model against physics rather than against its own assumptions.

Each test image was rendered as two independent halves; their difference is the
image's own noise, the floor under any relit error measured on it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import ImageFileError
from pipeline.imageio import read_channels, read_hdr_stack
from pipeline.shipped import shipped_path

#: Groups of the test lights, in the manifest's words.
TEST_GROUPS = ("heldout_sky", "hdri", "bar_v", "bar_h")
_HALF_CHANNELS = (("h0.R", "h0.G", "h0.B"), ("h1.R", "h1.G", "h1.B"))


@dataclass(frozen=True)
class ValidationScene:
    """Training pairs and test lights of the path-traced scene.

    Attributes
    ----------
    train_lights : (N, h, 2h, 3) float32 lat-long radiance (docs/CONVENTIONS.md convention).
    train_images : (N, H, W, 3) float32 linear radiance, mean of the two halves.
    groups : (N,) int64 index of each training frame's day (0 for the earliest
        day, one index per day): for cross-validation that leaves a day out.
    train_names : tuple of N str.
    test_lights : (M, h, 2h, 3) float32.
    test_images : (M, H, W, 3) float32, mean of the two halves.
    test_halves : (M, 2, H, W, 3) float32, the two independent halves.
    test_groups : tuple of M str, each one of :data:`TEST_GROUPS`.
    test_names : tuple of M str.
    test_sun_share : (M,) float64 share of each test light's energy in its sun
        (procedural skies: the disk; real maps: a 5-degree cone round the brightest
        pixel; bars: 0).
    noise : (M,) float64 relative RMS noise of each test image over ``mask``:
        ``||h0 - h1|| / (2 ||mean||)``, the noise of the mean image.
    mask : (H, W) bool, pixels worth fitting (no sample saw the sky directly).
    manifest : dict, the render's manifest (settings, per-light facts).
    """

    train_lights: np.ndarray
    train_images: np.ndarray
    groups: np.ndarray
    train_names: tuple[str, ...]
    test_lights: np.ndarray
    test_images: np.ndarray
    test_halves: np.ndarray
    test_groups: tuple[str, ...]
    test_names: tuple[str, ...]
    test_sun_share: np.ndarray
    noise: np.ndarray
    mask: np.ndarray
    manifest: dict


def load_validation_scene(folder: str | Path | None = None) -> ValidationScene:
    """Read the validation renders.

    Parameters
    ----------
    folder : path, optional
        A folder written by ``tools/render_validation.py``; default: the copy shipped
        in the package (``stages/data/validation``, :func:`pipeline.shipped.shipped_path`).

    Returns
    -------
    ValidationScene

    Raises
    ------
    ImageFileError
        If the manifest or an image is missing or unreadable, or an image's shape
        differs from the manifest's settings, naming the file.
    """
    return _load(shipped_path("validation") if folder is None else Path(folder))


def _load(folder: Path) -> ValidationScene:
    manifest = _read_manifest(folder / "manifest.json")
    settings = manifest["settings"]
    image_shape = (settings["height"], settings["width"], 3)
    map_shape = (settings["map_height"], 2 * settings["map_height"], 3)
    lights = manifest["lights"]
    train = [e for e in lights if e["group"] == "train"]
    test = [e for e in lights if e["group"] != "train"]
    unknown = sorted({e["group"] for e in test} - set(TEST_GROUPS))
    if unknown:
        raise ImageFileError(f"{folder / 'manifest.json'}: unknown light group(s) {unknown}; "
                             f"expected train or one of {TEST_GROUPS}")
    days = sorted({e["day"] for e in train})
    mask_pixels, _ = read_channels(folder / "mask.exr", ("mask",))
    _check_shape(folder / "mask.exr", mask_pixels.shape[:2], image_shape[:2])
    halves = np.stack([_read_halves(folder / "images" / f"{e['name']}.exr", image_shape)
                       for e in test]) if test else np.zeros((0, 2, *image_shape), np.float32)
    return ValidationScene(
        train_lights=_read_stack(folder / "lights", train, map_shape),
        train_images=_read_stack(folder / "images", train, image_shape),
        groups=np.array([days.index(e["day"]) for e in train], dtype=np.int64),
        train_names=tuple(e["name"] for e in train),
        test_lights=_read_stack(folder / "lights", test, map_shape),
        test_images=halves.mean(axis=1),
        test_halves=halves,
        test_groups=tuple(e["group"] for e in test),
        test_names=tuple(e["name"] for e in test),
        test_sun_share=np.array([e["sun_share"] for e in test], dtype=np.float64),
        noise=np.array([e["noise"] for e in test], dtype=np.float64),
        mask=mask_pixels[..., 0] > 0.5,
        manifest=manifest,
    )


def _read_manifest(path: Path) -> dict:
    if not path.is_file():
        raise ImageFileError(f"{path}: no validation manifest (render it with "
                             f"tools/render_validation.py)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ImageFileError(f"{path}: not valid JSON ({exc})") from exc
    missing = [k for k in ("settings", "lights") if k not in manifest]
    if missing:
        raise ImageFileError(f"{path}: manifest lacks key(s) {missing}")
    return manifest


def _check_shape(path: Path, got: tuple[int, ...], expected: tuple[int, ...]) -> None:
    if tuple(got) != tuple(expected):
        raise ImageFileError(f"{path}: expected shape {expected} from the manifest, got {got}")


def _read_stack(folder: Path, entries: list[dict], shape: tuple[int, int, int]) -> np.ndarray:
    """(n, *shape) float32 of the RGB images ``folder/<name>.exr``."""
    return read_hdr_stack([folder / f"{e['name']}.exr" for e in entries], f"validation {folder.name}",
                          shape=shape)


def _read_halves(path: Path, shape: tuple[int, int, int]) -> np.ndarray:
    """(2, *shape) float32: the two independently rendered halves of a test image."""
    halves = []
    for names in _HALF_CHANNELS:
        pixels, _ = read_channels(path, names)
        _check_shape(path, pixels.shape, shape)
        halves.append(pixels)
    return np.stack(halves)
