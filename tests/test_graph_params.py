"""The declared stage graph and the one parameter route (issue 13): stage parameter types in
stages/ -> config sections, CLI flags and hashes; reads checked against the declarations."""

import copy
import dataclasses
import inspect
import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline import schema
from pipeline.catalog import Catalog
from pipeline.cli import build_parser
from pipeline.config import load_config
from pipeline.fitting import fit_stack
from pipeline.errors import ConfigError, GraphError, InputError
from pipeline.graph import GRAPH, STAGE_NAMES, declared, run_stages, select
from pipeline.imageio import read_mask, write_image
from pipeline.runners import RunContext, StageParams, WorkItem, params_hash, upstream
from pipeline.workdir import WorkDir
from stages.fit import FitParams
from stages.fit.params import TILE_SIZE
from stages.relight import RenderParams
from stages.smooth import SmoothParams
from stages.video import VideoParams

ROOT = Path(__file__).resolve().parents[1]
SITE = {
    "site": {"name": "t", "latitude_deg": 0.0, "longitude_deg": 0.0},
    "paths": {"inbox": "inbox", "work": "work"},
    "cameras": {"sky": {}, "city": {}},
    "probe": {"camera": "orthographic"},
}


def _config(tmp_path, **sections):
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump({**SITE, **sections}))
    return load_config(path)


@pytest.fixture
def ctx(tmp_path):
    config = _config(tmp_path)
    workdir = WorkDir(config.paths.work)
    workdir.ensure()
    with Catalog.open(workdir.catalog) as catalog:
        yield RunContext(config=config, workdir=workdir, catalog=catalog, run_id=None, progress=False)


def _fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


# -- config sections are the parameter types' fields --------------------------------


@pytest.mark.parametrize("section, extra", [
    (schema.BracketConfig, set()),
    (schema.PairingConfig, set()),
    (schema.ClassifyConfig, set()),
    (schema.SmoothConfig, set()),
    (schema.DetectConfig, set()),
    (schema.FitConfig, set(schema._FitExtra.model_fields)),
    (schema.RenderConfig, {"sequences"}),
    (schema.ExportConfig, {"report", "study"}),
])
def test_config_keys_are_the_dataclass_fields(section, extra):
    assert set(section.model_fields) - extra == _fields(section.param_type)
    assert not extra & _fields(section.param_type)
    # the defaults too: a section left empty gives the dataclass's defaults
    assert section().params() == section.param_type()


def test_study_settings_are_fitparams_fields():
    assert set(schema.StudySetting.model_fields) <= _fields(FitParams)
    with pytest.raises(ValueError, match="split"):
        schema.StudySetting(kernels=3, split="sideways")


@pytest.mark.parametrize("section, old, new, value", [
    ("pairing", "offset_search_s", "search_s", [-300.0, 300.0]),
    ("export", "quality", "crf", 30),
    ("export", "tonemap", "operator", "reinhard"),
])
def test_renamed_keys_are_read_with_a_deprecation_message(tmp_path, caplog, section, old, new, value):
    with caplog.at_level(logging.WARNING, logger="pipeline.config"):
        config = _config(tmp_path, **{section: {old: value}})
    got = getattr(getattr(config, section), new)
    assert (list(got) if isinstance(got, tuple) else got) == value
    assert f"{section}.{old} is deprecated; use {section}.{new}" in caplog.text
    with pytest.raises(ConfigError, match=f"keep {section}.{new} only"):
        _config(tmp_path, **{section: {old: value, new: copy.deepcopy(value)}})  # no YAML alias


def test_the_smooth_model_takes_no_seed_and_old_configs_still_load(tmp_path, caplog):
    assert "seed" not in _fields(SmoothParams)         # the fit is deterministic
    with caplog.at_level(logging.WARNING, logger="pipeline.config"):
        config = _config(tmp_path, fit={"smooth": {"seed": 3, "rank": 7}})
    assert config.fit.smooth.params() == SmoothParams(rank=7)
    assert "fit.smooth.seed is no longer a setting and is ignored" in caplog.text


def test_example_config_uses_no_deprecated_key_and_loads(caplog):
    with caplog.at_level(logging.WARNING, logger="pipeline.config"):
        load_config(ROOT / "configs" / "demo.yaml")
    assert "deprecated" not in caplog.text
    text = (ROOT / "configs" / "site-example.yaml").read_text()
    assert not any(f" {old}:" in text for (_, old) in schema.DEPRECATED_KEYS)
    smooth = yaml.safe_load(text)["fit"]["smooth"]
    assert not any(key in smooth for (section, key) in schema.REMOVED_KEYS if section == ("fit", "smooth"))


# -- CLI flags are the same fields ---------------------------------------------------


def _dests(command: str) -> set[str]:
    parser = build_parser([command])
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    return {a.dest for a in sub._actions}


@pytest.mark.parametrize("command, types", [
    ("fit", (FitParams, SmoothParams)),
    ("render", (RenderParams,)),
    ("export", (VideoParams, RenderParams)),
])
def test_every_parameter_field_has_a_flag(command, types):
    dests = _dests(command)
    for cls in types:
        assert _fields(cls) <= dests, f"relume {command} lacks {_fields(cls) - dests}"


def test_fit_flags_build_the_chosen_models_params():
    from pipeline.commands.fit import _model_flags
    from stages.transport import model_named

    args = build_parser(["fit"]).parse_args(
        ["fit", "--lights", "l", "--images", "i", "--out", "o", "--model", "kernels",
         "--kernels", "7", "--no-refine-positions", "--correction-threshold", "0.1", "--seed", "3"])
    assert _model_flags(args, model_named(args.model)) == FitParams(kernels=7, refine_positions=False,
                                           correction_threshold=0.1, seed=3)
    args = build_parser(["fit"]).parse_args(
        ["fit", "--lights", "l", "--images", "i", "--out", "o", "--lambdas", "0.1", "1",
         "--frame-weighting", "none"])
    assert _model_flags(args, model_named(args.model)) == SmoothParams(lambdas=(0.1, 1.0), frame_weighting="none")
    args = build_parser(["fit"]).parse_args(
        ["fit", "--lights", "l", "--images", "i", "--out", "o", "--seed", "2"])
    with pytest.raises(InputError, match="--seed: not an option of --model smooth"):
        _model_flags(args, model_named(args.model))
    args = build_parser(["fit"]).parse_args(
        ["fit", "--lights", "l", "--images", "i", "--out", "o", "--rank", "4", "--model", "kernels"])
    with pytest.raises(InputError, match="--rank: not an option of --model kernels"):
        _model_flags(args, model_named(args.model))


# -- one tile size, one mask reading --------------------------------------------------


def test_tile_size_defaults_agree():
    example = yaml.safe_load((ROOT / "configs" / "site-example.yaml").read_text())
    args = build_parser(["fit"]).parse_args(["fit", "--lights", "l", "--images", "i", "--out", "o"])
    defaults = {
        "config": schema.FitConfig().tile_size,
        "relume fit --tile": args.tile,
        "fit_stack": inspect.signature(fit_stack).parameters["tile"].default,
        "site-example.yaml": example["fit"]["tile_size"],
    }
    as_edge = {k: v[0] if isinstance(v, tuple) else v for k, v in defaults.items()}
    assert set(as_edge.values()) == {TILE_SIZE}, as_edge


def test_a_mask_is_read_one_way(tmp_path):
    from pipeline.commands import fit as fit_command
    from pipeline.runners import fill, fit

    paint = np.zeros((2, 3), np.float32)
    paint[0, 1] = 0.25  # a faint stroke still counts
    path = write_image(tmp_path / "m.exr", paint)
    assert read_mask(path, (2, 3), "fit.mask").tolist() == [[False, True, False], [False] * 3]
    assert fit_command.read_mask is fit.read_mask is fill.read_mask is read_mask
    with pytest.raises(InputError, match="--mask is 3x2, expected 4x4"):
        read_mask(path, (4, 4), "--mask")


# -- hashes from the parameter types, built once -------------------------------------


def test_a_parameter_change_changes_the_stage_hash(tmp_path):
    base = StageParams.of(_config(tmp_path))
    item = WorkItem(key="k", input_hash="h")
    for section, change, attr in [("pairing", {"step_s": 2.0}, "pair"),
                                  ("export", {"crf": 30}, "video"),
                                  ("render", {"batch_size": 3}, "render"),
                                  ("fit", {"kernels": 9}, "kernels"),
                                  ("classify", {"cone_deg": 4.0}, "classify")]:
        changed = StageParams.of(_config(tmp_path, **{section: change}))
        assert params_hash(getattr(changed, attr), item) != params_hash(getattr(base, attr), item), section


def test_a_cameras_settings_are_its_items_parameters(tmp_path):
    base = StageParams.of(_config(tmp_path))
    sky_changed = StageParams.of(_config(tmp_path, cameras={"sky": {"bracket": {"high": 0.9}},
                                                            "city": {}}))
    for camera, differs in (("sky", True), ("city", False)):
        before = params_hash({"stage": "hdr"}, WorkItem("k", "h", params=base.bracket[camera]))
        after = params_hash({"stage": "hdr"}, WorkItem("k", "h", params=sky_changed.bracket[camera]))
        assert (before != after) is differs


def test_params_are_built_once_per_run(ctx, monkeypatch):
    seen = []
    monkeypatch.setattr("pipeline.runners.ingest.run", lambda c: seen.append(c.params) or
                        __import__("pipeline.runners", fromlist=["StageSummary"]).StageSummary("ingest"))
    built = []
    monkeypatch.setattr(StageParams, "of", classmethod(lambda cls, config: built.append(1)))
    run_stages(ctx, select(only="ingest"))
    assert seen == [ctx.params] and built == []  # the run's copy shares them, none rebuilt


# -- the declared graph ---------------------------------------------------------------


def test_every_stage_is_declared_once_in_dependency_order():
    assert _fields(type(GRAPH[0])) == {"name", "summary", "reads"}   # no field nothing reads
    assert len(set(STAGE_NAMES)) == len(GRAPH)
    for i, stage in enumerate(GRAPH):
        assert set(stage.reads) <= set(STAGE_NAMES[:i]), stage.name
    assert set(declared("fit").reads) >= {"hdr", "fill"}
    assert set(declared("render").reads) >= {"fill", "fit"}
    assert set(declared("export").reads) >= {"hdr", "fill", "render"}
    assert set(declared("pair").reads) >= {"hdr"}


def test_from_and_to_follow_the_dependencies():
    assert [s.name for s in select("fill")] == ["fill", "classify", "pair", "fit", "render", "export"]
    assert [s.name for s in select(stop="pair")] == ["ingest", "hdr", "unwrap", "fill", "classify",
                                                     "pair"]
    assert [s.name for s in select("classify", "fit")] == ["classify", "pair", "fit"]
    with pytest.raises(ConfigError, match="comes after"):
        select("render", "pair")


def test_only_still_needs_its_inputs(ctx):
    with pytest.raises(GraphError, match="fit reads the outputs of hdr, fill, classify, pair"):
        run_stages(ctx, select(only="fit"))
    for stage in ("hdr", "fill", "classify", "pair"):
        ctx.catalog.record_stage(stage, "x", "done", input_hash="h", params_hash="p")
    run_stages(ctx, select(only="fit"))  # inputs recorded: runs (nothing usable to fit yet)


def test_a_read_of_an_undeclared_stage_is_an_error(ctx):
    ctx.catalog.record_stage("hdr", "x", "done", input_hash="h", params_hash="p")
    running = dataclasses.replace(ctx, stage="render")
    assert upstream(dataclasses.replace(ctx, stage="fit"), "hdr").keys() == {"x"}
    with pytest.raises(GraphError, match="stage render read the records of hdr"):
        upstream(running, "hdr")
    assert upstream(ctx, "hdr").keys() == {"x"}  # outside a stage (status, report): any record
