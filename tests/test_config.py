"""Config loading: validation errors name the key, the value and what was expected."""

from pathlib import Path

import pytest
import yaml

from pipeline.cli import main
from pipeline.config import Config, deep_merge, load_config
from pipeline.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]

BASE = {
    "site": {"name": "roof", "latitude_deg": 47.37, "longitude_deg": 8.54},
    "paths": {"inbox": "inbox", "work": "work"},
    "cameras": {"sky": {"timezone": "Europe/Zurich"}, "city": {"timezone": "UTC"}},
    "probe": {"camera": "perspective", "fov_deg": 16.0},
}


def _write(folder: Path, name: str, data) -> Path:
    path = folder / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def _error(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return str(info.value)


@pytest.mark.parametrize("name", ["demo.yaml", "site-example.yaml"])
def test_shipped_configs_validate(name):
    config = load_config(REPO / "configs" / name)
    assert config.paths.work.is_absolute()
    assert Config.model_validate(config.resolved()) == config


def test_relative_paths_resolve_against_the_config_folder(tmp_path, monkeypatch):
    monkeypatch.chdir("/")
    config = load_config(_write(tmp_path, "site.yaml", BASE))
    assert config.paths.work == tmp_path / "work"
    assert config.camera_folder("sky") == tmp_path / "inbox" / "sky"


def test_unknown_key_names_the_path_and_the_allowed_keys(tmp_path):
    data = deep_merge(BASE, {"cameras": {"sky": {"time_zone": "UTC"}}})
    msg = _error(_write(tmp_path, "c.yaml", data))
    assert "cameras.sky.time_zone: unknown key" in msg
    assert "timezone" in msg.split("expected one of:")[1]


def test_bad_timezone_shows_key_value_and_expectation(tmp_path):
    data = deep_merge(BASE, {"cameras": {"sky": {"timezone": "Europe/Atlantis"}}})
    msg = _error(_write(tmp_path, "c.yaml", data))
    assert "cameras.sky.timezone" in msg and "Europe/Atlantis" in msg and "IANA" in msg


@pytest.mark.parametrize("override, key", [
    ({"fit": {"kernels": "many"}}, "fit.kernels"),
    ({"fit": {"tile_size": 0}}, "fit.tile_size"),
    ({"site": {"latitude_deg": 123}}, "site.latitude_deg"),
    ({"pairing": {"search_s": [60, -60]}}, "pairing.search_s"),
    ({"probe": {"sphere": {"centre_x": 10, "centre_y": 10}}}, "probe.sphere.radius"),
    ({"render": {"sequences": [{"kind": "bars", "name": "a"}, {"kind": "bars", "name": "a"}]}},
     "render.sequences"),
])
def test_wrong_types_and_impossible_values(tmp_path, override, key):
    msg = _error(_write(tmp_path, "c.yaml", deep_merge(BASE, override)))
    assert f"  {key}" in msg


def test_stage_dataclass_checks_run_at_load(tmp_path):
    data = deep_merge(BASE, {"probe": {"camera": "fisheye"}})
    assert "probe.camera" in _error(_write(tmp_path, "c.yaml", data))


def test_missing_section_is_reported(tmp_path):
    data = {k: v for k, v in BASE.items() if k != "probe"}
    assert "probe: required key is missing" in _error(_write(tmp_path, "c.yaml", data))


def test_include_deep_merges_with_local_overrides(tmp_path):
    (tmp_path / "base").mkdir()
    _write(tmp_path / "base", "base.yaml", deep_merge(BASE, {"fit": {"kernels": 12, "workers": 3}}))
    local = _write(tmp_path, "local.yaml", {"include": "base/base.yaml",
                                            "fit": {"kernels": 5},
                                            "paths": {"work": "elsewhere"}})
    config = load_config(local)
    assert config.fit.kernels == 5 and config.fit.workers == 3
    assert config.cameras.sky.timezone == "Europe/Zurich"
    assert config.paths.work == tmp_path / "elsewhere"


def test_include_cycle_and_missing_include(tmp_path):
    _write(tmp_path, "a.yaml", "include: b.yaml\n")
    _write(tmp_path, "b.yaml", "include: a.yaml\n")
    assert "include cycle" in _error(tmp_path / "a.yaml")
    _write(tmp_path, "c.yaml", "include: nowhere.yaml\n")
    msg = _error(tmp_path / "c.yaml")
    assert "nowhere.yaml" in msg and "included from" in msg


def test_yaml_syntax_error_and_missing_file(tmp_path):
    assert "not valid YAML" in _error(_write(tmp_path, "c.yaml", "site: [unclosed\n"))
    assert "cannot read" in _error(tmp_path / "absent.yaml")


def test_cli_prints_one_line_and_exits_nonzero(tmp_path, capsys):
    path = _write(tmp_path, "c.yaml", deep_merge(BASE, {"fit": {"kernals": 3}}))
    assert main(["status", str(path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("relume: error: ") and "fit.kernals" in err and "Traceback" not in err


BEARING_TOL = 1e-9


@pytest.mark.parametrize("north", [0.0, 30.0, -135.0])
@pytest.mark.parametrize("bearing", [0.0, 90.0, 180.0, 250.0])
def test_the_probe_bearing_is_a_compass_bearing(tmp_path, north, bearing):
    """probe.view_bearing_deg: the camera looks towards that compass bearing, whatever world +z
    is; the reference is the solar model's compass (azimuth clockwise from north)."""
    import numpy as np

    from stages.solar import sun_direction

    data = deep_merge(BASE, {"site": {"north_heading_deg": north}, "probe": {"view_bearing_deg": bearing}})
    config = load_config(_write(tmp_path, "site.yaml", data))
    forward = config.probe.geometry(100.0, 100.0, 50.0).basis()[2]
    expected = sun_direction(0.0, np.deg2rad(bearing), north)[0]
    np.testing.assert_allclose(forward, expected, atol=BEARING_TOL)
    assert Config.model_validate(config.resolved()) == config  # the bearing and its heading round-trip


def test_bearing_and_heading_must_agree(tmp_path):
    agree = deep_merge(BASE, {"site": {"north_heading_deg": 30.0},
                              "probe": {"view_bearing_deg": 90.0, "heading_deg": -60.0}})
    assert load_config(_write(tmp_path, "a.yaml", agree)).probe.heading_deg == pytest.approx(-60.0)
    clash = deep_merge(BASE, {"probe": {"view_bearing_deg": 90.0, "heading_deg": 90.0}})
    message = _error(_write(tmp_path, "b.yaml", clash))
    assert "probe.view_bearing_deg 90.0" in message and "probe.heading_deg 90.0" in message
    assert "heading_deg -90" in message and "give one of the two" in message
    old = deep_merge(BASE, {"probe": {"heading_deg": 20.0}})  # the existing key still works
    assert load_config(_write(tmp_path, "c.yaml", old)).probe.heading_deg == 20.0
