"""``relume capture`` end to end: the real depthai discovery without a device, and a file-source dry run."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.capture.oak import list_devices
from pipeline.cli import main
from pipeline.config import load_config
from pipeline.imageio import read_image, write_image


def _config(tmp_path: Path, capture: dict | None) -> Path:
    doc = {"site": {"name": "roof", "latitude_deg": 42.36, "longitude_deg": -71.09},
           "paths": {"inbox": "inbox", "work": "work"},
           "cameras": {"sky": {} if capture is None else {"capture": capture}, "city": {}},
           "probe": {"fov_deg": 40}}
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("once", [True, False])
def test_no_device_exits_nonzero_with_discoverys_message(tmp_path, capsys, once):
    if list_devices():
        pytest.skip("an OAK device is attached")
    argv = ["capture", str(_config(tmp_path, {"every": "2min"})), "--camera", "sky"]
    assert main(argv + (["--once"] if once else [])) == 1
    assert "relume: error: no OAK device found; connected devices: none" in capsys.readouterr().err
    assert not (tmp_path / "inbox").exists()


def test_missing_capture_block_is_a_config_error(tmp_path, capsys):
    assert main(["capture", str(_config(tmp_path, None)), "--camera", "sky", "--once"]) == 1
    assert "cameras.sky.capture: missing" in capsys.readouterr().err


def test_files_source_needs_a_folder(tmp_path, capsys):
    assert main(["capture", str(_config(tmp_path, {})), "--camera", "sky", "--source", "files"]) == 1
    assert "--source files needs --files DIR" in capsys.readouterr().err


def test_unknown_capture_key_fails_before_any_work(tmp_path, capsys):
    assert main(["capture", str(_config(tmp_path, {"exposure": 4})), "--camera", "sky", "--once"]) == 1
    assert "cameras.sky.capture.exposure: unknown key" in capsys.readouterr().err


def test_files_dry_run_writes_a_bracket_into_the_cameras_inbox(tmp_path, rng):
    replay = tmp_path / "replay"
    frames = [rng.integers(0, 65536, size=(6, 8, 3), dtype=np.uint16) for _ in range(2)]
    for i, pixels in enumerate(frames):
        write_image(replay / f"f{i}.tif", pixels)
    cfg = _config(tmp_path, {"exposures": {"times_s": [0.001, 0.004]}})
    assert main(["capture", str(cfg), "--camera", "sky", "--once", "--source", "files",
                 "--files", str(replay)]) == 0
    inbox = load_config(cfg).camera_folder("sky")
    (sidecar,) = inbox.rglob("*.bracket.json")
    doc = json.loads(sidecar.read_text())
    assert doc["camera"] == "sky" and doc["device_id"] == "files:replay"
    assert [f["exposure_time_s"] for f in doc["frames"]] == [0.001, 0.004]
    for entry, pixels in zip(doc["frames"], frames):
        back, _ = read_image(sidecar.parent / entry["file"])
        np.testing.assert_array_equal(np.round(back * 65535).astype(np.uint16), pixels)


def test_loop_runs_at_the_cadence_and_stops_cleanly_on_sigterm(tmp_path, rng):
    """The unattended loop (as under systemd): brackets keep coming until SIGTERM, which exits 130."""
    import signal
    import subprocess
    import sys
    import time

    replay = tmp_path / "replay"
    write_image(replay / "f0.tif", rng.integers(0, 65536, size=(4, 4, 3), dtype=np.uint16))
    cfg = _config(tmp_path, {"every": "1s", "exposures": {"times_s": [0.001, 0.004]}})
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "capture", str(cfg), "--camera", "sky",
                             "--source", "files", "--files", str(replay)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    inbox = tmp_path / "inbox" / "sky"
    try:
        deadline = time.monotonic() + 60
        while len(list(inbox.rglob("*.bracket.json"))) < 2 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "relume: interrupted" in err and err.count("heartbeat camera=sky status=ok") >= 2
    assert not [p for p in inbox.rglob(".*")]
