"""How a relit sequence becomes a video: frame rate, H.264 quality and tone mapping."""

from __future__ import annotations

from dataclasses import dataclass

from stages.errors import InputError
from stages.tonemap import OPERATORS


@dataclass(frozen=True)
class VideoParams:
    """Settings of the export stage (the ``export`` config section, ``relume export``).

    Attributes
    ----------
    fps : float
        Frame rate of the MP4, frames per second, in (0, 120].
    crf : int
        H.264 constant rate factor, 0 (lossless) .. 51; lower = better.
    operator : str
        Tone-map operator, a name in :data:`stages.tonemap.OPERATORS`.
    exposure : float or None
        Fixed exposure scale (> 0); None: from the whole sequence's statistics.
    """

    fps: float = 12.0
    crf: int = 20
    operator: str = "filmic"
    exposure: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.fps <= 120.0:
            raise InputError(f"fps: expected 0 < fps <= 120, got {self.fps!r}")
        if isinstance(self.crf, bool) or int(self.crf) != self.crf or not 0 <= self.crf <= 51:
            raise InputError(f"crf: expected an integer 0..51, got {self.crf!r}")
        if self.operator not in OPERATORS:
            raise InputError(f"operator: unknown tone-map operator {self.operator!r}; expected one "
                             f"of {sorted(OPERATORS)}")
        if self.exposure is not None and not self.exposure > 0:
            raise InputError(f"exposure: expected > 0 or None, got {self.exposure!r}")
