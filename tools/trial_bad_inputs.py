"""A small reliability trial of issue 18's kind: one bad item at a time in a tiny demo site.

Each case copies a clean demo inbox (tests/tiny_site.py) into a fresh site, adds or damages
one thing (a capture file, its metadata, a sidecar, a file name, the config), runs
``relume run CONFIG --to pair`` in a subprocess and reports what a user would see:

- ``hang``: no exit within :data:`LIMIT_S` seconds;
- ``traceback``: a Python traceback, or a logging error, on stderr (without ``--debug``);
- ``unnamed``: the run stopped (exit 1) without naming the damaged file (a config case: the
  config or the key), or an item failed or a file was rejected without its name;
- ``lost``: fewer captures catalogued than the clean inbox's (a good item lost);
- ``ok``: one clear line naming the file, the rest of the batch done.

Usage: PYTHONPATH=. python tools/trial_bad_inputs.py [CASE ...]   (all cases without one;
about 10 s a case on one core after numba's first compile). Each case is also a test
(tests/test_bad_captures.py, test_bad_configs.py, test_catalog.py); the tampered field
stores have their own (tests/test_bad_stores.py).
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from pipeline.errors import display_text  # noqa: E402
from tiny_site import site_config, write_inbox  # noqa: E402

LIMIT_S = 120
#: Bytes that are not UTF-8 (a lone continuation byte and a byte UTF-8 never uses).
NOT_UTF8 = b"\x80\xfe"


def _first(inbox: Path, pattern: str) -> Path:
    return sorted(inbox.rglob(pattern))[0]


def _patch(path: Path, old: bytes, new: bytes) -> Path:
    """Replace every ``old`` (there must be one) by ``new`` in ``path``."""
    data = path.read_bytes()
    assert old in data, (path, old)
    path.write_bytes(data.replace(old, new))
    return path


def _time_attribute(path: Path) -> Path:
    """Damage the ``DateTime`` metadata of an EXR or TIFF capture to non-UTF-8 bytes."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    stamp = inp.spec().getattribute("DateTime").encode()
    inp.close()
    return _patch(path, stamp, stamp[:-2] + NOT_UTF8)


def _city_copy(inbox: Path, name: bytes, channels: tuple[str, ...] = ("R", "G", "B")) -> Path:
    """A copy of a city frame ten minutes later (a time no other frame has) under ``name``."""
    from datetime import datetime, timedelta

    from pipeline.imageio import read_image, write_image

    src = _first(inbox, "city_*.exr")
    pixels, info = read_image(src)
    later = datetime.strptime(info.attributes["DateTime"], "%Y:%m:%d %H:%M:%S") + timedelta(minutes=10)
    written = write_image(src.with_name("copy.exr"), pixels[..., :len(channels)] * 0.9, channels=channels,
                          attributes={"DateTime": later.strftime("%Y:%m:%d %H:%M:%S")})
    dest = Path(os.fsdecode(os.fsencode(src.parent) + b"/" + name))
    os.rename(written, dest)  # OpenImageIO cannot open a name that is not UTF-8
    return dest


def _channel_not_utf8(inbox: Path) -> Path:
    """A city frame whose third channel's name is not UTF-8 (so it has no B)."""
    return _patch(_city_copy(inbox, b"city_channels.exr", ("R", "G", "QQQQQQQQ")), b"QQQQQQQQ",
                  b"QQQQQQ" + NOT_UTF8)


def _sidecar_text(inbox: Path, old: bytes, new: bytes) -> Path:
    return _patch(_first(inbox, "*.bracket.json"), old, new)


#: name -> damage(inbox, config) returning the damaged file (the one messages must name).
CASES: dict[str, Callable[[Path, Path], Path]] = {
    "exr DateTime not UTF-8": lambda inbox, cfg: _time_attribute(_first(inbox, "city_*.exr")),
    "tiff DateTime not UTF-8": lambda inbox, cfg: _time_attribute(_first(inbox, "sky_*_e0.tif")),
    "exr channel name not UTF-8": lambda inbox, cfg: _channel_not_utf8(inbox),
    "sidecar bytes not UTF-8": lambda inbox, cfg: _sidecar_text(inbox, b'"demo-sky"',
                                                                b'"demo-' + NOT_UTF8 + b'y"'),
    "sidecar lone surrogate in a frame name": lambda inbox, cfg: _sidecar_text(
        inbox, b'_e0.tif"', b'\\udcff"'),
    "sidecar lone surrogate in the camera": lambda inbox, cfg: _sidecar_text(
        inbox, b'"camera": "sky"', b'"camera": "\\udcff"'),
    "capture name not UTF-8": lambda inbox, cfg: _city_copy(inbox, b"city_" + NOT_UTF8 + b".exr"),
    "config bytes not UTF-8": lambda inbox, cfg: _patch(cfg, b"demo: null", b"demo: n" + NOT_UTF8 + b"l"),
    "config n_bootstrap 1e12": lambda inbox, cfg: _patch(cfg, b"n_bootstrap: 5", b"n_bootstrap: 1.0e+12"),
    "config radius 1e30": lambda inbox, cfg: _patch(cfg, b"radius: 21.6", b"radius: 1.0e+30"),
    "config alias bomb": lambda inbox, cfg: _config_text(cfg, "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi")),
        "a: &a [x, x, x, x, x, x, x, x, x]\n"),
    "config work is the inbox": lambda inbox, cfg: _patch(cfg, b"work: work", b"work: inbox"),
}


def _config_text(cfg: Path, text: str, first: str) -> Path:
    """Append YAML ``first`` then ``text`` to the config (unknown keys after a bomb)."""
    cfg.write_text(cfg.read_text() + first + text)
    return cfg


def run_case(name: str, root: Path, inbox: Path, clean: int) -> str:
    """Run one case in ``root``; its verdict and the run's last stderr line."""
    folder = root / f"case{sorted(CASES).index(name)}"
    folder.mkdir()
    cfg = site_config(folder, inbox)
    damaged = CASES[name](folder / "inbox", cfg)
    cmd = [sys.executable, "-m", "pipeline.cli", "run", str(cfg), "--to", "pair", "--no-progress"]
    try:
        proc = subprocess.run(cmd, capture_output=True, timeout=LIMIT_S, cwd=REPO,
                              env=dict(os.environ, PYTHONPATH=str(REPO)))
    except subprocess.TimeoutExpired:
        return "hang"
    err = proc.stderr.decode("utf-8", "backslashreplace")
    last = err.strip().splitlines()[-1] if err.strip() else ""
    if "Traceback" in err or "Logging error" in err:
        return f"traceback: {last}"
    shown = display_text(damaged.name)
    reasons = _reasons(folder / "work" / "catalog.sqlite")
    if proc.returncode not in (0, 1) or (proc.returncode == 1 and shown not in err) or any(
            shown not in r for r in reasons):
        return f"unnamed (rc {proc.returncode}): {last} {reasons}"
    original = damaged.is_relative_to(folder / "inbox") and (inbox / damaged.relative_to(folder / "inbox")).exists()
    kept = clean - original  # a damaged original is rejected, a good one kept
    if proc.returncode == 0 and _captures(folder / "work" / "catalog.sqlite") < kept:
        return "lost"
    return f"ok (rc {proc.returncode}): {(reasons or [last])[0]}"


def _reasons(catalog: Path) -> list[str]:
    if not catalog.exists():
        return []
    with sqlite3.connect(catalog) as con:
        failed = [r for (r,) in con.execute("SELECT reason FROM stage_status WHERE status = 'failed'")]
        rejected = [f"{path}: {note}" for path, note in con.execute(
            "SELECT path, note FROM seen_files WHERE note LIKE 'rejected%'")]
    return failed + rejected


def _captures(catalog: Path) -> int:
    with sqlite3.connect(catalog) as con:
        return con.execute("SELECT COUNT(*) FROM captures").fetchone()[0]


def main(names: list[str]) -> int:
    names = names or list(CASES)
    with tempfile.TemporaryDirectory(prefix="relume-trial-") as tmp:
        root = Path(tmp)
        inbox = write_inbox(root / "inbox")
        clean = sum(1 for _ in inbox.rglob("city_*.exr")) + sum(1 for _ in inbox.rglob("*.bracket.json"))
        bad = 0
        for name in names:
            verdict = run_case(name, root, inbox, clean)
            bad += not verdict.startswith("ok")
            print(f"{name}: {verdict}", flush=True)
    print(f"{len(names) - bad} of {len(names)} cases ok")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
