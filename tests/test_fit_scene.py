"""The exact-transport scene under procedural skies: fit, then relight held-out skies."""

import numpy as np

from stages.fit import FitParams, fit_field
from stages.relight import render_batch
from stages.solar import solar_position
from stages.synthetic.sky import sky_sequence
from stages.synthetic.transport import make_scene

#: Mean relative RMS relit error on held-out skies whose sun is hidden (measured
#: 0.034 at this size; the sun-dominated frames are the representation's weak case
#: and are reported by ``relume bench fit``, not bounded here).
OVERCAST_ERROR = 0.08
#: Mean fit residual of the training frames (measured 0.030).
FIT_ERROR = 0.06
SITE = (42.36, -71.06)


def _daylight(n, day0, seed):
    rng = np.random.default_rng(seed)
    t = 1717200000.0 + (day0 + rng.uniform(0, 20, 6 * n)) * 86400.0
    return np.sort(t[solar_position(t, *SITE)[0] > np.deg2rad(3.0)][:n])


def test_scene_relit_within_error():
    scene = make_scene(16, 16, 16, seed=3)
    train = sky_sequence(_daylight(100, 0, 1), *SITE, 16, seed=1)
    test = sky_sequence(_daylight(30, 40, 2), *SITE, 16, seed=2)
    fit = fit_field(train.maps, scene.render(train.maps), FitParams(kernels=25))
    assert fit.error.mean() <= FIT_ERROR
    overcast = test.maps[~test.sun_visible]
    assert len(overcast) >= 5
    truth = scene.render(overcast).astype(np.float64)
    pred = render_batch(fit.field, overcast)
    rel = np.sqrt(((pred - truth) ** 2).mean(axis=(1, 2, 3)) / (truth ** 2).mean(axis=(1, 2, 3)))
    assert rel.mean() <= OVERCAST_ERROR
