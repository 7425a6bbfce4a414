"""Compiled per-shot loops of the waveform synthesis (:mod:`sim.sensor.waveform`).

Each ray adds its Gaussian only over its own support window (+/- ``half`` samples about its
centre), by the exp-free recurrence g_{k+1} = g_k a_k, a_{k+1} = a_k q with
a_k = exp(-(2 (k - c) + 1) / (2 s^2)) and q = exp(-1 / s^2): two multiplications per sample
instead of an exp over a window shared by the whole chunk. Relative error of a term against
the direct exp: below 1e-12 over a window of 10 s (measured in tests/test_receiver.py). The
noise (counter-hashed uniforms, Cephes' ``ndtri`` as scipy's, the colouring FIR, the
shot-noise scaling and the clipping) is one pass per shot (:func:`noisy_waveform`), bit for bit
the numpy definition. ``nogil`` and ``cache`` as :mod:`sim.raycast._kernels`; IEEE float64, no
fast-math, so a shot's values do not depend on the chunk it is in.
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np
from numba import njit

__all__ = ["gaussian_sums", "noisy_waveform", "window_sums", "crossing_indices", "masked_argmax", "photon_events",
           "expected_coincidences", "warm_up", "ndtri", "ndtri_is_scipys", "in_row_blocks"]


# Coefficients of Cephes' ``ndtri`` (S. L. Moshier, Cephes Math Library 2.1, 1989; the routine
# behind ``scipy.special.ndtri``): rational approximations for |y - 0.5| <= 3/8 (P0/Q0) and for
# z = sqrt(-2 log y) in [2, 8) (P1/Q1) and [8, 64) (P2/Q2); Q's leading 1 implied.
_NDTRI_P0 = np.array([-5.99633501014107895267E1, 9.80010754185999661536E1, -5.66762857469070293439E1,
                      1.39312609387279679503E1, -1.23916583867381258016E0])
_NDTRI_Q0 = np.array([1.95448858338141759834E0, 4.67627912898881538453E0, 8.63602421390890590575E1,
                      -2.25462687854119370527E2, 2.00260212380060660359E2, -8.20372256168333339912E1,
                      1.59056225126211695515E1, -1.18331621121330003142E0])
_NDTRI_P1 = np.array([4.05544892305962419923E0, 3.15251094599893866154E1, 5.71628192246421288162E1,
                      4.40805073893200834700E1, 1.46849561928858024014E1, 2.18663306850790267539E0,
                      -1.40256079171354495875E-1, -3.50424626827848203418E-2, -8.57456785154685413611E-4])
_NDTRI_Q1 = np.array([1.57799883256466749731E1, 4.53907635128879210584E1, 4.13172038254672030440E1,
                      1.50425385692907503408E1, 2.50464946208309415979E0, -1.42182922854787788574E-1,
                      -3.80806407691578277194E-2, -9.33259480895457427372E-4])
_NDTRI_P2 = np.array([3.23774891776946035970E0, 6.91522889068984211695E0, 3.93881025292474443415E0,
                      1.33303460815807542389E0, 2.01485389549179081538E-1, 1.23716634817820021358E-2,
                      3.01581553508235416007E-4, 2.65806974686737550832E-6, 6.23974539184983293730E-9])
_NDTRI_Q2 = np.array([6.02427039364742014255E0, 3.67983563856160859403E0, 1.37702099489081330271E0,
                      2.16236993594496635890E-1, 1.34204006088543189037E-2, 3.28014464682127739104E-4,
                      2.89247864745380683936E-6, 6.79019408009981274425E-9])
_SQRT_2PI = 2.50662827463100050242E0
_EXP_M2 = 0.13533528323661269189  # exp(-2)


@njit(nogil=True, cache=True, inline="always")
def _polevl(x, c):  # pragma: no cover - compiled
    a = c[0]
    for i in range(1, c.shape[0]):
        a = a * x + c[i]
    return a


@njit(nogil=True, cache=True, inline="always")
def _p1evl(x, c):  # pragma: no cover - compiled
    a = x + c[0]
    for i in range(1, c.shape[0]):
        a = a * x + c[i]
    return a


@njit(nogil=True, cache=True)
def ndtri(y):  # pragma: no cover - compiled
    """Inverse of the standard normal CDF for 0 < y < 1: Cephes' ``ndtri`` [1]_, operation for
    operation, so the same bits as ``scipy.special.ndtri`` with the same C library ``log``
    (checked at first use by :func:`ndtri_is_scipys`); -inf at 0, inf at 1, NaN outside [0, 1].

    References
    ----------
    .. [1] S. L. Moshier, Cephes Math Library Release 2.1, ``ndtri.c`` (1989), as in
       ``scipy.special``.
    """
    if not (0.0 < y < 1.0):
        return -math.inf if y == 0.0 else (math.inf if y == 1.0 else math.nan)
    negate = True
    if y > 1.0 - _EXP_M2:
        y = 1.0 - y
        negate = False
    if y > _EXP_M2:
        y = y - 0.5
        y2 = y * y
        x = y + y * (y2 * _polevl(y2, _NDTRI_P0) / _p1evl(y2, _NDTRI_Q0))
        return x * _SQRT_2PI
    x = math.sqrt(-2.0 * math.log(y))
    x0 = x - math.log(x) / x
    z = 1.0 / x
    if x < 8.0:  # y > exp(-32)
        x1 = z * _polevl(z, _NDTRI_P1) / _p1evl(z, _NDTRI_Q1)
    else:
        x1 = z * _polevl(z, _NDTRI_P2) / _p1evl(z, _NDTRI_Q2)
    x = x0 - x1
    return -x if negate else x


@njit(nogil=True, cache=True)
def ndtri_array(u, out):  # pragma: no cover - compiled
    """``out[i] = ndtri(u[i])``."""
    for i in range(u.shape[0]):
        out[i] = ndtri(u[i])


_NDTRI_CHECK = None


def ndtri_is_scipys() -> bool:
    """Whether :func:`ndtri` returns what ``scipy.special.ndtri`` returns, bit for bit, on 4000
    points over all three branches, both tails and the values the noise draws reach (checked once
    per process). Where not (another scipy algorithm or C library), :mod:`sim.sensor.waveform`
    draws its noise with the numpy definition instead."""
    global _NDTRI_CHECK
    if _NDTRI_CHECK is None:
        from scipy.special import ndtri as scipy_ndtri

        scale = 2.0 ** -53
        k = np.arange(1000, dtype=np.float64)
        probe = np.concatenate([(k + 0.5) * scale, 1.0 - (k + 0.5) * scale, np.geomspace(1e-300, 0.5, 1000),
                                np.linspace(0.001, 0.999, 1000)])
        out = np.empty_like(probe)
        ndtri_array(probe, out)
        _NDTRI_CHECK = bool(out.tobytes() == scipy_ndtri(probe).tobytes())
    return _NDTRI_CHECK


#: Samples per thread below which :func:`in_row_blocks` runs a kernel on the calling thread (~1 ms
#: of work: the hand-over to a pool thread then costs a few per cent; smaller chunks, as a
#: campaign case's, stay on one thread).
MIN_SAMPLES_PER_THREAD = 1 << 18


def in_row_blocks(kernel, args: tuple, row_args: tuple[int, ...], *, n_rows: int, n_samples: int) -> None:
    """``kernel(*args)`` with its rows split in blocks over the machine's cores.

    The row kernels here (:func:`gaussian_sums`, :func:`noisy_waveform`) compute each shot's row
    from that row's inputs alone, so blocks of rows give the same bits on any number of threads.

    Parameters
    ----------
    kernel : compiled function
    args : tuple
        Its arguments.
    row_args : tuple of int
        Positions in ``args`` of the per-row arrays (sliced ``[a:b]`` for a block).
    n_rows : int
        Rows (shots).
    n_samples : int
        Samples of work in all (below ``MIN_SAMPLES_PER_THREAD`` per thread: fewer threads).
    """
    from sim.raycast import run_pieces

    k = int(min(os.cpu_count() or 1, n_rows, n_samples // MIN_SAMPLES_PER_THREAD))
    if k <= 1:
        kernel(*args)
        return
    bounds = np.linspace(0, n_rows, k + 1).astype(np.int64)

    def run(block):
        a, b = block
        kernel(*(x[a:b] if i in row_args else x for i, x in enumerate(args)))

    run_pieces(run, list(zip(bounds[:-1], bounds[1:])), k, name="sim-waveform")


@njit(nogil=True, cache=True)
def _add_gaussian(out, row, n_len, centre, amp, inv2s2, q, half):  # pragma: no cover
    """out[row, k] += amp exp(-(k - centre)^2 inv2s2) for k within +/- half of centre;
    q = exp(-2 inv2s2) (the same for every ray of a sum, computed once)."""
    ka = int(math.ceil(centre - half))
    kb = int(math.floor(centre + half))
    if ka < 0:
        ka = 0
    if kb > n_len - 1:
        kb = n_len - 1
    if kb < ka:
        return
    x = ka - centre
    g = amp * math.exp(-x * x * inv2s2)
    a = math.exp(-(2.0 * x + 1.0) * inv2s2)
    for k in range(ka, kb + 1):
        out[row, k] += g
        g *= a
        a *= q


@njit(nogil=True, cache=True)
def _window(centre, half, n_len):  # pragma: no cover
    """First and last sample [ka, kb] of a ray's support, clipped to the shot's window."""
    return max(int(math.ceil(centre - half)), 0), min(int(math.floor(centre + half)), n_len - 1)


@njit(nogil=True, cache=True)
def _add_gaussian_pair(out1, out2, row, n_len, centre, amp1, inv1, q1, half1, amp2, inv2, q2, half2):  # pragma: no cover
    """:func:`_add_gaussian` into ``out1`` and ``out2`` for one ray, the two recurrences run side by
    side where the supports overlap (two independent dependency chains per sample instead of
    one). Each output gets the same terms in the same order as two :func:`_add_gaussian` calls."""
    ka1, kb1 = _window(centre, half1, n_len)
    ka2, kb2 = _window(centre, half2, n_len)
    s, e = max(ka1, ka2), min(kb1, kb2)
    if s > e:  # no common sample (or an empty support)
        _add_gaussian(out1, row, n_len, centre, amp1, inv1, q1, half1)
        _add_gaussian(out2, row, n_len, centre, amp2, inv2, q2, half2)
        return
    x1, x2 = ka1 - centre, ka2 - centre
    g1, a1 = amp1 * math.exp(-x1 * x1 * inv1), math.exp(-(2.0 * x1 + 1.0) * inv1)
    g2, a2 = amp2 * math.exp(-x2 * x2 * inv2), math.exp(-(2.0 * x2 + 1.0) * inv2)
    for k in range(ka1, s):
        out1[row, k] += g1
        g1 *= a1
        a1 *= q1
    for k in range(ka2, s):
        out2[row, k] += g2
        g2 *= a2
        a2 *= q2
    for k in range(s, e + 1):
        out1[row, k] += g1
        g1 *= a1
        a1 *= q1
        out2[row, k] += g2
        g2 *= a2
        a2 *= q2
    for k in range(e + 1, kb1 + 1):
        out1[row, k] += g1
        g1 *= a1
        a1 *= q1
    for k in range(e + 1, kb2 + 1):
        out2[row, k] += g2
        g2 *= a2
        a2 *= q2


@njit(nogil=True, cache=True)
def gaussian_sums(centre, weight, n_len, amp1, sigma1, half1, amp2, sigma2, half2, out1, out2):  # pragma: no cover
    """Two Gaussian sums per shot on its own window.

    Parameters
    ----------
    centre : (n, r) float64
        Ray centres in samples from the shot's window start.
    weight : (n, r) float64
        Ray photoelectrons (0: skip the ray).
    n_len : (n,) int64
        Window length of each shot [samples].
    amp1, sigma1 : float
        Peak per unit weight and rms [samples] of the first sum.
    half1 : (n,) float64
        Support half-width of each shot's rays [samples].
    amp2, sigma2, half2 : float
        The same for the second sum (<= 0 amp2: skipped).
    out1, out2 : (n, L) float64, zeroed, out
        Sums; samples at and beyond ``n_len[i]`` stay 0.
    """
    n, r = centre.shape
    inv1, inv2 = 0.5 / (sigma1 * sigma1), 0.5 / (sigma2 * sigma2)
    q1, q2 = math.exp(-2.0 * inv1), math.exp(-2.0 * inv2)
    for i in range(n):
        for j in range(r):
            w = weight[i, j]
            if w > 0.0:
                if amp2 > 0.0:
                    _add_gaussian_pair(out1, out2, i, n_len[i], centre[i, j], amp1 * w, inv1, q1, half1[i],
                                       amp2 * w, inv2, q2, half2[i])
                else:
                    _add_gaussian(out1, i, n_len[i], centre[i, j], amp1 * w, inv1, q1, half1[i])


@njit(nogil=True, cache=True)
def _mix64(z):  # pragma: no cover
    z = z ^ (z >> np.uint64(30))
    z = z * np.uint64(0xBF58476D1CE4E5B9)
    z = z ^ (z >> np.uint64(27))
    z = z * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(nogil=True, cache=True)
def noisy_waveform(key, shot, beam, kernel, s, v, noise_var, n_len, saturation, out):  # pragma: no cover
    """The noisy filtered waveform of each shot in one pass (``waveform._noisy``, step 3).

    x_k = s_k + sqrt(v_k + noise_var) u_k, u_k = sum_j c_j z_{k + j} with z_j the unit normal
    number ``ndtri(counter_uniform(key, shot, beam, j))``; clipped at ``saturation`` (NaN: no
    clipping) and 0 from ``n_len`` on. The same arithmetic, in the same order, as
    :func:`sim.seeding.counter_uniform`, ``scipy.special.ndtri`` (:func:`ndtri`), a tap-ordered
    FIR sum and the numpy expression of the definition, so the values are identical bit for bit
    (tested).

    Parameters
    ----------
    key : uint64
    shot, beam : (n,) int64, >= 0
    kernel : (2 h + 1,) float64
        Noise colouring taps.
    s, v : (n, L) float64
        Expected signal [pe-eq] and its shot-noise variance [pe-eq^2].
    noise_var : (n,) float64
        Signal-free noise variance of each shot [pe-eq^2].
    n_len : (n,) int64
    saturation : float
        Clipping level [pe-eq]; NaN for none.
    out : (n, L) float64, out
    """
    k2 = np.uint64(0xC2B2AE3D27D4EB4F)
    k3 = np.uint64(0x165667B19E3779F9)
    k4 = np.uint64(0xD6E8FEB86659FD93)
    scale = 1.0 / 9007199254740992.0
    n, length = s.shape
    m = kernel.shape[0]
    clip = saturation == saturation
    z = np.empty(length + m)
    acc = np.empty(length)
    for i in range(n):
        base = np.uint64(shot[i]) * k2 + np.uint64(beam[i]) * k3
        nl = n_len[i]
        # the uniforms (a loop of integer arithmetic, vectorised), then their normal numbers
        for j in range(nl + m - 1):
            h = _mix64(base + np.uint64(j) * k4 + key)
            z[j] = (float(h >> np.uint64(11)) + 0.5) * scale
        for j in range(nl + m - 1):
            z[j] = ndtri(z[j])
        # tap-major: each acc[k] adds its taps in order j = 0, 1, ..., while the loop over k
        # is free of dependencies and vectorises
        for k in range(nl):
            acc[k] = 0.0
        for j in range(m):
            c = kernel[j]
            for k in range(nl):
                acc[k] += c * z[k + j]
        for k in range(nl):
            x = s[i, k] + math.sqrt(v[i, k] + noise_var[i]) * acc[k]
            if clip:
                x = min(x, saturation)
            out[i, k] = x
        for k in range(nl, length):
            out[i, k] = 0.0


@njit(nogil=True, cache=True)
def window_sums(x, var, mask, n_len, dr, out):  # pragma: no cover
    """Per shot, sequential sums over the masked samples j < n_len[i] (independent of the padding):
    out[i] = (sum x, sum x rho, sum var), rho = j dr; then the second central moment in a second pass
    out[i, 3] = sum x (rho - centroid)^2.

    Parameters
    ----------
    x, var : (n, L) float64
    mask : (n, L) bool
    n_len : (n,) int64
    dr : float
    out : (n, 4) float64, out
    """
    for i in range(x.shape[0]):
        e = 0.0
        m1 = 0.0
        vs = 0.0
        for j in range(n_len[i]):
            if mask[i, j]:
                e += x[i, j]
                m1 += x[i, j] * (j * dr)
                vs += var[i, j]
        c = m1 / e if e != 0.0 else np.nan
        m2 = 0.0
        for j in range(n_len[i]):
            if mask[i, j]:
                d = j * dr - c
                m2 += x[i, j] * d * d
        out[i, 0] = e
        out[i, 1] = c
        out[i, 2] = vs
        out[i, 3] = m2 / e if e != 0.0 else np.nan


# ------------------------------------------------------------------ photon counting: individual events

_K2 = 0xC2B2AE3D27D4EB4F
_K3 = 0x165667B19E3779F9
_K4 = 0xD6E8FEB86659FD93


@njit(nogil=True, cache=True)
def _uniform(key, base, idx):  # pragma: no cover
    """:func:`sim.seeding.counter_uniform` of (shot, beam, idx) with base = shot K2 + beam K3."""
    h = _mix64(base + np.uint64(idx) * np.uint64(_K4) + key)
    return (float(h >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@njit(nogil=True, cache=True)
def _linear_inverse(u, a, b):  # pragma: no cover
    """x in [0, 1] with G(x) = u, G the CDF of the density prop. to a + (b - a) x on [0, 1] (a, b >= 0)."""
    den = a + math.sqrt(a * a + u * (b * b - a * a))
    if den <= 0.0:
        return u
    x = u * (a + b) / den
    return min(max(x, 0.0), 1.0)


@njit(nogil=True, cache=True)
def _mass_inverse(m, a, b):  # pragma: no cover
    """x >= 0 with a x + (b - a) x^2 / 2 = m (mass m >= 0 of the linear intensity a..b over a cell of length 1)."""
    den = a + math.sqrt(max(a * a + 2.0 * (b - a) * m, 0.0))
    if den <= 0.0:
        return 0.0
    return 2.0 * m / den


#: Largest mean drawn by the compiled Poisson inverse CDF (larger ones are drawn by scipy, see
#: :func:`sim.sensor.photon_counting.simulate_events`).
POISSON_INVERSE_MAX_MEAN = 30.0


@njit(nogil=True, cache=True)
def _poisson_inverse(u, mu):  # pragma: no cover
    """Smallest j with P(X <= j) >= u for X ~ Poisson(mu <= 30): sequential search from 0."""
    p = math.exp(-mu)
    cdf = p
    j = 0
    while u > cdf and j < 1000:
        j += 1
        p *= mu / j
        cdf += p
        if p < 1e-300 and j > mu:
            break
    return j


@njit(nogil=True, cache=True)
def _coincide(t, k, tau, buf, st, out):  # pragma: no cover
    """Feed one registered event time t (ascending) to the k-coincidence detector.

    st = [n in buffer, head]; out = [first completion time, start of the last completed
    coincidence]. buf holds the k - 1 previous registered times (ring buffer)."""
    if k == 1:
        if out[0] != out[0]:
            out[0] = t
        out[1] = t
        return
    km1 = k - 1
    nb = st[0]
    head = st[1]
    if nb == km1:
        oldest = buf[head]
        if t - oldest <= tau:
            if out[0] != out[0]:
                out[0] = t
            out[1] = oldest
        buf[head] = t
        st[1] = (head + 1) % km1
    else:
        buf[(head + nb) % km1] = t
        st[0] = nb + 1


@njit(nogil=True, cache=True)
def photon_events(lam, bg, c_lo, c_hi, counts, k, tau, dead, key_counts, key_up, key_down, key_live, shot, beam,
                  hist, out):  # pragma: no cover
    """Registered photo-events of each shot, their k-coincidences and their histogram.

    Time in half-cells of the internal grid: node m of ``lam`` is at time m, half-cell c is
    [c, c + 1) and belongs to histogram bin c // 2. The raw intensity is linear within a
    half-cell between its node values lam[i, c] + bg[i] and lam[i, c + 1] + bg[i].

    Dead time 0: the raw count of half-cell c is the Poisson inverse CDF of the uniform
    (shot, beam, c) of ``key_counts`` (or given in ``counts`` where >= 0: means above 30); within a
    half-cell the sorted event times are uniform order statistics (sequential method, one
    uniform each, ascending from the start: U_(m+1) = 1 - (1 - U_(m)) V^(1 / (n - m))) mapped
    through the half-cell's CDF. A half-cell with n > 2 k events no longer than tau needs
    only its first k events (the k-th completes a coincidence if none did before) and its
    last k (descending, conditional on the k-th: the others are uniform above it): the
    middle events change neither the first nor the last coincidence. Dead time > 0: registered
    events by time rescaling: after each event at t the channel is live again at t + dead and
    the next registered event is where the raw cumulative intensity has grown by an Exp(1)
    (one uniform per registered event); raw events in the dead interval are lost.

    Parameters
    ----------
    lam : (n, M) float64
        Expected signal events per half-cell length at each node.
    bg : (n,) float64
        Background + dark events per half-cell length.
    c_lo, c_hi : (n,) int64
        Half-cells [c_lo, c_hi) simulated (c_hi <= M - 1; c_hi <= c_lo: none).
    counts : (n, M - 1) int64
        Raw events per half-cell drawn outside (>= 0) or -1: draw here (dead time 0 only; else any array).
    k : (n,) int64
        Coincidence threshold (>= 1).
    tau, dead : float
        Coincidence window and dead time [half-cells].
    key_counts, key_up, key_down, key_live : uint64
        Stream keys (:func:`sim.seeding.stream_key`) of the counts and of the ascending, descending and
        live-time event draws.
    shot, beam : (n,) int64
    hist : (n, L) float64, zeroed, out
        Registered events per bin (bin j = half-cells 2 j and 2 j + 1).
    out : (n, 3) float64, out
        First coincidence time (k-th event), start of the last coincidence (its first event)
        [half-cells; NaN = none], number of registered events.
    """
    k2 = np.uint64(_K2)
    k3 = np.uint64(_K3)
    kmax = 1
    for i in range(k.shape[0]):
        kmax = max(kmax, k[i])
    buf = np.empty(kmax)
    tops = np.empty(kmax)
    st = np.zeros(2, dtype=np.int64)
    res = np.empty(2)
    nbins = hist.shape[1]
    for i in range(lam.shape[0]):
        base = np.uint64(shot[i]) * k2 + np.uint64(beam[i]) * k3
        ki = k[i]
        st[0] = 0
        st[1] = 0
        res[0] = np.nan
        res[1] = np.nan
        n_reg = 0.0
        b = bg[i]
        if dead <= 0.0:
            for c in range(c_lo[i], c_hi[i]):
                nc = counts[i, c]
                if nc < 0:
                    mu = 0.5 * (lam[i, c] + lam[i, c + 1]) + b
                    nc = _poisson_inverse(_uniform(key_counts, base, np.uint64(c)), mu) if mu > 0.0 else 0
                if nc <= 0:
                    continue
                j = c // 2
                if j < nbins:
                    hist[i, j] += nc
                n_reg += nc
                a0 = lam[i, c] + b
                a1 = lam[i, c + 1] + b
                cbase = np.uint64(c) << np.uint64(32)
                if nc <= 2 * ki or tau < 1.0:
                    x = 0.0
                    for m in range(nc):
                        v = _uniform(key_up, base, cbase | np.uint64(m))
                        x = 1.0 - (1.0 - x) * v ** (1.0 / (nc - m))
                        _coincide(c + _linear_inverse(x, a0, a1), ki, tau, buf, st, res)
                else:
                    x = 0.0
                    for m in range(ki):
                        v = _uniform(key_up, base, cbase | np.uint64(m))
                        x = 1.0 - (1.0 - x) * v ** (1.0 / (nc - m))
                        _coincide(c + _linear_inverse(x, a0, a1), ki, tau, buf, st, res)
                    rem = nc - ki
                    y = 1.0
                    for m in range(ki):
                        v = _uniform(key_down, base, cbase | np.uint64(m))
                        y = x + (y - x) * v ** (1.0 / (rem - m))
                        tops[ki - 1 - m] = y
                    for m in range(ki):
                        _coincide(c + _linear_inverse(tops[m], a0, a1), ki, tau, buf, st, res)
        else:
            pos = float(c_lo[i])
            end = c_hi[i]
            n_ev = 0
            while pos < end:
                e = -math.log(_uniform(key_live, base, np.uint64(n_ev)))
                n_ev += 1
                c = int(math.floor(pos))
                x0 = pos - c
                t = -1.0
                while c < end:
                    a0 = lam[i, c] + b
                    a1 = lam[i, c + 1] + b
                    m0 = a0 * x0 + 0.5 * (a1 - a0) * x0 * x0
                    mc = 0.5 * (a0 + a1)
                    if m0 + e <= mc:
                        t = c + min(max(_mass_inverse(m0 + e, a0, a1), x0), 1.0)
                        break
                    e -= mc - m0
                    c += 1
                    x0 = 0.0
                if t < 0.0:
                    break
                j = int(t) // 2
                if j < nbins:
                    hist[i, j] += 1.0
                n_reg += 1.0
                _coincide(t, ki, tau, buf, st, res)
                pos = t + dead
        out[i, 0] = res[0]
        out[i, 1] = res[1]
        out[i, 2] = n_reg


@njit(nogil=True, cache=True)
def _expected_count(centre, weight, i, n_r, t, sigma):  # pragma: no cover
    """sum_j N_j Phi((t - c_j) / sigma) of shot i."""
    acc = 0.0
    for j in range(n_r):
        w = weight[i, j]
        if w > 0.0:
            acc += w * 0.5 * math.erfc(-(t - centre[i, j]) / (sigma * math.sqrt(2.0)))
    return acc


@njit(nogil=True, cache=True)
def _window_count(centre, weight, i, n_r, t, sigma, tau, k, total, forward):  # pragma: no cover
    """Expected events in (t - tau, t] (forward) or [t, t + tau) (backward); k = 1: since the start / until the end."""
    if forward:
        c1 = _expected_count(centre, weight, i, n_r, t, sigma)
        if k == 1:
            return c1
        return c1 - _expected_count(centre, weight, i, n_r, t - tau, sigma)
    c0 = _expected_count(centre, weight, i, n_r, t, sigma)
    if k == 1:
        return total - c0
    return _expected_count(centre, weight, i, n_r, t + tau, sigma) - c0


@njit(nogil=True, cache=True)
def _bisect_reach(centre, weight, i, n_r, sigma, tau, k, total, fwd, a, b):  # pragma: no cover
    """Boundary between a (window count < k) and b (>= k), 60 bisections."""
    kv = float(k)
    for _ in range(60):
        mid = 0.5 * (a + b)
        if _window_count(centre, weight, i, n_r, mid, sigma, tau, k, total, fwd) >= kv:
            b = mid
        else:
            a = mid
    return 0.5 * (a + b)


@njit(nogil=True, cache=True)
def _first_reach(centre, weight, i, n_r, sigma, tau, k, total, fwd, t0, step, n_step):  # pragma: no cover
    """First time (forward) / last time (backward) from t0 in steps of +/- step at which the window
    count reaches k; a grid maximum below k is refined by golden-section search (a peak between
    nodes that reaches k is not missed). NaN if never."""
    kv = float(k)
    sgn = 1.0 if fwd else -1.0
    v0 = _window_count(centre, weight, i, n_r, t0, sigma, tau, k, total, fwd)
    if v0 >= kv:
        return t0
    t_prev2 = t0
    v_prev2 = v0
    t_prev = t0 + sgn * step
    v_prev = _window_count(centre, weight, i, n_r, t_prev, sigma, tau, k, total, fwd)
    if v_prev >= kv:
        return _bisect_reach(centre, weight, i, n_r, sigma, tau, k, total, fwd, t0, t_prev)
    g = 0.6180339887498949
    for s in range(2, n_step + 1):
        t = t0 + sgn * s * step
        v = _window_count(centre, weight, i, n_r, t, sigma, tau, k, total, fwd)
        if v >= kv:
            return _bisect_reach(centre, weight, i, n_r, sigma, tau, k, total, fwd, t_prev, t)
        if v_prev >= v_prev2 and v_prev >= v and v_prev > 0.0:  # a local maximum in [t_prev2, t]
            a, b = t_prev2, t
            c = b - g * (b - a)
            d = a + g * (b - a)
            fc = _window_count(centre, weight, i, n_r, c, sigma, tau, k, total, fwd)
            fd = _window_count(centre, weight, i, n_r, d, sigma, tau, k, total, fwd)
            for _ in range(60):
                if fc >= kv or fd >= kv:
                    break
                if fc > fd:
                    b, d, fd = d, c, fc
                    c = b - g * (b - a)
                    fc = _window_count(centre, weight, i, n_r, c, sigma, tau, k, total, fwd)
                else:
                    a, c, fc = c, d, fd
                    d = a + g * (b - a)
                    fd = _window_count(centre, weight, i, n_r, d, sigma, tau, k, total, fwd)
            if fc >= kv or fd >= kv:
                top = c if fc >= kv else d
                return _bisect_reach(centre, weight, i, n_r, sigma, tau, k, total, fwd, t_prev2, top)
        t_prev2, v_prev2 = t_prev, v_prev
        t_prev, v_prev = t, v
    return np.nan


@njit(nogil=True, cache=True)
def expected_coincidences(centre, weight, total, t_lo, t_hi, k, sigma, tau, out):  # pragma: no cover
    """Noise-free photon counting: first time the expected events in the trailing window (t - tau, t]
    reach k, and the latest window start s with k expected events in [s, s + tau) (k = 1: since the
    start of the echo / until its end). Scan of a grid of step sigma / 4 over [t_lo, t_hi] (grid
    maxima refined by golden-section search), then 60 bisections on the exact erf sums of the
    Gaussian rays (no grid error).

    Parameters
    ----------
    centre, weight : (n, r) float64
        Ray centres [any time unit] and expected events (0: skip).
    total : (n,) float64
        Total expected events of each shot.
    t_lo, t_hi : (n,) float64
        Search interval.
    k : (n,) int64
    sigma, tau : float
        Pulse rms and coincidence window (same unit as ``centre``).
    out : (n, 2) float64, out
        First and last times (NaN: never reached).
    """
    n, n_r = centre.shape
    step = 0.25 * sigma
    for i in range(n):
        out[i, 0] = np.nan
        out[i, 1] = np.nan
        if not t_hi[i] > t_lo[i]:
            continue
        n_step = int(math.ceil((t_hi[i] - t_lo[i]) / step))
        out[i, 0] = _first_reach(centre, weight, i, n_r, sigma, tau, k[i], total[i], True, t_lo[i], step, n_step)
        out[i, 1] = _first_reach(centre, weight, i, n_r, sigma, tau, k[i], total[i], False, t_hi[i], step, n_step)


_WARM_UP: threading.Thread | None = None



@njit(nogil=True, cache=True)
def crossing_indices(x, v_eff, region, lo, hi, kf, kl):  # pragma: no cover - compiled
    """Sample indices of :func:`sim.sensor.discriminators.crossings` per row, in one pass.

    Parameters
    ----------
    x : (n, m) float64
        Waveforms.
    v_eff : (n,) float64
        Threshold of each row.
    region : (n, m) bool
        Samples that may cross.
    lo, hi : (n,) int64
        First and last sample of each row's echo region.
    kf, kl : (n,) int64, out
        First up-crossing: the first sample of ``region`` at or above ``v_eff`` whose
        predecessor is below it (or that is ``lo``), 0 if none; last down-crossing: the last
        such sample whose successor is below it (or that is ``hi``), ``m - 1`` if none (the
        values ``np.argmax`` gives the numpy definition).

    Returns
    -------
    (n,) bool
        Whether a row has an up-crossing.
    """
    n, m = x.shape
    fired = np.zeros(n, np.bool_)
    for i in range(n):
        v = v_eff[i]
        kf[i], kl[i] = 0, m - 1
        for j in range(m):
            if region[i, j] and x[i, j] >= v and (j == 0 or not x[i, j - 1] >= v or j == lo[i]):
                kf[i] = j
                fired[i] = True
                break
        for j in range(m - 1, -1, -1):
            if region[i, j] and x[i, j] >= v and (j == m - 1 or not x[i, j + 1] >= v or j == hi[i]):
                kl[i] = j
                break
    return fired


@njit(nogil=True, cache=True)
def masked_argmax(x, region, out):  # pragma: no cover - compiled
    """``np.argmax(np.where(region, x, -np.inf), axis=1)`` into ``out`` (n,), in one pass: the
    first largest sample of ``region`` (the first NaN if any; 0 for an empty region)."""
    n, m = x.shape
    for i in range(n):
        best, k = -np.inf, 0
        for j in range(m):
            y = x[i, j] if region[i, j] else -np.inf
            if y != y:  # NaN: numpy's argmax takes the first one
                k = j
                break
            if y > best:
                best, k = y, j
        out[i] = k


def warm_up() -> threading.Thread:
    """Compile (a machine's first run) or load the kernels in a background thread.

    Each kernel is called on an empty batch with the argument types
    :mod:`sim.sensor.waveform` passes, so the pulses find them ready; callers start this while
    other work runs (the terrain mesh and BVH), after any compiled work of their own that must
    not wait for numba's compile lock. Idempotent.

    Returns
    -------
    threading.Thread
    """
    global _WARM_UP
    if _WARM_UP is None:
        _WARM_UP = threading.Thread(target=_load_kernels, name="sim-wavekernels-warm-up", daemon=True)
        _WARM_UP.start()
    return _WARM_UP


def _load_kernels() -> None:
    e2, e1, i1 = np.empty((0, 1)), np.empty(0), np.empty(0, np.int64)
    gaussian_sums(e2, e2, i1, 1.0, 1.0, e1, 1.0, 1.0, e1, e2, e2)
    noisy_waveform(np.uint64(0), i1, i1, np.ones(1), e2, e2, e1, i1, 1.0, e2)
    ndtri_is_scipys()
    window_sums(e2, e2, np.empty((0, 1), np.bool_), i1, 1.0, np.empty((0, 4)))
    crossing_indices(e2, e1, np.empty((0, 1), np.bool_), i1, i1, i1.copy(), i1.copy())
    masked_argmax(e2, np.empty((0, 1), np.bool_), i1.copy())
