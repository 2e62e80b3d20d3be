"""The generic runner contract, the stage graph selection and the pipeline lock."""

import errno

import pytest
import yaml

from pipeline.catalog import Catalog
from pipeline.config import load_config
from pipeline.errors import ConfigError
from pipeline.graph import STAGE_NAMES, select
from pipeline.locks import LockBusy, exclusive_lock
from pipeline.runners import ItemResult, RunContext, WorkItem, run_items
from pipeline.atomic import atomic_write_bytes
from pipeline.workdir import WorkDir
from stages.errors import RelumeError

SITE = {
    "site": {"name": "t", "latitude_deg": 0.0, "longitude_deg": 0.0},
    "paths": {"inbox": "inbox", "work": "work"},
    "cameras": {"sky": {}, "city": {}},
    "probe": {"camera": "orthographic"},
}


@pytest.fixture
def ctx(tmp_path):
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(SITE))
    config = load_config(path)
    workdir = WorkDir(config.paths.work)
    workdir.ensure()
    with Catalog.open(workdir.catalog) as catalog:
        yield RunContext(config=config, workdir=workdir, catalog=catalog, run_id=None, progress=False)


class Doubler:
    """A toy stage: writes 2 x the item's number to a file; fails on negative numbers."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.calls = []

    def __call__(self, item: WorkItem) -> ItemResult:
        self.calls.append(item.key)
        if item.payload < 0:
            raise ValueError(f"negative input {item.payload}")
        path = atomic_write_bytes(self.ctx.workdir.root / "toy" / f"{item.key}.txt",
                                  str(2 * item.payload).encode())
        return ItemResult(output_path=path, values={"double": 2 * item.payload})


def _items(values):
    return [WorkItem(key=f"i{k}", input_hash=f"h{v}", payload=v) for k, v in enumerate(values)]


def test_rerun_skips_unchanged_items_and_redoes_changed_ones(ctx):
    stage = Doubler(ctx)
    first = run_items(ctx, "toy", _items([1, 2, 3]), {"p": 1}, stage)
    assert (first.done, first.unchanged) == (3, 0)
    again = run_items(ctx, "toy", _items([1, 2, 3]), {"p": 1}, stage)
    assert (again.done, again.unchanged) == (0, 3)
    changed = run_items(ctx, "toy", _items([1, 5, 3]), {"p": 1}, stage)
    assert (changed.done, changed.unchanged) == (1, 2)
    assert stage.calls == ["i0", "i1", "i2", "i1"]
    assert ctx.catalog.stage_record("toy", "i1").values["double"] == 10
    assert (ctx.workdir.root / "toy" / "i1.txt").read_text() == "10"


def test_parameter_change_redoes_every_item(ctx):
    stage = Doubler(ctx)
    run_items(ctx, "toy", _items([1, 2]), {"threshold": 0.1}, stage)
    summary = run_items(ctx, "toy", _items([1, 2]), {"threshold": 0.2}, stage)
    assert summary.done == 2


def test_failed_item_is_recorded_and_the_batch_goes_on(ctx):
    stage = Doubler(ctx)
    summary = run_items(ctx, "toy", _items([1, -1, 3]), {}, stage)
    assert (summary.done, summary.failed) == (2, 1)
    rec = ctx.catalog.stage_record("toy", "i1")
    assert rec.status == "failed" and "negative input -1" in rec.reason
    # unchanged failures stand until --retry-failed
    assert run_items(ctx, "toy", _items([1, -1, 3]), {}, stage).failed == 0
    ctx.retry_failed = True
    assert run_items(ctx, "toy", _items([1, -1, 3]), {}, stage).failed == 1


def test_force_and_missing_output_redo_items(ctx):
    stage = Doubler(ctx)
    run_items(ctx, "toy", _items([1, 2]), {}, stage)
    (ctx.workdir.root / "toy" / "i0.txt").unlink()
    assert run_items(ctx, "toy", _items([1, 2]), {}, stage).done == 1
    ctx.force = True
    assert run_items(ctx, "toy", _items([1, 2]), {}, stage).done == 2


def test_commit_rows_are_written_with_the_status(ctx):
    def process(item):
        def commit():
            ctx.catalog.mark_seen("/in/x.exr", 1, 1, item.key, "new")
            raise RuntimeError("catalog write failed")
        return ItemResult(commit=commit)

    with pytest.raises(RuntimeError):
        run_items(ctx, "toy", _items([1]), {}, process)
    assert ctx.catalog.seen_file("/in/x.exr") is None and ctx.catalog.stage_record("toy", "i0") is None


def test_select_from_to_only():
    assert [s.name for s in select()] == list(STAGE_NAMES)
    assert [s.name for s in select("unwrap", "classify")] == ["unwrap", "fill", "classify"]
    assert [s.name for s in select(only="pair")] == ["pair"]
    with pytest.raises(ConfigError, match="comes after"):
        select("fit", "hdr")
    with pytest.raises(ConfigError, match="unknown stage"):
        select("fitt")
    with pytest.raises(ConfigError, match="--only"):
        select("hdr", only="fit")


def test_lock_excludes_a_second_holder(tmp_path):
    lock = tmp_path / "locks" / "pipeline.lock"
    with exclusive_lock(lock, 0.0):
        with pytest.raises(LockBusy, match="held by another relume process"), \
                exclusive_lock(lock, 0.2):
            pass
    with exclusive_lock(lock, 0.0):
        pass


def test_full_disk_stops_the_run_instead_of_failing_items(ctx):
    def process(item):
        raise OSError(errno.ENOSPC, "No space left on device", str(ctx.workdir.root / "x.exr"))

    with pytest.raises(RelumeError, match="No space left on device"):
        run_items(ctx, "toy", _items([1, 2]), {}, process)
    assert ctx.catalog.stage_record("toy", "i0") is None  # nothing recorded: a rerun retries
