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
