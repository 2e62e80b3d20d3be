"""CLI habits (issue 12 item 4): global options anywhere, -q, --version, --json, help style,
lazy imports, Ctrl-C recorded as an interrupted run, logging through tqdm."""

import argparse
import json
import logging
import os
import re
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.catalog import Catalog
from pipeline.cli import build_parser, main
from pipeline.imageio import write_image
from pipeline.logs import ConsoleHandler

REPO = Path(__file__).resolve().parents[1]
#: Modules ``relume --help`` must not import (each costs start-up time).
HEAVY_MODULES = ("numba", "scipy", "matplotlib", "dask", "distributed", "cv2", "OpenImageIO", "av",
                 "numpy", "pydantic")
#: Help-text markup that belongs in docstrings, not on a terminal.
MARKUP = re.compile(r":(func|class|mod|meth|data|attr):|``|\(default: None\)|\(default: False\)")
OLD = time.time() - 3600  # an mtime well past any settle time


def _site(tmp_path: Path) -> Path:
    """A site config whose inbox holds one tiny sky and one tiny city capture."""
    data = {
        "site": {"name": "t", "latitude_deg": 47.0, "longitude_deg": 8.0},
        "paths": {"inbox": "inbox", "work": "work"},
        "cameras": {"sky": {"patterns": ["*.exr"]}, "city": {"patterns": ["*.exr"]}},
        "probe": {"camera": "orthographic"},
        "ingest": {"settle": "1s", "lock_timeout": "30s"},
    }
    for value, camera in enumerate(("sky", "city")):
        path = write_image(tmp_path / "inbox" / camera / f"{camera}_0.exr",
                           np.full((4, 6, 3), 0.5 + value, np.float32),
                           attributes={"DateTime": "2026:06:20 12:00:00"})
        os.utime(path, (OLD, OLD))
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _parsers(parser: argparse.ArgumentParser, name: str = "relume"):
    """Every parser below ``parser`` (subcommands and theirs), with its command line."""
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, child in action.choices.items():
                yield from _parsers(child, f"{name} {sub}")


def test_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"relume {version('relume')}"


@pytest.mark.parametrize("argv", [["-q", "status", "x.yaml"], ["status", "x.yaml", "-q"],
                                  ["status", "-q", "x.yaml"]])
def test_global_options_before_or_after_the_subcommand(argv):
    args = build_parser(["status"]).parse_args(argv)
    assert args.quiet and not args.verbose and not args.debug


def test_global_options_reach_nested_subcommands():
    args = build_parser(["bench"]).parse_args(["bench", "cli", "--debug", "-v"])
    assert args.debug and args.verbose and not args.quiet
    assert not build_parser(["bench"]).parse_args(["bench", "cli"]).quiet


def test_quiet_and_verbose_together_are_refused(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["-q", "status", "x.yaml", "-v"])
    assert exit_.value.code == 2 and "give one of them" in capsys.readouterr().err


def test_every_help_text_is_plain_argparse():
    for name, parser in _parsers(build_parser()):
        assert parser.formatter_class is argparse.HelpFormatter, name
        bad = [line for line in parser.format_help().splitlines() if MARKUP.search(line)]
        assert not bad, f"{name}: {bad}"


def test_top_level_help_imports_no_heavy_module():
    code = ("import sys\nfrom pipeline.cli import main\ntry:\n    main(['--help'])\n"
            "except SystemExit:\n    pass\n"
            f"print(sorted(m for m in {HEAVY_MODULES!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO))).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_quiet_run_prints_nothing_and_the_log_keeps_the_summary(tmp_path, capsys):
    config = _site(tmp_path)
    assert main(["-q", "run", str(config), "--only", "ingest"]) == 0
    captured = capsys.readouterr()
    assert captured.out == ""
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as catalog:
        run = catalog.runs(limit=1)[0]
    assert run["status"] == "done"
    assert "ingest: 2 done" in Path(run["log_path"]).read_text()
    assert main(["run", str(config), "--only", "ingest"]) == 0  # not quiet: the summary on stdout
    out = capsys.readouterr().out
    assert "ingest: 0 done" in out and "log: " in out


def test_run_and_status_json_parse(tmp_path, capsys):
    config = _site(tmp_path)
    assert main(["run", str(config), "--only", "ingest", "--json"]) == 0
    run = json.loads(capsys.readouterr().out)
    assert run["stages"][0]["stage"] == "ingest" and run["stages"][0]["done"] == 2
    assert run["failed"] == 0 and Path(run["log"]).is_file()
    assert main(["status", str(config), "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert {cam: c["count"] for cam, c in status["captures"].items()} == {"city": 1, "sky": 1}
    assert status["recent_runs"][0]["id"] == run["run_id"]
    assert status["recent_runs"][0]["status"] == "done"
    assert status["field"] is None and status["stages"]["ingest"]["done"] == 2


def test_outputs_that_were_not_written_are_not_printed(tmp_path, capsys):
    config = _site(tmp_path)
    assert main(["run", str(config), "--json"]) == 0  # no usable pair: no field, nothing to export
    outputs = json.loads(capsys.readouterr().out)["outputs"]
    assert all(Path(p).exists() for p in outputs.values())
    assert "report" not in outputs  # nothing to export: no report was written


def test_ctrl_c_in_a_stage_is_recorded_as_interrupted(tmp_path, capsys, monkeypatch):
    config = _site(tmp_path)

    def interrupted(ctx):
        raise KeyboardInterrupt

    monkeypatch.setattr("pipeline.runners.ingest.run", interrupted)
    assert main(["-q", "run", str(config), "--only", "ingest"]) == 130
    captured = capsys.readouterr()
    assert captured.err.strip().splitlines() == ["relume: interrupted"] and captured.out == ""
    with Catalog.open(tmp_path / "work" / "catalog.sqlite") as catalog:
        run = catalog.runs(limit=1)[0]
    assert run["status"] == "interrupted" and run["message"] is None


def test_log_lines_go_through_tqdm_write(monkeypatch):
    written = []
    monkeypatch.setattr("tqdm.tqdm.write", classmethod(lambda cls, s, file=None, **kw:
                                                        written.append((s, file))))
    handler = ConsoleHandler()
    logger = logging.getLogger("relume.test_tqdm")
    logger.addHandler(handler)
    monkeypatch.setattr(logger, "propagate", False)
    try:
        logger.warning("above the bars")
        logger.warning("file only", extra={"console": False})
    finally:
        logger.removeHandler(handler)
    assert written == [("above the bars", sys.stderr)]


def _option_helps(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Each option string of ``parser`` -> its help text (as written, before formatting)."""
    return {action.option_strings[0]: action.help or "" for action in parser._actions
            if action.option_strings and action.help != argparse.SUPPRESS}


def test_every_fit_option_has_its_own_help_and_off_switches_say_so():
    """Issue 20: --cell-rows/--cell-cols shared one text; --no-spatial-correction described
    what it turns off as if it turned it on."""
    for name, parser in _parsers(build_parser(["fit", "render", "export"])):
        helps = _option_helps(parser)
        texts = [h for h in helps.values() if h]
        shared = sorted({h for h in texts if texts.count(h) > 1})
        assert not shared, f"{name}: options share a help text: {shared}"
        for option, text in helps.items():
            if option.startswith("--no-") and name.endswith("fit"):
                assert text.startswith("turn off (on by default): "), (name, option, text)
    fit = dict(_parsers(build_parser(["fit"])))["relume fit"]
    helps = _option_helps(fit)
    assert "latitude" in helps["--cell-rows"] and "longitude" not in helps["--cell-rows"]
    assert "longitude" in helps["--cell-cols"] and "latitude" not in helps["--cell-cols"]


def test_a_missing_inbox_is_reported_before_the_work_folder_is_made(tmp_path, capsys):
    """Issue 20: the error came only after the work skeleton and a run record existed."""
    config = _site(tmp_path)
    data = yaml.safe_load(config.read_text())
    data["paths"]["inbox"] = "no-such-inbox"
    config.write_text(yaml.safe_dump(data))
    assert main(["run", str(config)]) == 1
    err = capsys.readouterr().err
    assert "paths.inbox" in err and "no-such-inbox" in err and "not a folder" in err
    assert not (tmp_path / "work").exists()
