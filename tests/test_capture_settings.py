"""Capture settings (validation) and bracket planning."""

from datetime import time, timedelta

import pytest
from pydantic import ValidationError

from pipeline.capture.planning import exposure_times, plan_bracket
from pipeline.capture.settings import CaptureSettings, ExposureSettings, WindowSettings, parse_duration

RATIO_TOL = 1e-12


@pytest.mark.parametrize("text, seconds", [("2min", 120), ("30s", 30), ("1h", 3600), ("500ms", 0.5),
                                           ("1.5s", 1.5), (90, 90), ("45", 45), (" 2 min ", 120)])
def test_parse_duration(text, seconds):
    assert parse_duration(text) == timedelta(seconds=seconds)


@pytest.mark.parametrize("text", ["2 minutes", "", "min", "-3s", True, None])
def test_parse_duration_rejects(text):
    with pytest.raises(ValueError, match="duration"):
        parse_duration(text)


def test_defaults_are_the_papers_bracket():
    s = CaptureSettings()
    plan = plan_bracket(s)
    assert len(plan.exposure_times_s) == 4
    ratios = [b / a for a, b in zip(plan.exposure_times_s, plan.exposure_times_s[1:])]
    assert all(abs(r - 4.0) < RATIO_TOL for r in ratios)
    assert s.every == timedelta(minutes=2)
    assert plan.iso == 100 and plan.white_balance_k == 5500


def test_explicit_exposure_list_and_microseconds():
    s = CaptureSettings(exposures={"times_s": [0.0001, 0.001, 0.01]}, fps=10)
    assert exposure_times(s.exposures) == (0.0001, 0.001, 0.01)
    assert plan_bracket(s).exposure_times_us == (100, 1000, 10000)


def test_times_and_base_together_are_an_error():
    with pytest.raises(ValidationError, match="either times_s or base_s"):
        ExposureSettings(times_s=[0.001, 0.002], base_s=0.001)


@pytest.mark.parametrize("times", [[], [0.002, 0.001], [0.0, 0.001]])
def test_bad_exposure_lists(times):
    with pytest.raises(ValidationError, match="times_s"):
        ExposureSettings(times_s=times)


def test_unknown_key_is_an_error():
    with pytest.raises(ValidationError, match="extra_forbidden|Extra inputs"):
        CaptureSettings(exposure={"count": 4})


def test_longest_exposure_must_fit_the_frame_rate():
    with pytest.raises(ValidationError, match="exceeds the frame time"):
        CaptureSettings(fps=30, exposures={"base_s": 0.01, "count": 3, "ratio": 4})
    CaptureSettings(fps=5, exposures={"base_s": 0.01, "count": 3, "ratio": 4})  # 0.16 s <= 0.2 s


def test_window_and_cadence_parse():
    s = CaptureSettings(every="90s", window={"start": "06:30", "stop": "21:00", "timezone": "Europe/Zurich",
                                             "min_sun_elevation_deg": -6})
    assert s.every == timedelta(seconds=90)
    assert s.window.start == time(6, 30) and s.window.min_sun_elevation_deg == -6


@pytest.mark.parametrize("window, message", [({"start": "06:00"}, "both start and stop"),
                                             ({"timezone": "Mars/Olympus"}, "unknown IANA")])
def test_bad_windows(window, message):
    with pytest.raises(ValidationError, match=message):
        WindowSettings(**window)


def test_zero_cadence_is_an_error():
    with pytest.raises(ValidationError, match="positive cadence"):
        CaptureSettings(every="0s")
