"""stages.nnls against scipy.optimize.nnls on the hard cases of docs/CONVENTIONS.md."""

import numpy as np
import pytest
import scipy.optimize

from stages.errors import InputError
from stages.nnls import nnls

#: Residual of ours may exceed scipy's by at most this fraction of ||b||.
RESIDUAL_TOL = 1e-12
#: Weights agree with scipy's to this fraction of their largest value where the
#: minimiser is unique (full column rank, moderate conditioning).
WEIGHT_RTOL = 1e-9

M, K = 180, 25


def _problem(rng, kind):
    m = M
    a = rng.random((m, K))
    if kind == "near_duplicate_rows":       # frames minutes apart
        a = rng.random(K) + 1e-6 * rng.random((m, K))
    elif kind == "norm_spread_1e5":         # one kernel holds the sun
        a = a * np.logspace(0, 5, K)[rng.permutation(K)]
    elif kind == "sparse_spread":
        a = a ** 8 * np.logspace(0, 5, K)
    elif kind == "zero_columns":            # rectangles that are always black
        a[:, rng.choice(K, 5, replace=False)] = 0.0
    elif kind == "fewer_rows":              # n < K
        m = 10
        a = rng.random((m, K))
    elif kind == "dependent_columns":
        a[:, 3] = 2.0 * a[:, 4]
    x = rng.random(K) * (rng.random(K) < 0.5)
    clean = a @ x
    b = clean + rng.normal(0.0, 0.1, m) * np.abs(clean).mean()
    return a, b


KINDS = ["well_posed", "near_duplicate_rows", "norm_spread_1e5", "sparse_spread",
         "zero_columns", "fewer_rows", "dependent_columns"]
UNIQUE = {"well_posed", "norm_spread_1e5", "sparse_spread", "zero_columns"}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("negative", [False, True])
def test_agrees_with_scipy(rng, kind, negative):
    for _ in range(15):
        a, b = _problem(rng, kind)
        if negative:
            b = b - 1.5 * np.abs(b).mean()
        x_ref, r_ref = scipy.optimize.nnls(a, b, maxiter=50 * K)
        x, r = nnls(a, b)
        assert np.isfinite(x).all() and (x >= 0).all()
        nb = np.linalg.norm(b)
        assert r <= r_ref + RESIDUAL_TOL * nb
        assert abs(r - np.linalg.norm(a @ x - b)) <= RESIDUAL_TOL * nb
        if kind in UNIQUE:
            assert np.abs(x - x_ref).max() <= WEIGHT_RTOL * max(np.abs(x_ref).max(), 1e-300)


def test_exact_recovery(rng):
    a = rng.random((40, 6))
    x_true = np.array([0.0, 1.0, 2.0, 0.0, 0.5, 3.0])
    x, r = nnls(a, a @ x_true)
    np.testing.assert_allclose(x, x_true, rtol=WEIGHT_RTOL, atol=WEIGHT_RTOL)
    assert r <= RESIDUAL_TOL * np.linalg.norm(a @ x_true)


def test_all_negative_and_zero_observations(rng):
    a = rng.random((30, 5))
    x, r = nnls(a, -rng.random(30))
    assert (x == 0).all()
    x, r = nnls(a, np.zeros(30))
    assert (x == 0).all() and r == 0.0


def test_all_zero_matrix():
    x, r = nnls(np.zeros((5, 3)), np.ones(5))
    assert (x == 0).all() and r == pytest.approx(np.sqrt(5.0))


def test_rejects_bad_input():
    with pytest.raises(InputError, match="b: expected 4"):
        nnls(np.ones((4, 2)), np.ones(3))
    with pytest.raises(InputError, match="NaN"):
        nnls(np.array([[np.nan, 1.0]]), np.ones(1))
    with pytest.raises(InputError, match="A: expected a 2-D"):
        nnls(np.ones(3), np.ones(3))
