"""Luxonis OAK cameras through depthai v3: device discovery and the bracket source.

Brackets are taken with manual exposure and ISO set per frame through control
messages, auto white balance off (fixed colour temperature). With
``pixels: raw`` the sensor's RAW10 Bayer frames are unpacked and demosaiced on the
host (linear, no white balance or tone curve applied); with ``pixels: isp`` the
device's 8-bit RGB is used (ISP tone curve applied; the HDR merge then needs the
camera's response curve). A frame is accepted for a planned exposure only when the
frame's own reported exposure time and ISO match the request: the sensor applies
new settings a few frames late, and the frames in between are dropped.

Exercised without hardware only: device discovery (the "no device" path) runs
against the real depthai library; the pipeline and control code below has not run
against a camera in this project's tests.
"""

from __future__ import annotations

import logging
import time
from datetime import timedelta, timezone

import cv2
import numpy as np

from pipeline.capture.planning import BracketPlan, plan_bracket
from pipeline.capture.settings import CaptureSettings
from pipeline.capture.sources import Frame, utc_now
from pipeline.errors import DeviceError
from stages.errors import InputError

__all__ = ["list_devices", "find_device", "OakSource", "unpack_raw10", "demosaic", "EXPOSURE_MATCH"]

log = logging.getLogger(__name__)

EXPOSURE_MATCH = 0.03
"""Relative tolerance between a frame's reported and the requested exposure time and ISO."""

_BAYER_CODES = {"RGGB": cv2.COLOR_BayerRGGB2RGB, "BGGR": cv2.COLOR_BayerBGGR2RGB,
                "GRBG": cv2.COLOR_BayerGRBG2RGB, "GBRG": cv2.COLOR_BayerGBRG2RGB}


def _dai():
    """depthai, imported on first use (it logs a USB warning at import in containers).

    depthai is the optional ``oak`` extra: a missing install is a :class:`DeviceError`
    that names it.
    """
    try:
        import depthai
    except ImportError as exc:
        raise DeviceError('OAK capture needs depthai, an optional extra: pip install -e ".[oak]" '
                          f"({exc})") from exc
    return depthai


def _device_errors(dai) -> tuple[type[BaseException], ...]:
    """What depthai raises when a link drops or a queue closes under us."""
    return (RuntimeError, dai.MessageQueue.QueueException)


def list_devices() -> list:
    """The OAK devices depthai's discovery finds now (``dai.DeviceInfo`` list, free to open)."""
    return list(_dai().Device.getAllAvailableDevices())


def _describe(devices: list) -> str:
    return ", ".join(f"{d.getDeviceId()} ({d.name}, {d.state.name})" for d in devices) or "none"


def find_device(device_id: str | None):
    """The ``dai.DeviceInfo`` of the configured device (by id) or of the first one found.

    Raises
    ------
    DeviceError
        "no OAK device found; connected devices: none" when discovery finds nothing, or
        naming the wanted id and the devices that are connected.
    """
    devices = list_devices()
    if device_id is None:
        if not devices:
            raise DeviceError(f"no OAK device found; connected devices: {_describe(_connected())}")
        return devices[0]
    for info in devices:
        if device_id in (info.getDeviceId(), info.name):
            return info
    raise DeviceError(f"no OAK device with id {device_id!r} found (capture.device_id); "
                      f"connected devices: {_describe(_connected())}")


def _connected() -> list:
    """Every device depthai sees, including ones already in use by another program."""
    return list(_dai().Device.getAllConnectedDevices())


def unpack_raw10(data: np.ndarray, width: int, height: int, stride: int) -> np.ndarray:
    """Unpack MIPI CSI-2 RAW10 rows (4 pixels in 5 bytes: four high bytes, then the
    four 2-bit remainders, pixel 0 in the lowest bits) to (height, width) uint16 in [0, 1023].

    Parameters
    ----------
    data : flat uint8 buffer of ``height`` rows of ``stride`` bytes.
    """
    buf = np.asarray(data, dtype=np.uint8).ravel()
    groups = (width + 3) // 4
    if stride < groups * 5 or buf.size < stride * height:
        raise InputError(f"raw frame: {buf.size} bytes with stride {stride} cannot hold "
                         f"{width}x{height} RAW10 pixels")
    rows = buf[:stride * height].reshape(height, stride)[:, :groups * 5].reshape(height, groups, 5)
    high = rows[:, :, :4].astype(np.uint16) << 2
    low = rows[:, :, 4:5].astype(np.uint16)
    shifts = np.array([0, 2, 4, 6], dtype=np.uint16)
    pixels = high | ((low >> shifts) & 0x3)
    return np.ascontiguousarray(pixels.reshape(height, groups * 4)[:, :width])


def demosaic(mosaic: np.ndarray, pattern: str, black_level: int = 0) -> np.ndarray:
    """Bayer mosaic (H, W) uint16 10-bit values -> (H, W, 3) uint16 RGB at full 16-bit scale.

    ``black_level`` (10-bit DN) is subtracted first; the range [black_level, 1023] is
    then scaled to [0, 65535] (an injective map: no two raw values collide).
    """
    if pattern not in _BAYER_CODES:
        raise InputError(f"bayer: expected one of {sorted(_BAYER_CODES)}, got {pattern!r}")
    span = 1023 - black_level
    lifted = np.clip(mosaic.astype(np.int64) - black_level, 0, span)
    scaled = ((lifted * 65535 + span // 2) // span).astype(np.uint16)
    return cv2.cvtColor(scaled, _BAYER_CODES[pattern])


class OakSource:
    """An opened OAK device running a capture pipeline (see the module docstring).

    Parameters
    ----------
    settings : the camera's capture settings (device id, socket, pixels, fps, ...).
    clock : host UTC clock (frames are stamped with it at arrival).

    Raises
    ------
    DeviceError
        If the device cannot be found or opened.
    """

    def __init__(self, settings: CaptureSettings, *, clock=utc_now) -> None:
        dai = _dai()
        self.settings = settings
        self._clock = clock
        info = find_device(settings.device_id)
        self.device_id = info.getDeviceId()
        try:
            self._device = dai.Device(info)
            self.device_id = self._device.getDeviceId()
            self._pipeline = self._build(dai)
            self._pipeline.start()
        except _device_errors(dai) as exc:
            self.close()
            raise DeviceError(f"OAK device {info.getDeviceId()}: cannot start the capture pipeline "
                              f"({exc})") from exc
        log.info("opened OAK device %s (%s, socket %s, %s pixels)", self.device_id,
                 self._device.getDeviceName(), settings.socket, settings.pixels)

    def _build(self, dai):
        s = self.settings
        pipeline = dai.Pipeline(self._device)
        socket = getattr(dai.CameraBoardSocket, s.socket)
        cam = pipeline.create(dai.node.Camera).build(
            socket, sensorResolution=None if s.resolution is None else tuple(s.resolution), sensorFps=s.fps)
        self._isp = None
        if s.pixels == "raw":
            # The raw output streams only while an ISP output is requested; that one's queue just drops.
            isp = cam.requestFullResolutionOutput(type=dai.ImgFrame.Type.NV12, fps=s.fps)
            self._isp = isp.createOutputQueue(maxSize=1, blocking=False)
            out = cam.raw
        elif s.resolution is None:
            out = cam.requestFullResolutionOutput(type=dai.ImgFrame.Type.RGB888i, fps=s.fps)
        else:
            out = cam.requestOutput(tuple(s.resolution), type=dai.ImgFrame.Type.RGB888i, fps=s.fps)
        self._frames = out.createOutputQueue(maxSize=4, blocking=False)
        self._control = cam.inputControl.createInputQueue()
        first_us = plan_bracket(s).exposure_times_us[0]
        self._set_controls(cam.initialControl, first_us, s.iso, s.white_balance_k, dai)
        if s.lens_position is not None:  # no focus hunting between the frames of a bracket
            cam.initialControl.setManualFocus(s.lens_position)
        return pipeline

    @staticmethod
    def _set_controls(control, exposure_us: int, iso: int, white_balance_k: int, dai) -> None:
        control.setManualExposure(exposure_us, iso)
        control.setAutoWhiteBalanceMode(dai.CameraControl.AutoWhiteBalanceMode.OFF)
        control.setManualWhiteBalance(white_balance_k)

    def frames(self, plan: BracketPlan) -> list[Frame]:
        dai = _dai()
        try:
            self._frames.tryGetAll()  # frames queued since the last bracket are stale
            out = []
            for exposure_us in plan.exposure_times_us:
                control = dai.CameraControl()
                self._set_controls(control, exposure_us, plan.iso, plan.white_balance_k, dai)
                self._control.send(control)
                out.append(self._matching_frame(exposure_us, plan.iso))
            return out
        except _device_errors(dai) as exc:
            raise DeviceError(f"OAK device {self.device_id}: {exc}") from exc

    def _matching_frame(self, exposure_us: int, iso: int) -> Frame:
        """Wait for the first frame taken with the requested exposure and ISO."""
        timeout = self.settings.frame_timeout
        deadline = time.monotonic() + timeout.total_seconds()
        seen = 0
        while time.monotonic() < deadline:
            msg = self._frames.get(timedelta(seconds=max(deadline - time.monotonic(), 0.001)))
            if msg is None:
                break
            seen += 1
            got_us = msg.getExposureTime().total_seconds() * 1e6
            got_iso = msg.getSensitivity()
            if (abs(got_us - exposure_us) <= EXPOSURE_MATCH * exposure_us + 1
                    and abs(got_iso - iso) <= EXPOSURE_MATCH * iso):
                return self._to_frame(msg)
        raise DeviceError(f"OAK device {self.device_id}: no frame with exposure {exposure_us} us, "
                          f"ISO {iso} within {timeout.total_seconds():g} s ({seen} frames with other "
                          f"settings; capture.frame_timeout)")

    def _to_frame(self, msg) -> Frame:
        dai = _dai()
        arrived = self._clock()
        # Host time at mid-exposure: the frame's host-synced stamp, carried onto the UTC clock.
        age = dai.Clock.now() - msg.getTimestamp(dai.CameraExposureOffset.MIDDLE)
        when = arrived - age if age > timedelta(0) else arrived
        if self.settings.pixels == "raw":
            mosaic = unpack_raw10(np.asarray(msg.getData()), msg.getWidth(), msg.getHeight(), msg.getStride())
            pixels = demosaic(mosaic, self.settings.bayer, self.settings.black_level)
        else:
            bgr = msg.getCvFrame()
            pixels = (cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.uint16) * 257)
        meta = {"exposure_time_s": msg.getExposureTime().total_seconds(), "iso": int(msg.getSensitivity()),
                "device_id": self.device_id,
                "device_timestamp_s": msg.getTimestampDevice(dai.CameraExposureOffset.MIDDLE).total_seconds(),
                "time_utc": when.astimezone(timezone.utc)}
        return pixels, meta

    def close(self) -> None:
        """Stop the pipeline and release the device (safe to call twice)."""
        pipeline = getattr(self, "_pipeline", None)
        device = getattr(self, "_device", None)
        self._pipeline = self._device = None
        for stop in (getattr(pipeline, "stop", None), getattr(device, "close", None)):
            if stop is None:
                continue
            try:
                stop()
            except RuntimeError as exc:
                log.warning("closing OAK device %s: %s", getattr(self, "device_id", "?"), exc)
