"""The training stack on disk (pipeline.trainstack): what goes in comes out bit for bit,
frames are appended or rewritten by digest, a killed sync is completed by the next one,
and a corrupt, truncated or deleted chunk is refused by name."""

import numpy as np
import pytest

from pipeline.errors import RelumeError, StackError
from pipeline.trainstack import (MAX_FRAMES_PER_CHUNK, WRITE_BUFFER_BYTES, StackSource,
                                 TrainingStack, frames_per_chunk)

H, W, MAP_H, CHUNK = 40, 50, 8, 16
FRAMES = 21  # more than one chunk of frames, the last one partial


def _frames(seed: int, n: int = FRAMES) -> dict[str, tuple]:
    rng = np.random.default_rng(seed)
    return {f"k{i:02d}": (rng.random((MAP_H, 2 * MAP_H, 3), dtype=np.float32),
                          rng.random((H, W, 3), dtype=np.float32) * 100,
                          rng.random((H, W)) > 0.98) for i in range(n)}


def _sources(data: dict, tag: str = "v1") -> list[StackSource]:
    return [StackSource(k, f"{tag}:{k}") for k in data]


@pytest.fixture
def filled(tmp_path):
    data = _frames(1)
    stack = TrainingStack.open_for(tmp_path / "s.stack", H, W, MAP_H, CHUNK)
    report = stack.sync(_sources(data), lambda s: data[s.key])
    assert (report.reused, report.written) == (0, FRAMES)
    return tmp_path / "s.stack", data


def test_frames_come_back_exactly_in_any_window_and_order(filled):
    path, data = filled
    stack = TrainingStack.open(path)
    keys = ["k20", "k03", "k17"]
    city, clipped = stack.read_city(stack.positions(keys), (7, 33), (5, 49))
    for i, k in enumerate(keys):
        np.testing.assert_array_equal(city[i], data[k][1][7:33, 5:49])
        np.testing.assert_array_equal(clipped[i], data[k][2][7:33, 5:49])
    skies = list(stack.iter_sky(stack.positions(keys)))
    for sky, k in zip(skies, keys):
        np.testing.assert_array_equal(sky, data[k][0])
    frames = list(stack.iter_city(stack.positions(["k05"])))
    np.testing.assert_array_equal(frames[0][0], data["k05"][1])


def test_new_frames_are_appended_and_changed_ones_rewritten(filled):
    path, data = filled
    more = _frames(2, 4)
    more = {f"n{i}": v for i, v in enumerate(more.values())}
    changed = _frames(3, 1)["k00"]
    stack = TrainingStack.open(path)
    sources = _sources(data) + _sources(more)
    sources[2] = StackSource("k02", "v2:k02")          # its files changed
    both = {**data, **more, "k02": changed}
    report = stack.sync(sources, lambda s: both[s.key])
    assert (report.reused, report.written) == (FRAMES - 1, 5)
    reopened = TrainingStack.open(path)
    assert reopened.keys == list(data) + list(more)
    city, _ = reopened.read_city(reopened.positions(["k02", "n3", "k01"]), (0, H), (0, W))
    np.testing.assert_array_equal(city[0], changed[1])
    np.testing.assert_array_equal(city[1], more["n3"][1])
    np.testing.assert_array_equal(city[2], data["k01"][1])


def test_a_killed_sync_is_completed_by_the_next(tmp_path):
    data = _frames(4)
    stack = TrainingStack.open_for(tmp_path / "s.stack", H, W, MAP_H, CHUNK)
    calls = []

    def dies(source):
        calls.append(source.key)
        if len(calls) == 19:
            raise KeyboardInterrupt
        return data[source.key]

    with pytest.raises(KeyboardInterrupt):
        stack.sync(_sources(data), dies)
    listed = TrainingStack.open(tmp_path / "s.stack").keys
    assert listed == list(data)[:16]  # the whole chunk of frames written before the kill
    again = TrainingStack.open(tmp_path / "s.stack")
    report = again.sync(_sources(data), lambda s: data[s.key])
    assert report.reused == len(listed) and report.written == FRAMES - len(listed)
    city, _ = again.read_city(again.positions(list(data)), (0, H), (0, W))
    np.testing.assert_array_equal(city, np.stack([v[1] for v in data.values()]))


def _chunk_file(path, name: str = "city"):
    files = sorted(p for p in (path / name / "c").rglob("*") if p.is_file())
    assert files
    return files[0]


def test_a_corrupt_chunk_is_refused_by_name(filled):
    path, _ = filled
    chunk = _chunk_file(path)
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    stack = TrainingStack.open(path)
    with pytest.raises(StackError, match=r"corrupt or truncated.*city/c/0/0/0/0"):
        stack.read_city(stack.positions(["k00"]), (0, H), (0, W))


def test_a_truncated_chunk_is_refused_by_name(filled):
    path, _ = filled
    chunk = _chunk_file(path, "clipped")
    chunk.write_bytes(chunk.read_bytes()[:10])
    stack = TrainingStack.open(path)
    with pytest.raises(StackError, match=r"clipped/c/0/0/0"):
        stack.read_city(stack.positions(["k01"]), (0, H), (0, W))


def test_a_deleted_chunk_is_refused_not_read_as_zeros(filled):
    path, _ = filled
    (path / "city" / "c" / "1" / "1" / "2" / "0").unlink()   # frames 16.., rows 16-31, cols 32-47
    stack = TrainingStack.open(path)
    stack.read_city(stack.positions(["k00"]), (0, H), (0, W))  # another chunk of frames: fine
    with pytest.raises(StackError, match=r"frame 17 \(k17\).*missing chunk"):
        stack.read_city(stack.positions(["k17"]), (20, 30), (33, 40))


def test_bad_manifests_and_sizes_are_refused(tmp_path, filled):
    path, data = filled
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(StackError, match="manifest.json: not valid JSON"):
        TrainingStack.open(path)
    stack = TrainingStack.open_for(tmp_path / "t.stack", H, W, MAP_H, CHUNK)
    wrong = {"k00": (data["k00"][0], data["k00"][1][:-1], data["k00"][2][:-1])}
    with pytest.raises(StackError, match="pair k00: city frame 50x39, the stack holds 50x40"):
        stack.sync(_sources(wrong), lambda s: wrong[s.key])
    failed: list = []
    stack.sync(_sources(wrong), lambda s: wrong[s.key], failed=failed)
    assert [s.key for s, _ in failed] == ["k00"] and isinstance(failed[0][1], RelumeError)


def test_frames_per_chunk_bounds_the_write_buffer():
    assert frames_per_chunk(H, W) == MAX_FRAMES_PER_CHUNK
    for height, width in ((1200, 1600), (2160, 3840), (4000, 6000)):
        f = frames_per_chunk(height, width)
        assert f >= 1 and (f == 1 or f * height * width * 12 <= WRITE_BUFFER_BYTES)
