"""The capture loop: cadence, failed brackets skipped, device drops reconnected with backoff, heartbeats."""

import json
import logging
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from pipeline.capture.runner import CaptureRunner
from pipeline.capture.settings import CaptureSettings
from pipeline.errors import DeviceError

START = datetime(2026, 6, 1, 12, 0, 30, tzinfo=timezone.utc)


class FakeClock:
    """Host clock that only moves when the runner sleeps (plus a fixed time per bracket)."""

    def __init__(self, now):
        self.now = now
        self.sleeps = []

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.sleeps.append(seconds)
        self.now += timedelta(seconds=seconds)


class ScriptedSource:
    """Frames per bracket, or the failure the script names: 'ok', 'drop', 'boom', 'bad'."""

    def __init__(self, script, clock):
        self.script, self.clock, self.device_id, self.closed = script, clock, "OAK-TEST", False

    def frames(self, plan):
        step = self.script.pop(0)
        if step == "drop":
            raise DeviceError("OAK device OAK-TEST: X_LINK_ERROR")
        if step == "boom":
            raise RuntimeError("unexpected")
        shape = (4, 4) if step == "bad" else (4, 4, 3)
        return [(np.full(shape, 1000 * (i + 1), np.uint16),
                 {"exposure_time_s": t, "iso": plan.iso, "device_id": self.device_id,
                  "device_timestamp_s": 1.0 + i, "time_utc": self.clock()})
                for i, t in enumerate(plan.exposure_times_s)]

    def close(self):
        self.closed = True


def _runner(tmp_path, clock, script, opens, **settings):
    sources = []

    def open_source():
        if not (opens(clock()) if callable(opens) else opens.pop(0)):
            raise DeviceError("no OAK device found; connected devices: none")
        sources.append(ScriptedSource(script, clock))
        return sources[-1]

    s = CaptureSettings(reconnect={"initial": "2s", "max": "5s"}, **settings)
    return CaptureRunner(s, "sky", tmp_path, open_source, clock=clock, sleep=clock.sleep), sources


def test_loop_survives_drops_and_bad_brackets(tmp_path, caplog):
    clock = FakeClock(START)
    script = ["ok", "drop", "ok", "bad", "boom", "ok"]
    opens = [True, False, False, True, True]  # start; two failed reconnects (2 s, 4 s); two reconnects
    runner, sources = _runner(tmp_path, clock, script, opens)
    with caplog.at_level(logging.INFO, logger="pipeline.capture.runner"):
        stats = runner.run(brackets=6)
    assert (stats.ok, stats.failed, stats.reconnects) == (3, 3, 2)
    assert script == [] and opens == []
    assert all(s.closed for s in sources)
    sidecars = sorted(tmp_path.rglob("*.bracket.json"))
    assert [json.loads(p.read_text())["time_utc"][11:19] for p in sidecars] == \
        ["12:02:00", "12:06:06", "12:12:00"]  # the reconnect took 2 s + 4 s
    beats = [r.getMessage() for r in caplog.records if r.getMessage().startswith("heartbeat")]
    assert [b.split()[2] for b in beats] == ["status=ok", "status=failed", "status=ok", "status=failed",
                                             "status=failed", "status=ok"]
    assert 2.0 in clock.sleeps and 4.0 in clock.sleeps  # the reconnect backoff
    assert not [p for p in tmp_path.rglob("*") if p.name.startswith(".")]


def test_reconnect_gives_up_for_the_slot_and_tries_again_next_slot(tmp_path):
    clock = FakeClock(START)
    script = ["drop", "ok", "ok"]
    back = START + timedelta(minutes=1, seconds=15)  # the device returns during the third slot
    runner, _ = _runner(tmp_path, clock, script, lambda now: now == START or now >= back, every="30s")
    stats = runner.run(brackets=4)
    # 12:00:30 drop; 12:01:00 no device until past the next slot: skipped; 12:01:30 reconnects
    # at 12:01:46 and captures; 12:02:00 captures.
    assert (stats.ok, stats.failed, stats.reconnects) == (2, 2, 1) and script == []
    backoffs = [s for s in clock.sleeps if s in (2.0, 4.0, 5.0)]
    assert backoffs[:3] == [2.0, 4.0, 5.0] and max(backoffs) == 5.0  # capped at reconnect.max


def test_no_device_at_start_is_an_error(tmp_path):
    runner, _ = _runner(tmp_path, FakeClock(START), [], [False])
    with pytest.raises(DeviceError, match="no OAK device found; connected devices: none"):
        runner.run(brackets=1)
    with pytest.raises(DeviceError, match="no OAK device found"):
        _runner(tmp_path, FakeClock(START), [], [False])[0].once()


def test_once_outside_the_window_does_nothing(tmp_path):
    runner, sources = _runner(tmp_path, FakeClock(START), ["ok"], [True],
                              window={"start": "20:00", "stop": "21:00"})
    assert runner.once() is True and sources == []


def test_once_inside_the_window_takes_one_bracket(tmp_path):
    runner, sources = _runner(tmp_path, FakeClock(START), ["ok"], [True])
    assert runner.once() is True
    assert len(list(tmp_path.rglob("*.bracket.json"))) == 1 and sources[0].closed
    runner, _ = _runner(tmp_path, FakeClock(START), ["drop"], [True])
    assert runner.once() is False


def test_device_is_released_over_a_long_wait(tmp_path):
    clock = FakeClock(datetime(2026, 6, 1, 20, 57, 30, tzinfo=timezone.utc))
    runner, sources = _runner(tmp_path, clock, ["ok", "ok"], [True, True],
                              window={"start": "06:00", "stop": "21:00"})
    stats = runner.run(brackets=2)  # 20:58, then 21:00 is outside: 06:00 next morning
    assert (stats.ok, stats.failed) == (2, 0)
    assert len(sources) == 2 and sources[0].closed
    times = sorted(p.name for p in tmp_path.rglob("*.bracket.json"))
    assert times == ["sky_20260601_205800.bracket.json", "sky_20260602_060000.bracket.json"]
