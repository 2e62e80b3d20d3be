"""The prior across pixels (issue 21, item 1) against a dense solve of the same objective."""

import numpy as np
import pytest
import scipy.linalg

from stages.errors import InputError
from stages.smooth._half import from_half, to_half
from stages.smooth.neighbours import KAPPA, share_evidence

#: The banded Cholesky solve against the dense solve of an explicit pair list (float16 coefficients in and out).
SOLVE_RTOL = 2e-3


def dense_reference(c, fitted, h, w, strength):
    """Minimise sum ||z_p - y_p||^2 + strength/2 sum_{p != q in a 5x5 window} w_pq ||z_p - z_q||^2
    with an explicit pair list and scipy.linalg.solve; coefficients = size * z."""
    size = np.sqrt((c ** 2).sum(axis=2))
    y = (c / np.where(size > 0, size, 1)[..., None]).reshape(h * w, -1)
    fit = fitted.ravel()
    pairs = [(p, q) for p in range(h * w) for q in range(h * w) if p < q
             and abs(p // w - q // w) <= 2 and abs(p % w - q % w) <= 2 and fit[p] and fit[q]]
    d2 = {pq: ((y[pq[0]] - y[pq[1]]) ** 2).sum() for pq in pairs}
    nearest = [min([d2[pq] for pq in pairs if p in pq]) for p in range(h * w) if fit[p]
               and any(p in pq for pq in pairs)]
    two_nu2 = np.median(nearest)
    lap = np.zeros((h * w, h * w))
    for (p, q), d in d2.items():
        wpq = np.exp(-d / (KAPPA * two_nu2))
        lap[p, p] += wpq
        lap[q, q] += wpq
        lap[p, q] -= wpq
        lap[q, p] -= wpq
    z = scipy.linalg.solve(np.eye(h * w) + strength * lap, y, assume_a="pos")
    out = z.reshape(h * w, 3, -1) * size[..., None]
    out[~fit] = 0
    return out


def tile(rng, h=7, w=9, r=4):
    """Two surfaces (left and right) of distinct responses, noisy, some pixels masked."""
    base = rng.uniform(0.2, 1.0, (2, 3, r))
    c = np.where((np.arange(w) < w // 2)[None, :, None, None], base[0], base[1])
    c = np.broadcast_to(c, (h, w, 3, r)).reshape(h * w, 3, r)
    c = c * rng.uniform(0.5, 2.0, (h * w, 3, 1)) + 0.03 * rng.standard_normal((h * w, 3, r))
    fitted = np.ones((h, w), bool)
    fitted[0, :3] = False
    c[~fitted.ravel()] = 0
    top = np.abs(c).max(axis=(1, 2)).astype(np.float32)
    return to_half((c / np.where(top > 0, top, 1)[:, None, None]).astype(np.float32)), top, fitted


@pytest.mark.parametrize("strength", [0.3, 1.0, 10.0])
def test_matches_the_dense_solve_of_the_same_objective(rng, strength):
    coeffs, scale, fitted = tile(rng)
    got16, got_scale = share_evidence(coeffs, scale, fitted.shape, strength)
    got = from_half(got16).astype(np.float64) * got_scale[:, None, None]
    c = from_half(coeffs).astype(np.float64) * scale[:, None, None]
    want = dense_reference(c, fitted, *fitted.shape, strength)
    np.testing.assert_allclose(got, want, atol=SOLVE_RTOL * np.abs(want).max())
    assert np.all(got[~fitted.ravel()] == 0)


def test_noise_is_removed_and_the_edge_kept(rng):
    h, w, r = 12, 12, 6
    base = rng.uniform(0.2, 1.0, (2, 3, r))
    left = (np.arange(w) < w // 2)[None, :, None, None]
    clean = np.broadcast_to(np.where(left, base[0], base[1]), (h, w, 3, r)).reshape(h * w, 3, r)
    noisy = clean + 0.02 * rng.standard_normal(clean.shape)
    top = np.abs(noisy).max(axis=(1, 2)).astype(np.float32)
    c16 = to_half((noisy / top[:, None, None]).astype(np.float32))
    got16, s = share_evidence(c16, top, (h, w), 1.0)
    got = from_half(got16) * s[:, None, None]
    before = np.abs(noisy - clean).mean()
    after = np.abs(got - clean).mean()
    assert after < 0.6 * before          # speckle averaged out ...
    edge = np.abs(got - clean).reshape(h, w, 3, r)[:, w // 2 - 1: w // 2 + 1].mean()
    assert edge < before                 # ... without blurring across the edge


def test_zero_strength_and_bad_inputs(rng):
    coeffs, scale, fitted = tile(rng)
    same, same_scale = share_evidence(coeffs, scale, fitted.shape, 0.0)
    assert same is coeffs and same_scale is scale
    with pytest.raises(InputError, match="strength"):
        share_evidence(coeffs, scale, fitted.shape, -1.0)
    with pytest.raises(InputError, match="coeffs"):
        share_evidence(coeffs, scale, (3, 3), 1.0)


def test_noiseless_surfaces_are_left_as_they_are(rng):
    """Every pixel has an identical neighbour: the measured noise is 0, nothing is shared."""
    h, w, r = 6, 8, 5
    base = rng.uniform(0.2, 1.0, (2, 3, r))
    left = (np.arange(w) < w // 2)[None, :, None, None]
    clean = np.broadcast_to(np.where(left, base[0], base[1]), (h, w, 3, r)).reshape(h * w, 3, r)
    top = np.abs(clean).max(axis=(1, 2)).astype(np.float32)
    c16 = to_half((clean / top[:, None, None]).astype(np.float32))
    got16, s = share_evidence(c16, top, (h, w), 1.0)
    np.testing.assert_allclose(from_half(got16) * s[:, None, None], clean, rtol=2e-3, atol=1e-3)
