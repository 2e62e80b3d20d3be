"""relume render --probe: relight with a sphere photo just taken (issue 11 item 4)."""

import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.fieldstore import new_meta, save_field
from pipeline.imageio import read_image, write_image
from stages.field import KernelField
from stages.synthetic.probe import render_probe
from stages.unwrap_geometry import ProbeGeometry

RELIT_RTOL = 1e-3  # a uniform sky's unwrap, fill and energy-preserving resampling are exact
RADIANCE = 2.0
MAP_H = 8
WEIGHT = 1e-3


def _field(path):
    h, w = 2, 3  # every pixel sees the whole sky through one kernel
    n = h * w
    field = KernelField(height=h, width=w, map_height=MAP_H, map_width=2 * MAP_H,
                        offsets=np.arange(n + 1, dtype=np.int64),
                        rects=np.tile(np.array([[0, MAP_H, 0, 2 * MAP_H]], np.int32), (n, 1)),
                        weights=np.full((n, 3), WEIGHT, np.float32))
    save_field(path, field, new_meta(h, w, MAP_H, 2 * MAP_H))
    return path


def test_a_new_probe_photo_relights_the_field(tmp_path, capsys):
    g = ProbeGeometry(31.5, 31.5, 28.0, fov_deg=16.0)
    photo, _ = render_probe(lambda d: np.full((len(d), 3), RADIANCE), g, 64, camera_blob=False, background=RADIANCE,
                            supersample=2)
    write_image(tmp_path / "sphere.exr", photo)
    config = {"site": {"name": "t", "latitude_deg": 47.0, "longitude_deg": 8.0},
              "paths": {"inbox": "inbox", "work": "work"}, "cameras": {"sky": {}, "city": {}},
              "probe": {"sphere": {"centre_x": 31.5, "centre_y": 31.5, "radius": 28.0}, "fov_deg": 16.0,
                        "latlong_height": 16, "occlusion_mask": None}}
    (tmp_path / "site.yaml").write_text(yaml.safe_dump(config))
    field = _field(tmp_path / "f.relume")
    out = tmp_path / "out"
    assert main(["render", str(field), "--probe", str(tmp_path / "sphere.exr"), "--config",
                 str(tmp_path / "site.yaml"), "--out", str(out)]) == 0
    relit, _ = read_image(out / "sphere.exr")
    expected = WEIGHT * RADIANCE * MAP_H * 2 * MAP_H  # the weight times the map's pixel sum
    np.testing.assert_allclose(relit, expected, rtol=RELIT_RTOL)
    assert "rendered 1 frame(s)" in capsys.readouterr().out


def test_probe_needs_a_config_and_a_calibration(tmp_path, capsys):
    field = _field(tmp_path / "f.relume")
    write_image(tmp_path / "sphere.exr", np.ones((64, 64, 3), np.float32))
    assert main(["render", str(field), "--probe", str(tmp_path / "sphere.exr"), "--out",
                 str(tmp_path / "o")]) == 1
    assert "--probe needs --config" in capsys.readouterr().err
    config = {"site": {"name": "t", "latitude_deg": 47.0, "longitude_deg": 8.0},
              "paths": {"inbox": "inbox", "work": "work"}, "cameras": {"sky": {}, "city": {}},
              "probe": {"sphere": "detect"}}
    (tmp_path / "site.yaml").write_text(yaml.safe_dump(config))
    assert main(["render", str(field), "--probe", str(tmp_path / "sphere.exr"), "--config",
                 str(tmp_path / "site.yaml"), "--out", str(tmp_path / "o")]) == 1
    assert "no probe calibration for this site yet" in capsys.readouterr().err


@pytest.mark.parametrize("both", [True, False])
def test_lights_or_probe_not_both_nor_neither(tmp_path, both, capsys):
    args = ["render", "f.relume", "--out", str(tmp_path)]
    args += ["--lights", "a.exr", "--probe", "b.exr"] if both else []
    with pytest.raises(SystemExit):
        main(args)
