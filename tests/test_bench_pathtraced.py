"""The path-traced section of ``relume bench fit``, on a reduced subset of the validation scene."""

import dataclasses

import numpy as np
import pytest

from pipeline.bench.fit import group_errors, pathtraced_rows
from pipeline.validation_scene import TEST_GROUPS, load_validation_scene
from stages.metrics import relative_rms
from stages.relight import relighter
from stages.smooth import SmoothParams, fit_smooth

#: The bench's per-frame error against stages.metrics.relative_rms: both float64 sums of
#: the same float32 images, in a different order.
RELATIVE_RMS_RTOL = 1e-9
#: Lights relit per pass, here and in the reference (float32 products depend on the batch).
CHUNK = 3
TRAIN_STEP = 3        # every third training frame: 20 frames, still three days
TEST_PER_GROUP = 2


@pytest.fixture(scope="module")
def scene():
    full = load_validation_scene()
    train = np.arange(0, len(full.train_lights), TRAIN_STEP)
    names = np.array(full.test_groups)
    test = np.concatenate([np.flatnonzero(names == g)[:TEST_PER_GROUP] for g in TEST_GROUPS])
    return dataclasses.replace(
        full, train_lights=full.train_lights[train], train_images=full.train_images[train],
        groups=full.groups[train], train_names=tuple(full.train_names[i] for i in train),
        test_lights=full.test_lights[test], test_images=full.test_images[test],
        test_halves=full.test_halves[test], test_groups=tuple(full.test_groups[i] for i in test),
        test_names=tuple(full.test_names[i] for i in test), test_sun_share=full.test_sun_share[test],
        noise=full.noise[test])


def test_smooth_rows_cover_every_group(scene):
    rows = list(pathtraced_rows(scene, only_smooth=True, lambdas=(0.1,)))
    assert [r["model"].strip().split()[0] for r in rows] == ["smooth", "no", "cells", "smooth"]
    assert rows[0]["basis"].cv_curve, "the first row's lambda comes from cross-validation"
    assert rows[3]["basis"].lam == 0.1
    for r in rows:
        assert list(r["errors"]) == list(TEST_GROUPS)
        assert all(np.isfinite(v).all() and (np.array(v) > 0).all() for v in r["errors"].values())
        assert r["bytes_per_px"] > 0 and r["fit_s"] > 0


def test_group_errors_agree_with_relative_rms(scene):
    field, _ = fit_smooth(scene.train_lights, scene.train_images, SmoothParams(lam=0.1),
                          mask=scene.mask)
    relight = relighter(field)
    names = np.array(scene.test_groups)
    groups = {g: np.flatnonzero(names == g) for g in TEST_GROUPS}
    got = group_errors(relight, scene.test_lights, scene.test_images, groups, scene.mask, chunk=CHUNK)

    lights = scene.test_lights
    predicted = np.concatenate([relight(lights[i:i + CHUNK])
                                for i in range(0, len(lights), CHUNK)]).astype(np.float64)
    truth = scene.test_images.astype(np.float64)
    per_frame = relative_rms(truth, predicted, scene.mask)
    d2 = ((predicted - truth) ** 2)[:, scene.mask].sum(axis=-1)      # (F, pixels)
    t2 = (truth ** 2)[:, scene.mask].sum(axis=-1)
    for g, idx in groups.items():
        np.testing.assert_allclose(got[g][0], np.median(per_frame[idx]), rtol=RELATIVE_RMS_RTOL)
        lit = t2[idx].sum(axis=0) > 0
        typical = np.median(np.sqrt(d2[idx].sum(axis=0)[lit] / t2[idx].sum(axis=0)[lit]))
        np.testing.assert_allclose(got[g][1], typical, rtol=RELATIVE_RMS_RTOL)
    unmasked = group_errors(relight, scene.test_lights, scene.test_images, groups, chunk=CHUNK)
    assert unmasked != got, "the mask must change what is scored"
