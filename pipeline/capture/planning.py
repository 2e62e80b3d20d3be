"""Bracket planning: which exposures one HDR capture takes (paper §6: four, exponentially increasing)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pipeline.capture.settings import CaptureSettings, ExposureSettings

__all__ = ["BracketPlan", "exposure_times", "plan_bracket"]


@dataclass(frozen=True)
class BracketPlan:
    """What a source is asked to capture for one bracket.

    Attributes
    ----------
    exposure_times_s : tuple of float, strictly increasing, seconds.
    iso : int, sensor sensitivity (100..1600).
    white_balance_k : int, fixed colour temperature in kelvin (auto white balance off).
    """

    exposure_times_s: tuple[float, ...]
    iso: int
    white_balance_k: int

    @property
    def exposure_times_us(self) -> tuple[int, ...]:
        """The exposures as whole microseconds, the unit OAK control messages take."""
        return tuple(max(1, round(t * 1e6)) for t in self.exposure_times_s)


def exposure_times(exposures: "ExposureSettings") -> tuple[float, ...]:
    """Exposure times in seconds: the explicit list, or ``base_s * ratio**i`` for i < ``count``."""
    if exposures.times_s is not None:
        return tuple(float(t) for t in exposures.times_s)
    return tuple(exposures.base_s * exposures.ratio ** i for i in range(exposures.count))


def plan_bracket(settings: "CaptureSettings") -> BracketPlan:
    """The bracket a camera takes at each capture time, from its validated settings."""
    return BracketPlan(exposure_times_s=exposure_times(settings.exposures), iso=settings.iso,
                       white_balance_k=settings.white_balance_k)
