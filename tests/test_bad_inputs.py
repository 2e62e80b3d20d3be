"""Issue 11 item 3: no file or config value can stop, hang or fool ingest.

Well over 100 bad inputs, generated small in ``tmp_path``, go through ``relume run
--to hdr`` in a subprocess with a timeout (a hang fails the test), among good
captures: no traceback, every bad file named by its inbox path in the run log or in
``relume status``, every good capture still processed, no input modified. Bad config
values go through :func:`pipeline.cli.main` (they fail at load, before any work).
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import yaml

from pipeline.catalog import Catalog
from pipeline.cli import main
from pipeline.imageio import write_image

RUN_TIMEOUT_S = 120  # one ingest of ~100 tiny files takes a few seconds; a hang takes forever
OLD = time.time() - 3 * 3600  # older than any settle time and than a stuck bracket's limit
SIZE = (4, 6)
GOOD_TIME = "2026:06:01 12:{:02d}:00"


def _exr(path: Path, pixels=None, *, when: str | None = "2026:06:01 11:00:00", **kw) -> Path:
    pixels = np.full((*SIZE, 3), 1.0, np.float32) if pixels is None else pixels
    write_image(path, pixels, attributes={"DateTime": when or ""}, **kw)
    return path


def _uint_exr(path: Path) -> Path:
    spec = oiio.ImageSpec(SIZE[1], SIZE[0], 3, oiio.UINT32)
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(np.ones((*SIZE, 3), np.uint32))
    out.close()
    return path


def _tif(path: Path, channels: int = 3, size=SIZE) -> Path:
    write_image(path, np.full((*size, channels), 0.4, np.float32), pixel_type="uint16",
                attributes={"DateTime": "2026:06:01 10:00:00"})
    return path


def _sidecar(path: Path, frames, **extra) -> Path:
    path.write_text(json.dumps({"format": "relume-bracket/1", "camera": "sky", "frames": frames,
                                **extra}))
    return path


def _frames(stem: str, n: int = 2) -> list[dict]:
    return [{"file": f"{stem}_e{i}.tif", "exposure_time_s": 0.001 * 4 ** i} for i in range(n)]


def _site(tmp_path: Path, **overrides) -> Path:
    data = {
        "site": {"name": "t", "latitude_deg": 47.0, "longitude_deg": 8.0},
        "paths": {"inbox": "inbox", "work": "work"},
        "cameras": {"sky": {}, "city": {"patterns": ["*.exr", "*.bracket.json"]}},
        "probe": {"camera": "orthographic"},
        "ingest": {"settle": "0s", "lock_timeout": "30s"},
    }
    for key, value in overrides.items():
        section, name = key.split(".")
        data.setdefault(section, {})[name] = value
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _bad_pixels_and_times(folder: Path) -> list[Path]:
    """Pixel data no camera records, and impossible or missing times."""
    bad = []
    values = {"negative": -1.0, "allzero": 0.0, "huge": 3e38, "nan": np.nan, "inf": np.inf}
    for name, v in values.items():
        bad.append(_exr(folder / f"{name}.exr", np.full((*SIZE, 3), v, np.float32)))
    bad.append(_exr(folder / "grey.exr", np.ones((*SIZE, 1), np.float32)))
    bad.append(_exr(folder / "two.exr", np.ones((*SIZE, 2), np.float32), channels=("R", "G")))
    bad.append(_exr(folder / "xyz.exr", np.ones((*SIZE, 3), np.float32), channels=("X", "Y", "Z")))
    bad.append(_uint_exr(folder / "uint.exr"))
    for name, when in {"year0001": "0001:01:01 00:00:00", "year2099": "2099:01:01 00:00:00",
                       "notime": None, "badtime": "yesterday", "month13": "2026:13:01 00:00:00"}.items():
        bad.append(_exr(folder / f"{name}.exr", when=when))
    return bad


def _bad_files(sky: Path, city: Path, outside: Path) -> list[Path]:
    """Write every bad capture; returns their inbox paths (what must be named)."""
    bad: list[Path] = []
    # -- not regular files, behind a capture's name
    for i in range(3):
        os.mkfifo(sky / f"fifo{i}.exr")
        bad.append(sky / f"fifo{i}.exr")
    (sky / "folder.exr").mkdir()
    (sky / "dangling.exr").symlink_to(sky / "nowhere.exr")
    (sky / "loop_a.exr").symlink_to(sky / "loop_b.exr")
    (sky / "loop_b.exr").symlink_to(sky / "loop_a.exr")
    (sky / "zero.exr").symlink_to("/dev/zero")
    (sky / "null.hdr").symlink_to("/dev/null")
    (sky / "dirlink.exr").symlink_to(outside)
    (sky / "FOLDER2.EXR").mkdir()
    bad += [sky / n for n in ("folder.exr", "dangling.exr", "loop_a.exr", "loop_b.exr", "zero.exr",
                              "null.hdr", "dirlink.exr", "FOLDER2.EXR")]
    odd = os.fsdecode(b"odd\xff.exr")
    os.rename(_exr(sky / "odd_tmp.exr"), sky / odd)
    bad.append(sky / odd)
    # -- not images
    (sky / "empty.exr").write_bytes(b"")
    (sky / "text.exr").write_text("hello")
    (sky / "garbage.hdr").write_bytes(os.urandom(300))
    good = _exr(sky / "tmp_full.exr").read_bytes()
    (sky / "truncated.exr").write_bytes(good[: len(good) // 2])
    (sky / "tmp_full.exr").unlink()
    bad += [sky / n for n in ("empty.exr", "text.exr", "garbage.hdr", "truncated.exr")]
    for folder in (sky, city):  # the same kinds of bad data, for either camera
        bad += _bad_pixels_and_times(folder)
    os.mkfifo(city / "nested.exr")
    bad.append(city / "nested.exr")
    # -- sidecars that must not be followed, or cannot be parsed
    frame_names = {"devzero": "/dev/zero", "absolute": str(outside / "x.tif"), "updir": "../x.tif",
                   "updir2": "sub/../../x.tif", "fifoframe": "fifoframe_e0.tif",
                   "dirframe": "dirframe_e0.tif", "linkout": "linkout_e0.tif", "empty_name": "",
                   "nul": "a\u0000b.tif"}
    os.mkfifo(sky / "fifoframe_e0.tif")
    (sky / "dirframe_e0.tif").mkdir()
    _tif(outside / "x.tif")
    (sky / "linkout_e0.tif").symlink_to(outside / "x.tif")
    for stem, file in frame_names.items():
        bad.append(_sidecar(sky / f"{stem}.bracket.json",
                            [{"file": file, "exposure_time_s": 0.001}, *_frames(stem)[1:]]))
    for stem in frame_names:
        _tif(sky / f"{stem}_e1.tif")
    texts = {"deep": "[" * 100000 + "]" * 100000, "deep_obj": '{"a":' * 50 + "1" + "}" * 50,
             "notjson": "{frames:", "list": "[1, 2]", "latin1": None, "bigfile": None,
             "wrongformat": json.dumps({"format": "other/1", "frames": _frames("x")}),
             "noframes": json.dumps({"format": "relume-bracket/1", "frames": []}),
             "framesdict": json.dumps({"format": "relume-bracket/1", "frames": {"a": 1}}),
             "framestr": json.dumps({"format": "relume-bracket/1", "frames": ["a.tif"]}),
             "filenum": json.dumps({"format": "relume-bracket/1", "frames": [{"file": 3}]}),
             "toomany": json.dumps({"format": "relume-bracket/1",
                                    "frames": [{"file": f"t{i}.tif", "exposure_time_s": 1e-4 * (i + 1)}
                                               for i in range(80)]})}
    for stem, text in texts.items():
        p = sky / f"{stem}.bracket.json"
        if stem == "latin1":
            p.write_bytes(b'{"format": "relume-bracket/1", "camera": "sk\xff"}')
        elif stem == "bigfile":
            p.write_text('{"format": "relume-bracket/1", "pad": "' + "x" * (2 << 20) + '"}')
        else:
            p.write_text(text)
        bad.append(p)
    for stem, t in {"exp_zero": 0, "exp_neg": -0.01, "exp_str": "fast", "exp_bool": True,
                    "exp_null": None, "exp_huge": 1e30, "exp_nan": "NaN"}.items():
        frames = _frames(stem)
        frames[0]["exposure_time_s"] = t
        text = json.dumps({"format": "relume-bracket/1", "frames": frames})
        (sky / f"{stem}.bracket.json").write_text(text.replace('"NaN"', "NaN"))
        bad.append(sky / f"{stem}.bracket.json")
    # -- brackets whose frames do not fit
    _tif(sky / "equal_e0.tif"), _tif(sky / "equal_e1.tif")
    bad.append(_sidecar(sky / "equal.bracket.json", [{"file": f"equal_e{i}.tif", "exposure_time_s": 0.01}
                                                     for i in range(2)]))
    bad.append(_sidecar(sky / "twice.bracket.json", [{"file": "equal_e0.tif", "exposure_time_s": t}
                                                     for t in (0.01, 0.04)]))
    for stem, (channels, size) in {"grey": (1, SIZE), "rgba": (4, SIZE), "sizes": (3, (5, 6))}.items():
        _tif(sky / f"b{stem}_e0.tif", 3 if stem == "sizes" else channels)
        _tif(sky / f"b{stem}_e1.tif", channels, size)
        bad.append(_sidecar(sky / f"b{stem}.bracket.json", _frames(f"b{stem}")))
    _tif(sky / "missing_e0.tif")
    bad.append(_sidecar(sky / "missing.bracket.json", _frames("missing")))
    for p in bad:
        if not p.is_symlink() and p.exists() and stat.S_ISREG(p.lstat().st_mode):
            os.utime(p, (OLD, OLD))
    return bad


def _good_files(sky: Path, city: Path) -> list[Path]:
    good = [_exr(sky / f"s{i}.exr", np.full((*SIZE, 3), 1.0 + i, np.float32),
                 when=GOOD_TIME.format(10 + i))
            for i in range(3)]
    good += [_exr(city / f"c{i}.exr", np.full((*SIZE, 3), 2.0 + i, np.float32), when=GOOD_TIME.format(i))
             for i in range(3)]
    good.append(_exr(city / "UPPER.EXR", np.full((*SIZE, 3), 9.0, np.float32), when=GOOD_TIME.format(5)))
    for k in range(2):
        _tif(sky / f"br_e{k}.tif")
    good.append(_sidecar(sky / "br.bracket.json", _frames("br"), time_utc="2026-06-01T12:30:00+00:00"))
    # the same bytes as city/c0.exr in the sky folder: reported, and the city frame still counts
    (sky / "stray_copy.exr").write_bytes((city / "c0.exr").read_bytes())
    return good


def _snapshot(root: Path) -> dict[str, tuple]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            digest = (hashlib.sha256(p.read_bytes()).hexdigest()
                      if stat.S_ISREG(st.st_mode) else os.readlink(p) if p.is_symlink() else None)
            out[os.fsencode(p).hex()] = (st.st_mode, st.st_size, st.st_mtime_ns, digest)
    return out


def _relume(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S, env=env, errors="backslashreplace")


def test_a_hundred_bad_files_stop_nothing(tmp_path):
    inbox = tmp_path / "inbox"
    sky, city, outside = inbox / "sky", inbox / "city", tmp_path / "outside"
    for d in (sky, city, outside):
        d.mkdir(parents=True)
    bad = _bad_files(sky, city, outside)
    good = _good_files(sky, city)
    (city / "notes.txt").write_text("not a capture")
    (city / "preview.jpg").write_bytes(b"\xff\xd8")
    cfg = _site(tmp_path)
    before = _snapshot(inbox)
    first = _relume("run", str(cfg), "--to", "hdr", "--no-progress")
    assert _snapshot(inbox) == before  # no input modified (not even an mtime)
    # A city frame arriving later with the camera time of city/c1.exr must not take its pair.
    bad.append(_exr(city / "dup_time.exr", np.full((*SIZE, 3), 7.0, np.float32),
                    when=GOOD_TIME.format(1)))
    before = _snapshot(inbox)
    again = _relume("run", str(cfg), "--to", "hdr", "--no-progress")
    status = _relume("status", str(cfg), "--all-failures")
    assert _snapshot(inbox) == before

    for proc in (first, again, status):
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert "Traceback" not in proc.stderr + proc.stdout
    work = tmp_path / "work"
    log_text = "".join(p.read_text(errors="backslashreplace") for p in (work / "logs").glob("*"))
    told = log_text + status.stdout
    unnamed = [str(p) for p in bad if os.fsencode(p).decode("utf-8", "backslashreplace") not in told]
    assert not unnamed, f"{len(unnamed)} bad files never named: {unnamed}"
    assert len(bad) >= 80  # with the config cases below, over 100 bad inputs
    assert "match no pattern" in log_text and ".jpg 1" in log_text and ".txt 1" in log_text
    assert "stray_copy.exr" in log_text and "same content" in log_text
    with Catalog.open(work / "catalog.sqlite") as cat:
        hdr = cat.stage_records("hdr")
        done = {cat.capture(k).path for k, r in hdr.items() if r.status == "done"}
    assert {str(p) for p in good} <= done  # every good capture taken, UPPER.EXR and the bracket too
    assert str(city / "c1.exr") in done and str(city / "dup_time.exr") not in done


CONFIG_CASES = {
    "settle_huge": {"ingest.settle": 1e30}, "settle_inf": {"ingest.settle": float("inf")},
    "lock_inf": {"ingest.lock_timeout": float("inf")}, "settle_negative": {"ingest.settle": -5},
    "settle_nan": {"ingest.settle": float("nan")}, "settle_text": {"ingest.settle": "soon"},
    "watch_huge": {"ingest.watch_interval": "1e400s"}, "lat_nan": {"site.latitude_deg": float("nan")},
    "reflectance_inf": {"probe.reflectance": float("inf")}, "demo_bad": {"demo.options": {"nope": 1}},
    "demo_type": {"demo.options": {"days": "many"}},
    "response_garbage": {"cameras.sky": {"response": "garbage.npy"}},
    "mask_not_image": {"probe.occlusion_mask": "garbage.npy"},
    "work_is_file": {"paths.work": "garbage.npy"}, "inbox_is_file": {"paths.inbox": "garbage.npy"},
    "tolerance_negative": {"pairing.tolerance_s": -1}, "height_huge": {"probe.latlong_height": 10 ** 9},
    "no_patterns": {"cameras.sky": {"patterns": []}}, "unknown_key": {"ingest.settel": "5s"},
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES) + ["not_utf8", "duplicate_key", "deep_yaml",
                                                        "config_is_dir", "missing_inbox"])
def test_bad_config_values_are_clear_errors(tmp_path, case, capsys):
    (tmp_path / "garbage.npy").write_bytes(b"\x93NUMPY nonsense")
    (tmp_path / "inbox").mkdir()
    cfg = _site(tmp_path, **CONFIG_CASES.get(case, {}))
    if case == "not_utf8":
        cfg.write_bytes(cfg.read_bytes() + b"\n# caf\xe9\n")
    elif case == "duplicate_key":
        cfg.write_text(cfg.read_text() + "probe:\n  camera: perspective\n")
    elif case == "deep_yaml":
        cfg.write_text("a: " + "[" * 5000 + "]" * 5000 + "\n")
    elif case == "config_is_dir":
        cfg.unlink()
        cfg.mkdir()
    elif case == "missing_inbox":
        (tmp_path / "inbox").rmdir()
    code = main(["-q", "run", str(cfg), "--only", "ingest", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("relume: error:"), err
    assert "Traceback" not in err
