"""The capture loop: brackets at the cadence inside the window, surviving device drops and bad brackets.

- The device is opened once at start; failing that is an error (wrong id, no camera).
- A bracket that fails is logged and skipped; a device error also closes the source,
  which is reopened with exponential backoff (``capture.reconnect``) before the next bracket.
- No single error stops the loop (only KeyboardInterrupt/SystemExit do).
- The device is released while the next slot is more than :data:`IDLE_CLOSE` away.
- One heartbeat line per bracket at INFO: ``heartbeat camera=... status=ok|failed ...``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

from pipeline.capture.planning import plan_bracket
from pipeline.capture.schedule import Site, in_window, next_capture_time
from pipeline.capture.settings import CaptureSettings
from pipeline.capture.sources import BracketSource, utc_now
from pipeline.capture.writer import clear_partials, write_bracket
from pipeline.errors import DeviceError
from stages.errors import RelumeError

__all__ = ["CaptureStats", "CaptureRunner"]

log = logging.getLogger(__name__)

IDLE_CLOSE = timedelta(minutes=10)
"""A wait longer than this releases the device; it is reopened before the next bracket."""


@dataclass
class CaptureStats:
    """Counts of one capture session."""

    ok: int = 0
    failed: int = 0
    reconnects: int = 0
    last_sidecar: Path | None = None


class CaptureRunner:
    """Takes brackets from a source into a camera's inbox folder.

    Parameters
    ----------
    settings : the camera's validated capture settings.
    camera : "sky" or "city" (file names and the sidecar's ``camera``).
    output : the camera's inbox folder.
    open_source : opens the device; called at start and to reconnect. Raises DeviceError.
    site : (latitude_deg, longitude_deg), needed for a sun-elevation window.
    zone : IANA time zone the frames' ``DateTime`` is written in (``cameras.<camera>.timezone``).
    clock, sleep : host UTC clock and ``time.sleep`` (injected by tests).
    """

    def __init__(self, settings: CaptureSettings, camera: str, output: Path,
                 open_source: Callable[[], BracketSource], *, site: Site | None = None, zone: str = "UTC",
                 clock: Callable[[], datetime] = utc_now,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.settings = settings
        self.camera = camera
        self.output = Path(output)
        self.site = site
        self.zone = zone
        self.stats = CaptureStats()
        self._open_source = open_source
        self._clock = clock
        self._sleep = sleep
        self._plan = plan_bracket(settings)
        self._source: BracketSource | None = None
        self._backoff = settings.reconnect.initial
        self._last_slot: datetime | None = None

    def start(self) -> None:
        """Open the device; a failure here propagates (DeviceError), it is not retried.

        Also removes temporaries an earlier, killed capture of this camera left behind.
        """
        self._source = self._open_source()
        clear_partials(self.output, self.camera)

    def close(self) -> None:
        """Release the device."""
        if self._source is not None:
            self._source.close()
            self._source = None

    def run(self, *, brackets: int | None = None) -> CaptureStats:
        """Capture at every cadence slot inside the window, ``brackets`` times or forever.

        Returns the session's counts. Raises DeviceError only if the device cannot be
        opened at start.
        """
        self.start()
        try:
            while brackets is None or self.stats.ok + self.stats.failed < brackets:
                after = self._clock()
                if self._last_slot is not None:  # a quick bracket must not take its own slot twice
                    after = max(after, self._last_slot + timedelta(microseconds=1))
                when = next_capture_time(after, self.settings.every, self.settings.window, self.site)
                if when is None:
                    log.warning("capture %s: no slot inside the window within the next days; checking "
                                "again in an hour", self.camera)
                    self._sleep(3600.0)
                    continue
                if when - self._clock() > IDLE_CLOSE:  # e.g. the night: no streaming for hours
                    self.close()
                self._wait_until(when)
                self._last_slot = when
                self.take_bracket()
        finally:
            self.close()
        return self.stats

    def once(self) -> bool:
        """``--once``: one bracket now if now is inside the window; True unless the bracket failed."""
        now = self._clock()
        if not in_window([now.timestamp()], self.settings.window, self.site)[0]:
            log.info("capture %s: %s is outside the capture window; nothing to do", self.camera,
                     now.isoformat(timespec="seconds"))
            return True
        self.start()
        try:
            return self.take_bracket()
        finally:
            self.close()

    def take_bracket(self) -> bool:
        """Take and write one bracket; log a heartbeat; never raises for a failed bracket."""
        started = self._clock()
        if self._source is None and not self._reconnect():
            self._heartbeat("failed", started, reason="device unavailable")
            return False
        try:
            frames = self._source.frames(self._plan)
            sidecar = write_bracket(self.output, self.camera, frames, file_format=self.settings.format,
                                    zone=self.zone)
        except DeviceError as exc:
            log.error("capture %s: device dropped: %s", self.camera, exc)
            self._drop_source()
            self._heartbeat("failed", started, reason=str(exc))
            return False
        except (RelumeError, OSError) as exc:
            log.error("capture %s: bracket skipped: %s", self.camera, exc)
            self._heartbeat("failed", started, reason=str(exc))
            return False
        except Exception as exc:  # never let one unexpected error end an unattended capture
            log.exception("capture %s: bracket skipped after an unexpected error", self.camera)
            self._drop_source()
            self._heartbeat("failed", started, reason=f"{type(exc).__name__}: {exc}")
            return False
        self.stats.ok += 1
        self.stats.last_sidecar = sidecar
        self._heartbeat("ok", started, sidecar=sidecar)
        return True

    def _drop_source(self) -> None:
        try:
            self.close()
        except Exception:  # a dead device may fail to close; it is reopened anyway
            log.exception("capture %s: closing the dropped device failed", self.camera)
            self._source = None

    def _reconnect(self) -> bool:
        """Reopen the device, retrying with backoff until the next slot is due."""
        deadline = self._clock() + self.settings.every
        while True:
            try:
                self._source = self._open_source()
            except DeviceError as exc:
                wait = self._backoff
                self._backoff = min(self._backoff * self.settings.reconnect.factor,
                                    self.settings.reconnect.max)
                if self._clock() + wait >= deadline:
                    log.warning("capture %s: reconnect failed (%s); skipping this bracket", self.camera, exc)
                    return False
                log.warning("capture %s: reconnect failed (%s); retrying in %.0f s", self.camera, exc,
                            wait.total_seconds())
                self._sleep(wait.total_seconds())
                continue
            self.stats.reconnects += 1
            self._backoff = self.settings.reconnect.initial
            log.info("capture %s: reconnected to %s", self.camera, self._source.device_id)
            return True

    def _wait_until(self, when: datetime) -> None:
        delay = (when - self._clock()).total_seconds()
        if delay > 0:
            self._sleep(delay)

    def _heartbeat(self, status: str, started: datetime, *, sidecar: Path | None = None,
                   reason: str | None = None) -> None:
        if status != "ok":
            self.stats.failed += 1
        took = (self._clock() - started) / timedelta(seconds=1)
        detail = f"bracket={sidecar}" if sidecar is not None else f"reason={reason!r}"
        log.info("heartbeat camera=%s status=%s at=%s took=%.1fs ok=%d failed=%d reconnects=%d %s",
                 self.camera, status, started.isoformat(timespec="seconds"), took, self.stats.ok,
                 self.stats.failed, self.stats.reconnects, detail)
