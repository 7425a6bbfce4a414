"""The compiled index searches of the discriminators (sim.sensor._wavekernels.crossing_indices,
masked_argmax) against their numpy definitions, row by row, on random waveforms with ties, NaN,
empty regions and crossings at the window edges."""

from __future__ import annotations

import numpy as np
import pytest

from sim.sensor import discriminators as disc
from sim.sensor._wavekernels import crossing_indices, masked_argmax


def _numpy_crossings(x, v_eff, region, lo, hi):
    """The former numpy implementation of the crossing indices (the definition)."""
    n_samp = x.shape[1]
    j = np.arange(n_samp)
    above = x >= v_eff[:, None]
    prev_above = np.zeros_like(above)
    prev_above[:, 1:] = above[:, :-1]
    next_above = np.zeros_like(above)
    next_above[:, :-1] = above[:, 1:]
    cand = region & above & (~prev_above | (j == lo[:, None]))
    fired = cand.any(axis=1)
    kf = np.argmax(cand, axis=1)
    cand = region & above & (~next_above | (j == hi[:, None]))
    kl = n_samp - 1 - np.argmax(cand[:, ::-1], axis=1)
    return fired, kf, kl


def _cases(seed, n=400, m=57):
    rng = np.random.default_rng(seed)
    x = np.round(rng.normal(0.0, 1.0, (n, m)), 1)  # rounded: ties and exact threshold hits
    x[rng.random((n, m)) < 0.02] = np.nan
    x[:5] = 2.0  # all above
    x[5:10] = -2.0  # all below
    v = np.round(rng.normal(0.3, 0.5, n), 1)
    lo = rng.integers(0, m, n)
    hi = np.minimum(m - 1, lo + rng.integers(0, m, n))
    lo[10:20], hi[10:20] = 0, m - 1  # regions reaching both window edges
    has = rng.random(n) < 0.9
    j = np.arange(m)
    region = (j >= lo[:, None]) & (j <= hi[:, None]) & has[:, None]
    return x, v, region, lo, hi


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_crossing_indices_equal_the_numpy_definition(seed):
    x, v, region, lo, hi = _cases(seed)
    kf, kl = np.empty(len(x), np.int64), np.empty(len(x), np.int64)
    fired = crossing_indices(x, v, region, lo, hi, kf, kl)
    f_ref, kf_ref, kl_ref = _numpy_crossings(x, v, region, lo, hi)
    np.testing.assert_array_equal(fired, f_ref)
    np.testing.assert_array_equal(kf, kf_ref)
    np.testing.assert_array_equal(kl, kl_ref)
    assert 0.1 < fired.mean() < 0.99


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_masked_argmax_equals_numpy_argmax(seed):
    x, _, region, _, _ = _cases(seed)
    x[20:30] = -np.inf  # all -inf rows
    out = np.empty(len(x), np.int64)
    masked_argmax(x, region, out)
    np.testing.assert_array_equal(out, np.argmax(np.where(region, x, -np.inf), axis=1))


def test_crossings_and_peak_on_a_gaussian_echo():
    """Closed form: a noiseless Gaussian echo of amplitude A and rms s centred at c crosses the
    threshold T at c -+ s sqrt(2 ln(A / T)); the log-parabolic peak finds c and A exactly."""
    dr, s_m, c_m, amp, thr = 0.15, 0.9, 17.3, 40.0, 5.0
    rho = np.arange(240) * dr
    x = (amp * np.exp(-0.5 * ((rho - c_m) / s_m) ** 2))[None, :].repeat(3, axis=0)
    region = np.ones_like(x, dtype=bool)
    lo, hi = np.zeros(3, np.int64), np.full(3, 239)
    fired, first, last = disc.crossings(x, np.full(3, thr), region, lo, hi, dr)
    half = s_m * np.sqrt(2.0 * np.log(amp / thr))
    assert fired.all()
    np.testing.assert_allclose(first, c_m - half, atol=0.02)  # linear interpolation between samples
    np.testing.assert_allclose(last, c_m + half, atol=0.02)
    a, r = disc.peak(x, region, dr)
    np.testing.assert_allclose(a, amp, rtol=1e-9)
    np.testing.assert_allclose(r, c_m, atol=1e-9)
