"""The image pass's Gram, kept beside the training stack for the next fit (issue 17).

A capture campaign keeps adding frames, and the smooth model's image pass (a per-channel
Gram of the training frames over the fitted pixels) costs N^2 per pixel: at 2,000 frames
it is most of a fit. So each fit keeps the Gram it computed in the stack's folder
(``NAME.stack/image_gram.npz``) with the frames it covers (their key and source digest),
the pixel mask and the pixels' weights it was summed with (1 on every fitted pixel, or a
weighted sample of them: :mod:`stages.smooth.gramsample`), and the next fit on the same
stack computes only

- the rows of the frames the kept Gram does not cover (new or rewritten frames, frames that
  were held out before), against every training frame, and
- for the pixels whose weight changed (a changed mask), their Gram over the kept frames
  times the change of weight,

and takes the rest from the kept Gram. A sampled Gram's sample stands while the mask does:
drawn again from each fit's energies it would change every weight and keep nothing. The file is the fit's own cache: it is written
atomically, every array is checked when read, and one that cannot be read or does not
match the stack is ignored with a warning (the Gram is then computed whole).
"""

from __future__ import annotations

import logging
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_path

log = logging.getLogger(__name__)

#: The cache's file in the training stack's folder.
GRAM_FILE = "image_gram.npz"


@dataclass(frozen=True)
class KeptGram:
    """A Gram an earlier image pass left.

    Attributes
    ----------
    frames : (n,) the frames it covers, ``"key:digest"``, in its row order.
    mask : (H, W) bool, the fitted pixels.
    weights : (H, W) float32, each pixel's weight in it.
    gram : (3, n, n) float64.
    """

    frames: tuple[str, ...]
    mask: np.ndarray
    weights: np.ndarray
    gram: np.ndarray


@dataclass(frozen=True)
class GramPlan:
    """How a fit's Gram is made from a kept one.

    Attributes
    ----------
    kept : (k,) int, positions among the fit's frames of the frames the kept Gram covers.
    kept_rows : (k,) int, their rows in the kept Gram.
    new : (m,) int, positions of the frames whose rows are computed.
    weights : (H, W) float32, the pixels' weights in the fit's Gram.
    change : (H, W) float32, ``weights`` less the kept Gram's (the kept rows' correction),
        or None when nothing is kept.
    """

    kept: np.ndarray
    kept_rows: np.ndarray
    new: np.ndarray
    weights: np.ndarray
    change: np.ndarray | None


def frame_ids(keys: list[str], digests: list[str], positions: np.ndarray) -> list[str]:
    """``"key:digest"`` of the stack's slots at ``positions`` (a rewritten frame is new)."""
    return [f"{keys[i]}:{digests[i]}" for i in positions]


def load_gram(stack_dir: Path, shape: tuple[int, int]) -> KeptGram | None:
    """The Gram kept in ``stack_dir``, or None when there is none or it is unusable (the
    reason logged as a warning)."""
    path = Path(stack_dir) / GRAM_FILE
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as handle, np.load(handle, allow_pickle=False) as data:
            frames, mask, weights, gram = data["frames"], data["mask"], data["weights"], data["gram"]
        problem = None
        if frames.ndim != 1 or frames.dtype.kind != "U":
            problem = f"frames {frames.shape} {frames.dtype}, expected (n,) text"
        elif mask.shape != shape or mask.dtype != bool:
            problem = f"mask {mask.shape} {mask.dtype}, expected {shape} bool"
        elif weights.shape != shape or weights.dtype != np.float32 or not np.isfinite(weights).all():
            problem = f"weights {weights.shape} {weights.dtype}, expected {shape} finite float32"
        elif gram.shape != (3, len(frames), len(frames)) or gram.dtype != np.float64:
            problem = f"gram {gram.shape} {gram.dtype}, expected (3, {len(frames)}, {len(frames)}) float64"
        elif not np.isfinite(gram).all():
            problem = "gram holds NaN or inf"
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        problem = f"unreadable ({type(exc).__name__}: {exc})"
    if problem is not None:
        log.warning("%s: %s; the image Gram is computed whole", path, problem)
        return None
    return KeptGram(tuple(str(f) for f in frames), mask, weights, gram)


def save_gram(stack_dir: Path, frames: list[str], mask: np.ndarray, weights: np.ndarray,
              gram: np.ndarray) -> Path:
    """Keep a fit's Gram for the next fit (atomically; streamed to the file, not through
    memory)."""
    path = Path(stack_dir) / GRAM_FILE
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as out:
            np.savez(out, frames=np.asarray(frames, dtype=str), mask=np.asarray(mask, bool),
                     weights=np.asarray(weights, np.float32), gram=np.asarray(gram, np.float64))
    return path


def plan_gram(kept: KeptGram | None, frames: list[str], mask: np.ndarray,
              weights: np.ndarray) -> GramPlan:
    """Which of ``frames`` (the fit's, in order) take their rows from ``kept``, with what
    weights: ``weights`` (the model's for this fit's ``mask``), or the kept Gram's sample
    when both are samples of the same mask. Nothing is kept when correcting the kept rows
    for the changed weights would cost more than computing them (k^2 x changed pixels
    against N^2 x summed pixels)."""
    mask = np.asarray(mask, bool)
    if kept is not None and np.array_equal(kept.mask, mask) and _sampled(kept.mask, kept.weights) \
            and _sampled(mask, weights):
        weights = kept.weights
    rows = {} if kept is None else {f: i for i, f in enumerate(kept.frames)}
    kept_pos = np.array([i for i, f in enumerate(frames) if f in rows], dtype=np.int64)
    change = None if kept is None or not len(kept_pos) else weights - kept.weights
    if change is not None and \
            len(kept_pos) ** 2 * np.count_nonzero(change) >= len(frames) ** 2 * np.count_nonzero(weights):
        kept_pos, change = kept_pos[:0], None
    new = np.setdiff1d(np.arange(len(frames)), kept_pos).astype(np.int64)
    kept_rows = np.array([rows[frames[i]] for i in kept_pos], dtype=np.int64)
    return GramPlan(kept_pos, kept_rows, new, weights, change)


def _sampled(mask: np.ndarray, weights: np.ndarray) -> bool:
    """True when ``weights`` is a sample of the mask's pixels, not 1 on every one."""
    return not np.array_equal(weights, mask.astype(np.float32))


def assemble_gram(kept: KeptGram | None, plan: GramPlan, n: int, new_rows: np.ndarray | None,
                  correction: np.ndarray | None) -> np.ndarray:
    """The fit's (3, n, n) Gram from the kept rows (``correction``, (3, k, k), added to them
    for the pixels whose weight changed) and the computed (3, m, n) ``new_rows``."""
    if not len(plan.kept) and np.array_equal(plan.new, np.arange(n)):
        return new_rows                     # computed whole: no second copy of it
    gram = np.zeros((3, n, n))
    if len(plan.kept):
        block = kept.gram[:, plan.kept_rows[:, None], plan.kept_rows[None, :]]
        if correction is not None:
            block = block + correction
        gram[:, plan.kept[:, None], plan.kept[None, :]] = block
    if len(plan.new):
        gram[:, plan.new, :] = new_rows
        gram[:, :, plan.new] = new_rows.transpose(0, 2, 1)
    return gram
