"""Export of relit sequences: EXR frames, tone-mapped MP4 and a contact sheet, streamed batch by batch.

Every file is written atomically (temporary name in the destination folder, then a
rename), so nothing half-written is ever left under a final name. Video is
:mod:`pipeline.video`, EXR frames :func:`pipeline.imageio.write_exr_sequence`, the
contact sheet :mod:`pipeline.figures`, tone mapping :mod:`stages.tonemap`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.figures import write_contact_sheet
from pipeline.imageio import write_exr_sequence
from pipeline.video import check_codec, write_mp4
from stages.errors import InputError, check_array
from stages.tonemap import check_operator, exposure_from_statistics, tonemap


def contact_indices(n_frames: int, max_panels: int = 16) -> list[int]:
    """Evenly spaced frame numbers (first and last included) for a contact sheet."""
    if n_frames <= max_panels:
        return list(range(n_frames))
    return sorted({round(i * (n_frames - 1) / (max_panels - 1)) for i in range(max_panels)})

def export_sequence(frames: np.ndarray | Callable[[np.ndarray], np.ndarray], out_dir: str | os.PathLike,
                    *, name: str, n_frames: int | None = None, batch_size: int = 16,
                    fps: float = 24.0, crf: int = 18, size: tuple[int, int] | None = None,
                    operator: str = "filmic", exposure: float | None = None,
                    exr: bool = True, mp4: bool = True, contact: bool = True,
                    codec: str = "libx264", exr_pixel_type: str = "float",
                    labels: Sequence[str] | None = None) -> dict[str, Any]:
    """Export a relit sequence: EXR frames, tone-mapped MP4 and a contact sheet.

    Frames are produced batch by batch and streamed to the files, so a long sequence
    never has to be in memory.

    Parameters
    ----------
    frames : (F, H, W, 3) linear radiance, or a callable ``render(indices) -> (B, H, W, 3)``
        giving the frames of an index array (e.g. ``stages.relight.render_batch`` of
        ``stages.lights.sliding_bars(..., frames=indices)``), with ``n_frames``.
    out_dir : folder; writes ``<name>.mp4``, ``<name>_contact.png`` and
        ``<name>_exr/<name>_0000.exr ...``.
    n_frames : number of frames when ``frames`` is a callable.
    batch_size : frames asked of ``render`` at once.
    fps, crf, size, codec : video settings (:func:`write_mp4`).
    operator : tone-mapping operator name (:data:`stages.tonemap.OPERATORS`).
    exposure : radiance scale; default one exposure for the whole sequence from the
        statistics of the contact sheet's frames (up to 16, evenly spaced).
    labels : one caption per frame for the contact sheet (e.g. capture times); default
        ``frame <i>``.

    Returns
    -------
    dict with ``exposure`` (float), ``frames`` (count) and the paths written: ``mp4``,
    ``contact``, ``exr`` (list), for the outputs asked for.
    """
    if callable(frames):
        render = frames
        if n_frames is None or n_frames < 1:
            raise InputError(f"n_frames: expected >= 1 frames for a render callable, got {n_frames!r}")
    else:
        arr = check_array("frames", frames, ndim=4, last=3)
        n_frames = len(arr)

        def render(idx):
            return arr[idx]
    if labels is not None and len(labels) != n_frames:
        raise InputError(f"labels: {len(labels)} captions for {n_frames} frames")
    if batch_size < 1:
        raise InputError(f"batch_size: expected >= 1, got {batch_size}")
    check_operator(operator)
    out = Path(out_dir)
    if mp4:
        check_codec(codec, out / f"{name}.mp4")

    def rendered(idx):
        batch = check_array(f"{name} frames {idx[0]}..{idx[-1]}", render(idx), ndim=4, last=3,
                            finite=True)
        if len(batch) != len(idx):
            raise InputError(f"{name}: render returned {len(batch)} frames for {len(idx)} indices")
        return batch

    sample_idx = np.asarray(contact_indices(n_frames))
    sample = rendered(sample_idx) if (exposure is None or contact) else None
    if exposure is None:
        exposure = exposure_from_statistics(sample)
    result: dict[str, Any] = {"exposure": float(exposure), "frames": int(n_frames)}
    exr_paths: list[Path] = []

    def display():
        for s in range(0, n_frames, batch_size):
            idx = np.arange(s, min(n_frames, s + batch_size))
            batch = rendered(idx)
            if exr:
                exr_paths.extend(write_exr_sequence(out / f"{name}_exr", batch, stem=name, start=s,
                                                    pixel_type=exr_pixel_type))
            for f in batch:
                yield tonemap(f, operator, exposure=exposure) if mp4 else None

    if mp4:
        result["mp4"] = write_mp4(out / f"{name}.mp4", display(), fps=fps, crf=crf, size=size,
                                  codec=codec)
    elif exr:
        for _ in display():
            pass
    if exr:
        result["exr"] = exr_paths
    if contact:
        result["contact"] = write_contact_sheet(
            out / f"{name}_contact.png", [tonemap(f, operator, exposure=exposure) for f in sample],
            labels=[f"frame {i}" if labels is None else labels[i] for i in sample_idx], title=name)
    return result
