"""A fit's sky tables on disk (pipeline.disktables) against the same tables in memory
(stages.tables.MemoryTables): the frames land in the same places for every frame axis and
slot order, also when the move runs in many steps; whole tables pickle as their path (a
Dask worker maps the file itself), views as their values; a table's pages leave the
process's resident set when released and its values stay; bad frames are refused by name."""

import pickle

import numpy as np
import pytest

from pipeline import disktables
from pipeline.disktables import DiskTables, MappedTable
from stages.errors import InputError
from stages.tables import MEMORY


def _frames(rng, n, shape):
    return [rng.standard_normal(shape).astype(np.float32) for _ in range(n)]


@pytest.mark.parametrize("axis", [0, 1, 2, 3])
@pytest.mark.parametrize("move_bytes", [64 * 2 ** 20, 100])
def test_frames_on_disk_equal_the_table_in_memory(tmp_path, rng, monkeypatch, axis, move_bytes):
    monkeypatch.setattr(disktables, "MOVE_BYTES", move_bytes)   # 100: one row per step
    shape, n = (5, 7, 3), 9
    frames = _frames(rng, n, shape)
    slots = rng.permutation(n)
    want = MEMORY.frames("t", iter(frames), n, shape, axis, np.float32, slots)
    got = DiskTables(tmp_path / "tables").frames("t", iter(frames), n, shape, axis, np.float32, slots)
    assert isinstance(got, MappedTable) and not got.flags.writeable
    assert got.shape == want.shape == shape[:axis] + (n,) + shape[axis:]
    np.testing.assert_array_equal(got, want)
    i = 4
    np.testing.assert_array_equal(np.take(got, slots[i], axis=axis), frames[i])  # independent of MEMORY
    assert sorted(p.name for p in (tmp_path / "tables").iterdir()) == ["t.npy"]   # no spill left


def test_rows_on_disk_and_the_folder_removed(tmp_path, rng):
    rows = [rng.random((4, 6)) for _ in range(3)]
    space = DiskTables(tmp_path / "tables")
    got = space.rows("r", iter(rows), (3, 4, 6), np.float64)
    np.testing.assert_array_equal(got, np.stack(rows))
    space.remove()
    assert not (tmp_path / "tables").exists()
    np.testing.assert_array_equal(got, np.stack(rows))   # an open map outlives the file's name


def test_whole_tables_pickle_as_their_path_and_views_as_values(tmp_path, rng):
    frames = _frames(rng, 50, (64, 64))
    table = DiskTables(tmp_path / "tables").frames("big", iter(frames), 50, (64, 64), 2, np.float32)
    whole = pickle.dumps(table)
    assert len(whole) < 1000 < table.nbytes
    np.testing.assert_array_equal(pickle.loads(whole), table)
    view = table[3:5]
    again = pickle.loads(pickle.dumps(view))
    assert type(again) is np.ndarray
    np.testing.assert_array_equal(again, view)


def _resident_kib(path) -> int:
    """This process's resident KiB of the mappings of ``path`` (/proc/self/smaps)."""
    total, inside = 0, False
    with open("/proc/self/smaps") as fh:
        for line in fh:
            fields = line.split()
            if "-" in fields[0] and len(fields) >= 5 and ":" in fields[3]:
                inside = len(fields) > 5 and fields[5] == str(path)
            elif inside and fields[0] == "Rss:":
                total += int(fields[1])
    return total


def test_released_tables_leave_the_resident_set_and_keep_their_values(tmp_path, rng):
    frames = _frames(rng, 40, (128, 64))          # 1.25 MiB
    table = DiskTables(tmp_path / "tables").frames("t", iter(frames), 40, (128, 64), 2, np.float32)
    want = np.array(table)                           # touches every page
    assert _resident_kib(table.filename) >= 1000
    assert disktables.release_resident() >= 1
    assert _resident_kib(table.filename) < 100
    np.testing.assert_array_equal(table, want)       # mapped again from the page cache


def test_empty_tables_and_bad_frames(tmp_path, rng):
    space = DiskTables(tmp_path / "tables")
    assert space.frames("none", iter([]), 0, (4, 3), 1, np.float32).shape == (4, 0, 3)
    with pytest.raises(InputError, match=r"short\[1\]: expected shape \(4, 3\)"):
        space.frames("short", iter([np.zeros((4, 3)), np.zeros((4, 2))]), 2, (4, 3), 0, np.float32)
    with pytest.raises(InputError, match="few: 1 given, expected 2"):
        space.frames("few", iter([np.zeros((4, 3))]), 2, (4, 3), 0, np.float32)
    with pytest.raises(InputError, match="permutation"):
        space.frames("slots", iter([np.zeros(2)] * 2), 2, (2,), 0, np.float32, np.array([0, 0]))
