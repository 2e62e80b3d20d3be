"""Issue 18 items 2-5: config values the stages cannot do, YAML bombs, work folders that
cannot be, folders that would write into or read outside the inbox, Ctrl-C at start-up.

Each goes through :func:`pipeline.cli.main` (Ctrl-C: the real CLI in a subprocess) and
must end in one ``relume: error:`` message naming the key or file, exit 1, no traceback.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.cli import EXIT_INTERRUPTED, main
from tests.test_bad_inputs import _site

#: case -> (config overrides, text the error must hold)
VALUE_CASES = {
    "bootstrap_1e12": ({"pairing.n_bootstrap": 1e12}, "pairing.n_bootstrap"),
    "bootstrap_1e6": ({"pairing.n_bootstrap": 10**6}, "pairing.n_bootstrap"),
    "search_steps": ({"pairing.step_s": 1e-6}, "pairing.step_s"),
    "radius_1e30": ({"probe.sphere": {"centre_x": 10, "centre_y": 10, "radius": 1e30}}, "radius"),
    "centre_1e6": ({"probe.sphere": {"centre_x": 1e6, "centre_y": 10, "radius": 5}}, "centre_x"),
    "kernels_huge": ({"fit.kernels": 10**7}, "fit.kernels"),
    "cells_huge": ({"fit.smooth": {"cell_rows": 10**6}}, "cell_rows"),
    "workers_huge": ({"fit.workers": 10**5}, "fit.workers"),
    "batch_huge": ({"render.batch_size": 10**6}, "render.batch_size"),
    "max_frames_huge": ({"probe.detect": {"max_frames": 10**8}}, "max_frames"),
    "time_pattern_bad": ({"cameras.sky": {"filename_time_pattern": "sky_%Q"}}, "filename_time_pattern"),
    "time_pattern_no_date": ({"cameras.sky": {"filename_time_pattern": "sky_%H%M"}},
                             "filename_time_pattern"),
    "pattern_jpg": ({"cameras.city": {"patterns": ["*.jpg"]}}, "cameras.city.patterns"),
    "pattern_slash": ({"cameras.city": {"patterns": ["sub/*.exr"]}}, "cameras.city.patterns"),
    "folder_updir": ({"cameras.sky": {"folder": "../../.."}}, "cameras.sky.folder"),
    "folder_outside": ({"cameras.city": {"folder": "/tmp"}}, "cameras.city.folder"),
    "work_is_inbox": ({"paths.work": "inbox"}, "paths.work"),
    "work_in_inbox": ({"paths.work": "inbox/work"}, "paths.work"),
}


def _fails_clearly(args: list[str], capsys, expected: str) -> str:
    code = main(["-q", *args])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("relume: error:"), err
    assert "Traceback" not in err and expected in err, err
    return err


@pytest.mark.parametrize("case", sorted(VALUE_CASES))
def test_values_beyond_what_a_stage_can_do_are_refused(tmp_path, case, capsys):
    (tmp_path / "inbox").mkdir()
    overrides, expected = VALUE_CASES[case]
    cfg = _site(tmp_path, **overrides)
    _fails_clearly(["run", str(cfg), "--only", "ingest", "--no-progress"], capsys, expected)


@pytest.mark.parametrize("case", ["alias_bomb", "int_5001_digits", "float_5001_digits"])
def test_yaml_bombs_are_refused_naming_the_file(tmp_path, case, capsys):
    (tmp_path / "inbox").mkdir()
    cfg = _site(tmp_path)
    if case == "alias_bomb":  # billion laughs: 9 levels of 10 aliases each
        lines = ['l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
        lines += [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 10)}]" for i in range(1, 10)]
        cfg.write_text(cfg.read_text() + "\n".join(lines) + "\n")
        expected = "aliases"
    else:
        digits = "7" * 5001 if case.startswith("int") else "7." + "7" * 5000
        cfg.write_text(cfg.read_text().replace("latitude_deg: 47.0", f"latitude_deg: {digits}"))
        expected = "5001 characters" if case.startswith("int") else "5002 characters"
    start = time.monotonic()
    err = _fails_clearly(["run", str(cfg), "--only", "ingest", "--no-progress"], capsys, expected)
    assert str(cfg) in err and time.monotonic() - start < 10


def _work_in_the_way(tmp_path: Path, case: str) -> dict:
    """Make the work folder impossible in the way ``case`` says; the config overrides for it."""
    work = tmp_path / "work"
    if case == "proc":
        return {"paths.work": "/proc/relume-work"}
    if case == "loop":
        (tmp_path / "loop_a").symlink_to(tmp_path / "loop_b")
        (tmp_path / "loop_b").symlink_to(tmp_path / "loop_a")
        return {"paths.work": "loop_a"}
    if case == "file":
        work.write_text("not a folder")
    else:  # locks or logs: a file where the folder goes
        work.mkdir()
        (work / case).write_text("not a folder")
    return {}


@pytest.mark.parametrize("case", ["proc", "loop", "file", "locks", "logs"])
def test_impossible_work_folders_are_one_line_errors(tmp_path, case, capsys):
    (tmp_path / "inbox").mkdir()
    cfg = _site(tmp_path, **_work_in_the_way(tmp_path, case))
    err = _fails_clearly(["run", str(cfg), "--only", "ingest", "--no-progress"], capsys, "work")
    assert len(err.strip().splitlines()) <= 2, err  # the message, and the key's line if a config error


@pytest.mark.parametrize("case", ["loop", "not_utf8"])
def test_unusable_config_paths_are_one_line_errors(tmp_path, case, capsys):
    (tmp_path / "inbox").mkdir()
    cfg = _site(tmp_path)
    if case == "loop":
        (tmp_path / "a.yaml").symlink_to(tmp_path / "b.yaml")
        (tmp_path / "b.yaml").symlink_to(tmp_path / "a.yaml")
        path, expected = str(tmp_path / "a.yaml"), "symlink loop"
    else:
        path = os.fsdecode(os.fsencode(tmp_path) + b"/caf\xe9.yaml")
        os.rename(cfg, path)
        expected = "not UTF-8"
    err = _fails_clearly(["run", path, "--only", "ingest", "--no-progress"], capsys, expected)
    assert len(err.strip().splitlines()) == 1, err


def _children(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/task/{pid}/children").read_text().split()


def test_ctrl_c_while_the_background_compile_starts_prints_no_traceback(tmp_path):
    """A terminal's Ctrl-C goes to the whole foreground process group: sent the moment the
    background compile's child exists (it is still importing numba), only one line is printed.
    The inbox holds files that are not images, so the run is still ingesting (rejecting them
    one by one) when the signal arrives, however fast the machine: an empty inbox's run can
    end before it."""
    city = tmp_path / "inbox" / "city"
    city.mkdir(parents=True)
    for i in range(2000):
        (city / f"junk{i:04d}.exr").write_bytes(b"not an image")
    cfg = _site(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    # as from a terminal: SIGINT at its default even when this test runs where it is ignored
    # (a non-interactive shell's background job), which the child would otherwise inherit
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "run", str(cfg), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while not _children(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == EXIT_INTERRUPTED, err
    assert "Traceback" not in err + out and "relume: interrupted" in err, err
