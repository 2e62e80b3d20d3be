"""pipeline.atomic: a set of files or a folder appears whole or not at all."""

import pytest

from pipeline.atomic import atomic_directory, atomic_paths, atomic_write_text
from pipeline.workdir import WorkDir


def test_atomic_paths_rename_in_order_and_remove_everything_on_failure(tmp_path):
    dests = [tmp_path / "a.tif", tmp_path / "b.json"]
    with atomic_paths(dests) as temps:
        for t in temps:
            t.write_text(t.name)
        assert not any(d.exists() for d in dests)
    assert [d.read_text() for d in dests] == [t.name for t in temps]

    again = [tmp_path / "c.tif", tmp_path / "d.json"]
    with pytest.raises(RuntimeError):
        with atomic_paths(again) as temps:
            temps[0].write_text("x")
            raise RuntimeError("killed mid-write")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.tif", "b.json"]


def test_atomic_directory_replaces_a_folder_whole(tmp_path):
    dest = tmp_path / "store"
    atomic_write_text(dest / "old.txt", "old")
    with atomic_directory(dest) as tmp:
        tmp.mkdir()
        (tmp / "new.txt").write_text("new")
        assert (dest / "old.txt").exists()
    assert [p.name for p in dest.iterdir()] == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]

    with pytest.raises(RuntimeError):
        with atomic_directory(dest) as tmp:
            tmp.mkdir()
            raise RuntimeError("killed mid-write")
    assert [p.name for p in dest.iterdir()] == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_a_killed_writers_temporaries_are_what_the_workdir_removes(tmp_path):
    work = WorkDir(tmp_path)
    work.ensure()
    left = []
    with pytest.raises(KeyboardInterrupt):  # the temporaries exist while the writers run
        with atomic_paths([work.export / "x.mp4"]) as (tmp,), \
                atomic_directory(work.field_dir / "f.relume") as folder:
            tmp.write_text("half")
            folder.mkdir()
            left = [tmp, folder]
            assert work.remove_stale_temporaries() == 2
            assert not any(p.exists() for p in left)
            raise KeyboardInterrupt
    assert left and list(work.export.iterdir()) == [] and list(work.field_dir.iterdir()) == []
