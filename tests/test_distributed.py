"""Tiled fit on a real Dask LocalCluster (2 worker processes on loopback).

The tiled field must equal the single-process ``fit_field``: with spatial correction
off (every pixel independent), also with a halo, a mask and progressive refinement,
and with spatial correction on when the halo covers its passes. A fit resumes with
only the missing tiles, also after its own process was killed with SIGKILL, and a
worker killed mid-fit does not change the result.
"""

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from distributed import Client

from fitted import tiled_field
from pipeline.distributed import local_cluster
from pipeline.errors import FieldFormatError
from pipeline.fieldstore import FieldStore, new_meta, save_field
from stages.errors import InputError
from stages.fit import FitParams, fit_field

#: Tiled and single-process fits run the same compiled code on the same numbers.
FIELD_WEIGHT_RTOL = 0.0
#: A fit in its own process (the client), killed with SIGKILL by the test.
FIT_SCRIPT = """
import sys, numpy as np
from pipeline.fitting import fit_arrays
from stages.fit import FitParams
data = np.load(sys.argv[1])
fit_arrays(data["lights"], data["images"], FitParams(kernels=16, split="exhaustive",
           spatial_correction=False), sys.argv[2], tile=(8, 8), scheduler=sys.argv[3], progress=False)
"""
#: Sentinel error written into tiles that a resumed fit must not recompute.
UNTOUCHED = 7.0
#: One step of float16 near 1 (the smooth model's stored coefficients, divided by their scale).
FLOAT16_ULP = 2.0 ** -10


@pytest.fixture(scope="module")
def client():
    with local_cluster(workers=2, threads_per_worker=1) as cluster, Client(cluster) as c:
        yield c


def make_problem(seed, n=12, map_height=8, height=11, width=13):
    rng = np.random.default_rng(seed)
    lights = rng.random((n, map_height, 2 * map_height, 3)).astype(np.float32)
    lights[:, :2] *= 30  # a bright band: frame energies differ
    images = rng.random((n, height, width, 3)).astype(np.float32)
    return lights, images


@pytest.fixture(scope="module")
def problem():
    lights, images = make_problem(1)
    params = FitParams(kernels=4, spatial_correction=False)
    return lights, images, params, fit_field(lights, images, params)


def assert_fields_equal(a, b):
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.rects, b.rects)
    np.testing.assert_allclose(a.weights, b.weights, rtol=FIELD_WEIGHT_RTOL, atol=0)


def test_tiled_equals_single_process(client, problem, tmp_path):
    lights, images, params, ref = problem
    field = tiled_field(lights, images, params, tmp_path / "f.relume", tile=(4, 4), client=client,
                      progress=False)
    assert_fields_equal(field, ref.field)
    store = FieldStore.open(tmp_path / "f.relume")
    np.testing.assert_array_equal(store.assemble_error(), ref.error)
    assert store.meta.fit_params["kernels"] == 4 and store.meta.provenance["frames"] == 12
    assert client.status == "running"  # the caller's client is left open


def test_halo_and_mask_equal_single_process(client, problem, tmp_path):
    lights, images, params, _ = problem
    mask = np.random.default_rng(2).random(images.shape[1:3]) > 0.3
    ref = fit_field(lights, images, params, mask=mask)
    field = tiled_field(lights, images, params, tmp_path / "h.relume", mask=mask, tile=(5, 3),
                      halo=2, client=client, progress=False)
    assert_fields_equal(field, ref.field)
    assert (field.kernels_per_pixel()[~mask] == 0).all()


def test_spatial_correction_with_halo_equals_single_process(client, problem, tmp_path):
    lights, images, _, _ = problem
    params = FitParams(kernels=4, spatial_correction=True, correction_iterations=2)
    ref = fit_field(lights, images, params)
    # each neighbour pass looks one pixel further: a halo of correction_iterations suffices
    field = tiled_field(lights, images, params, tmp_path / "c.relume", tile=(4, 4),
                      halo=params.correction_iterations, client=client, progress=False)
    assert_fields_equal(field, ref.field)
    cut = tiled_field(lights, images, params, tmp_path / "c0.relume", tile=(4, 4), halo=0,
                    client=client, progress=False)
    assert not np.array_equal(cut.rects, ref.field.rects)  # without halo the borders differ


def test_progressive_refinement_from_init_store(client, problem, tmp_path):
    lights, images, params, ref = problem
    save_field(tmp_path / "init.relume", ref.field,
               new_meta(*images.shape[1:3], *lights.shape[1:3], tile=(4, 4)), error=ref.error)
    more = FitParams(kernels=6, spatial_correction=False)
    expect = fit_field(lights, images, more, init=ref.field)
    field = tiled_field(lights, images, more, tmp_path / "r.relume", tile=(4, 5), client=client,
                      init_store=tmp_path / "init.relume", progress=False)
    assert_fields_equal(field, expect.field)
    assert FieldStore.open(tmp_path / "r.relume").meta.provenance["input_hashes"]["init"]


def test_resume_fits_only_missing_tiles(client, problem, tmp_path):
    lights, images, params, ref = problem
    path = tmp_path / "f.relume"
    tiled_field(lights, images, params, path, tile=(4, 4), client=client, progress=False)
    store = FieldStore.open(path)
    keys = store.keys()
    kept, dropped = keys[::2], keys[1::2]
    for key in kept:  # mark the finished tiles: a recomputed tile would lose the mark
        tile = store.read_tile(key)
        store.write_tile(key, replace(tile, error=np.full_like(tile.error, UNTOUCHED)))
    for key in dropped:
        store.tile_path(key).unlink()
    truncated = kept[0]
    data = store.tile_path(truncated).read_bytes()
    store.tile_path(truncated).write_bytes(data[:100])
    field = tiled_field(lights, images, params, path, tile=(4, 4), client=client, progress=False)
    assert_fields_equal(field, ref.field)
    for key in keys:
        r0, r1, c0, c1 = store.bounds(key)
        err = store.read_tile(key).error
        if key in kept and key != truncated:
            assert (err == UNTOUCHED).all(), key
        else:
            np.testing.assert_array_equal(err, ref.error[r0:r1, c0:c1])


def test_bad_arguments_refused_before_any_work(client, problem, tmp_path):
    lights, images, params, _ = problem
    with pytest.raises(InputError, match="not both"):
        tiled_field(lights, images, params, tmp_path / "a", client=client, scheduler="tcp://x:1")
    with pytest.raises(InputError, match="images: 11 frames"):
        tiled_field(lights, images[:11], params, tmp_path / "a", client=client)
    with pytest.raises(InputError, match="mask"):
        tiled_field(lights, images, params, tmp_path / "a", client=client, mask=np.ones((2, 2), bool))
    with pytest.raises(InputError, match="NaN"):
        tiled_field(lights, np.where(images > 0.99, np.nan, images), params, tmp_path / "a",
                  client=client)
    assert not (tmp_path / "a").exists()


def test_resume_refuses_other_inputs(client, problem, tmp_path):
    lights, images, params, _ = problem
    path = tmp_path / "f.relume"
    tiled_field(lights, images, params, path, tile=(6, 6), client=client, progress=False)
    with pytest.raises(FieldFormatError, match="input_hashes"):
        tiled_field(lights, images * 2, params, path, tile=(6, 6), client=client, progress=False)
    with pytest.raises(FieldFormatError, match="fit_params"):
        tiled_field(lights, images, FitParams(kernels=5, spatial_correction=False), path,
                  tile=(6, 6), client=client, progress=False)


@pytest.fixture(scope="module")
def slow_problem():
    """Tiles slow enough (exhaustive split) that a kill lands while they run."""
    lights, images = make_problem(3, n=40, map_height=16, height=32, width=32)
    params = FitParams(kernels=16, split="exhaustive", spatial_correction=False)
    return lights, images, params, fit_field(lights, images, params)


def test_fit_process_killed_then_resumed(client, slow_problem, tmp_path):
    lights, images, params, ref = slow_problem
    np.savez(tmp_path / "inputs.npz", lights=lights, images=images)
    path = tmp_path / "k.relume"
    proc = subprocess.Popen([sys.executable, "-c", FIT_SCRIPT, str(tmp_path / "inputs.npz"), str(path),
                             client.scheduler.address])
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline and not any(path.glob("tiles/t*.npz")):
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the fit ended before it could be killed"
    assert 0 < len(FieldStore.open(path).done_tiles()) < 16
    field = tiled_field(lights, images, params, path, tile=(8, 8), client=client, progress=False)
    assert_fields_equal(field, ref.field)


def test_worker_killed_mid_fit(client, slow_problem, tmp_path):
    lights, images, params, ref = slow_problem
    path = tmp_path / "k.relume"
    result, failure = {}, []

    def run():
        try:
            result["field"] = tiled_field(lights, images, params, path, tile=(8, 8), client=client,
                                        progress=False)
        except BaseException as exc:  # surfaced by the main thread
            failure.append(exc)

    pids_before = client.run(os.getpid)
    thread = threading.Thread(target=run)
    thread.start()
    victim, deadline = None, time.monotonic() + 60
    while victim is None and thread.is_alive() and time.monotonic() < deadline:
        busy = {w: keys for w, keys in client.processing().items() if keys}
        tiles = path / "tiles"
        if busy and tiles.is_dir() and any(tiles.glob("t*.npz")):
            victim, running = next(iter(busy.items()))
        else:
            time.sleep(0.005)
    assert victim is not None, "the fit ended before a worker could be killed"
    done_at_kill = len(list((path / "tiles").glob("t*.npz")))
    os.kill(pids_before[victim], signal.SIGKILL)
    thread.join(120)
    assert not thread.is_alive() and not failure, failure
    # caught mid-way: some tiles done before the kill, the rest after it, and the worker was
    # given tiles it had not finished when it was killed
    assert 0 < done_at_kill < 16 and running
    assert len(FieldStore.open(path).done_tiles()) == 16
    assert_fields_equal(result["field"], ref.field)
    client.wait_for_workers(2, timeout=60)
    assert pids_before[victim] not in client.run(os.getpid).values()


def test_smooth_fit_with_sharp_pixels_on_the_cluster_equals_one_process(client, tmp_path):
    """The smooth model's shared part (basis, texel tables) travels to the workers once and
    every tile's coefficients and sharp pixels come back equal to the in-process fit."""
    from stages.smooth import SmoothParams, fit_smooth

    lights, _ = make_problem(3, n=24)
    albedo = np.random.default_rng(4).uniform(0.2, 1.0, (11, 13, 1)).astype(np.float32)
    images = albedo * lights.mean(axis=(1, 2))[:, None, None]  # diffuse: the cells fit them
    images[:, 2, 3] = 5 * lights[:, 1, 7]                      # a mirror pixel: refined
    params = SmoothParams(cell_rows=2, cell_cols=8, rank=8, lam=0.1, sharp_window=3)
    groups = np.repeat(np.arange(4), 6)
    single, _ = fit_smooth(lights, images, params, groups=groups)
    tiled = tiled_field(lights, images, params, tmp_path / "s.relume", groups=groups,
                             tile=(4, 5), client=client, progress=False)
    assert single.sharp.count and 2 * images.shape[2] + 3 in single.sharp.pixels
    np.testing.assert_array_equal(tiled.sharp.pixels, single.sharp.pixels)
    np.testing.assert_array_equal(tiled.sharp.origin, single.sharp.origin)
    np.testing.assert_allclose(tiled.sharp.weights, single.sharp.weights, rtol=1e-5, atol=1e-6)
    # float32 products over other pixel blocks may round to the neighbouring float16
    np.testing.assert_allclose(tiled.coeffs.astype(np.float64), single.coeffs.astype(np.float64),
                               rtol=FLOAT16_ULP, atol=FLOAT16_ULP)


def test_cluster_fit_has_the_bits_of_the_one_process_fit(client, tmp_path):
    """Issue 18 (a rerun after Ctrl-C differed from an uninterrupted run): the workers return
    blocks in any order, and the image pass's sum and the fit's error sums are added in
    block order, so a fit on the cluster, however its blocks come back, stores the same
    bytes and reports the same errors, bit for bit, as the same fit in one process."""
    from pipeline.fitting import fit_arrays
    from stages.smooth import SmoothParams

    lights, _ = make_problem(3, n=24)
    albedo = np.random.default_rng(4).uniform(0.2, 1.0, (11, 13, 1)).astype(np.float32)
    images = albedo * lights.mean(axis=(1, 2))[:, None, None] + 0.01 * make_problem(5, n=24)[1]
    params = SmoothParams(cell_rows=2, cell_cols=8, rank=8, lam=0.1)
    groups = np.repeat(np.arange(4), 5)

    def fit(name, **options):
        path = tmp_path / name
        result = fit_arrays(lights, images, params, path, held=4, groups=groups, tile=(4, 5),
                            progress=False, **options)
        files = {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*.np*"))}
        return result, files

    one, one_files = fit("one.relume")
    assert len(one_files) > 8  # the basis and a tile per block: enough blocks to come back out of order
    for run in range(3):
        many, files = fit(f"cluster{run}.relume", client=client)
        for name in ("train_error", "train_mse", "held_error", "held_mse"):
            np.testing.assert_array_equal(getattr(many, name), getattr(one, name), err_msg=name)
        assert files == one_files
