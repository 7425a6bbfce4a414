"""Photon-counting detection statistics: k-of-window coincidences of Poisson photo-events.

Pure, vectorised functions for a photon-counting receiver without a digitiser bin: photo-events
(signal pulse + solar background + dark counts) are a Poisson process, the detector channel is
non-paralysable with dead time tau_d (events within tau_d of a registered one are lost and do not
extend it), and a detection is the k-th of k registered events within the coincidence window tau.

- :func:`photon_counting_window_probability`: P(N >= k) in one fixed window;
- :func:`coincidence_hazard`: Naus' scan-statistic hazard per event of the first k-coincidence of
  a stationary Poisson process, from his closed forms of Q2 and Q3;
- :func:`live_window_s`: the live window w' = tau - (k - 1) tau_d that maps the dead-time channel
  onto the raw process;
- :func:`photon_counting_false_alarm_rate_hz` / :func:`photon_counting_false_alarm_probability`:
  the rate of first background k-coincidences (exact for k = 1 and, by the defective renewal
  equation, k = 2) and the probability of one in a gate;
- :func:`photon_counting_detection_probability`: the same hazard applied locally along an echo
  profile ("local Naus"), with the best single window as a lower bound;
- :func:`photon_counting_threshold_for_false_alarm_rate`: the smallest k meeting a false-alarm rate;
- :func:`window_counts`: expected events in the trailing window on a uniform grid.

:class:`sim.sensor.detection.DetectorParams` holds the receiver settings; :mod:`sim.sensor.photon_counting`
simulates the individual photo-events and tests/test_photon_counting.py checks each function here
against that simulation.

References
----------
Degnan, J. J. (2002). Photon-counting multikilohertz microlaser altimeters for airborne and
spaceborne topographic measurements. J. Geodyn. 34, 503-549. doi:10.1016/S0264-3707(02)00045-5
Naus, J. I. (1982). Approximations for distributions of scan statistics. J. Am. Stat. Assoc.
77(377), 177-183. doi:10.1080/01621459.1982.10477783
Glaz, J., Naus, J., Wallenstein, S. (2001). Scan Statistics. Springer, New York, sec. 2.
doi:10.1007/978-1-4757-3460-7
Mueller, J. W. (1973). Dead-time problems. Nucl. Instrum. Methods 112, 47-57.
doi:10.1016/0029-554X(73)90773-8
Cox, D. R. (1962). Renewal Theory. Methuen, London, sec. 9.2 (defective renewal equation).
"""

from __future__ import annotations

import numpy as np
from scipy.special import gammainc, gammaln, xlogy

from sim.sensor.linkbudget import as_float_array, check_value

__all__ = [
    "photon_counting_window_probability",
    "coincidence_hazard",
    "live_window_s",
    "window_counts",
    "photon_counting_false_alarm_rate_hz",
    "photon_counting_false_alarm_probability",
    "photon_counting_detection_probability",
    "photon_counting_threshold_for_false_alarm_rate",
]


def _poisson_sf(k, mu):
    """P(X >= k) for X ~ Poisson(mu), k integer >= 0 (regularised lower gamma P(k, mu))."""
    k = np.asarray(k, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        p = gammainc(np.maximum(k, 1.0), np.maximum(mu, 0.0))
    p = np.where(mu <= 0.0, 0.0, p)
    return np.where(k <= 0.0, 1.0, p)


def _poisson_pmf(j, mu):
    """P(X = j) for X ~ Poisson(mu); 0 for j < 0 (j integer valued, mu >= 0)."""
    j = np.asarray(j, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        p = np.exp(xlogy(j, mu) - mu - gammaln(np.maximum(j, 0.0) + 1.0))
    p = np.where(mu <= 0.0, (j == 0).astype(np.float64), p)
    return np.where(j < 0, 0.0, p)


def _poisson_cdf(j, mu):
    """P(X <= j) for X ~ Poisson(mu); 0 for j < 0."""
    j = np.asarray(j, dtype=np.float64)
    return np.where(j < 0, 0.0, 1.0 - _poisson_sf(j + 1.0, mu))


def _check_counts(name: str, k) -> np.ndarray:
    k = as_float_array(k)
    if np.any(k < 1) or np.any(k != np.round(k)):
        raise ValueError(f"{name}={k.ravel()[0]!r}; allowed integers >= 1 (photo-events in the coincidence window)")
    return k


def photon_counting_window_probability(*, signal_pe, background_pe, threshold_counts):
    """P(N >= k) for N ~ Poisson(N_s + N_b): k or more photo-events in one fixed coincidence window.

    The probability that one *given* window (e.g. the one centred on the echo) holds a
    k-coincidence; a lower bound of the sliding-window probability
    :func:`photon_counting_detection_probability`, and equal to it when the window is much
    longer than the echo.

    Parameters
    ----------
    signal_pe, background_pe : (...) float
        Expected signal and background(+dark) photo-events in the window [pe].
    threshold_counts : (...) float
        k >= 1 [counts].

    Returns
    -------
    (...) float64
        1 - sum_{j<k} Poisson(j; N_s + N_b).

    References
    ----------
    Degnan, J. J. (2002). Photon-counting multikilohertz microlaser altimeters for airborne and
    spaceborne topographic measurements. J. Geodyn. 34, 503-549. doi:10.1016/S0264-3707(02)00045-5
    """
    k = _check_counts("threshold_counts", threshold_counts)
    n = check_value("signal_pe", signal_pe, lo=0.0) + check_value("background_pe", background_pe, lo=0.0)
    return _poisson_sf(k, n)


def _naus_log_ratio(k: int, psi: np.ndarray) -> np.ndarray:
    """ln(Q3 / Q2) of Naus (1982) for a Poisson process of psi expected events per window, k >= 2.

    Q_L = P(no k events within any window in L windows). Computed from the complements
    1 - Q_L (sums of O(psi^k) terms, no cancellation at small psi) while those are < 1/2.
    Poisson terms p(j), j <= 2 k, from logs; F(j) = sum_{i <= j} p(i) (positive sums) and
    P(X >= k) from the regularised gamma function.
    """
    psi = np.asarray(psi, dtype=np.float64)
    with np.errstate(divide="ignore"):
        lpsi = np.log(psi)
    pm = [np.exp(j * lpsi - psi - gammaln(j + 1.0)) if j > 0 else np.exp(-psi) for j in range(2 * k + 1)]
    cum = [pm[0]]
    for j in range(1, k):
        cum.append(cum[-1] + pm[j])
    zero = np.zeros_like(psi)
    p = lambda j: pm[j] if j >= 0 else zero  # noqa: E731
    f = lambda j: cum[j] if j >= 0 else zero  # noqa: E731
    g = _poisson_sf(k, psi)  # P(X >= k)
    pk = p(k)
    t2 = (k - 1) * pk * p(k - 2) + (k - 1 - psi) * pk * f(k - 3)
    a1 = 2.0 * pk * f(k - 1) * ((k - 1) * f(k - 2) - psi * f(k - 3))
    a2 = 0.5 * pk * pk * ((k - 1) * (k - 2) * f(k - 3) - 2.0 * (k - 2) * psi * f(k - 4) + psi * psi * f(k - 5))
    a3 = np.zeros_like(psi)
    a4 = np.zeros_like(psi)
    for r in range(1, k):
        a3 = a3 + p(2 * k - r) * f(r - 1) ** 2
        if r >= 2:
            a4 = a4 + p(2 * k - r) * p(r) * ((r - 1) * f(r - 2) - psi * f(r - 3))
    c2 = 2.0 * g - g * g + t2  # 1 - Q2
    c3 = 3.0 * g - 3.0 * g * g + g ** 3 + a1 - a2 - a3 + a4  # 1 - Q3
    with np.errstate(divide="ignore", invalid="ignore"):
        small = np.log1p(-c3) - np.log1p(-c2)
        fk = f(k - 1)
        q2 = fk * fk - t2
        q3 = fk ** 3 - a1 + a2 + a3 - a4
        large = np.log(q3 / q2)
    return np.where(c3 < 0.5, small, np.where((q2 > 0) & (q3 > 0), large, -np.inf))


def coincidence_hazard(*, threshold_counts, window_mean_counts):
    """Per-event probability that a photo-event completes the first k-coincidence (stationary Poisson).

    For a stationary Poisson process with psi = r tau expected events per coincidence window
    tau, Naus' product approximation P(no k events within any window over L windows)
    ~ Q2 (Q3 / Q2)^(L - 2) gives the rate of first coincidences nu = -ln(Q3 / Q2) / tau, i.e.
    the hazard per event h_k(psi) = -ln(Q3 / Q2) / psi, with Naus' closed forms of Q2 (exact)
    and Q3 (Glaz, Naus & Wallenstein 2001, p. 28). Limits: h_1 = 1; h_k -> Poisson(k-1; psi)
    for psi -> 0. For k = 2 it matches the exact renewal result (psi - W(psi)) / psi (W
    Lambert's function; no two events closer than tau) to 0.2 % at psi <= 1 and 0.5 % at
    psi = 5 (tests/test_photon_counting.py checks the rates against the event simulation).

    Parameters
    ----------
    threshold_counts : (...) float
        k >= 1 [counts].
    window_mean_counts : (...) float
        psi >= 0, expected events per coincidence window [counts].

    Returns
    -------
    (...) float64
        h_k(psi) in [0, 1].

    References
    ----------
    Naus, J. I. (1982). Approximations for distributions of scan statistics. J. Am. Stat. Assoc.
    77(377), 177-183. doi:10.1080/01621459.1982.10477783
    Glaz, J., Naus, J., Wallenstein, S. (2001). Scan Statistics. Springer, New York, sec. 2.
    doi:10.1007/978-1-4757-3460-7
    """
    k = _check_counts("threshold_counts", threshold_counts)
    psi = check_value("window_mean_counts", window_mean_counts, lo=0.0)
    k, psi = np.broadcast_arrays(k, psi)
    out = np.ones(k.shape)
    for kv in np.unique(k):
        m = k == kv
        if kv == 1:
            continue
        ps = psi[m]
        with np.errstate(divide="ignore", invalid="ignore"):
            h = -_naus_log_ratio(int(kv), np.maximum(ps, 1e-300)) / np.maximum(ps, 1e-300)
        out[m] = np.where(ps > 0.0, np.clip(np.nan_to_num(h, nan=1.0, posinf=1.0), 0.0, 1.0), 0.0)
    return out


def live_window_s(*, coincidence_window_s, dead_time_s, threshold_counts):
    """Live length w' = tau - (k - 1) tau_d of the coincidence window [s] (may be <= 0).

    With a non-paralysable dead time tau_d, consecutive registered events are tau_d + E_i apart
    (E_i the live waiting times, exponential for a Poisson process); k registered events lie
    within tau exactly when the k - 1 live waiting times sum to <= w'. The registered process
    is the raw Poisson process run on live time, so its k-coincidences are those of the raw
    process with the window w', and each live second is 1 + r tau_d real seconds.
    """
    k = _check_counts("threshold_counts", threshold_counts)
    tau = check_value("coincidence_window_s", coincidence_window_s, lo=0.0, lo_open=True)
    td = check_value("dead_time_s", dead_time_s, lo=0.0)
    return np.where(k == 1, tau, tau - (k - 1.0) * td)


def _k2_dead_time_rate(r, w_live, td):
    """Exact decay rate theta of P(no 2-coincidence by T) for a non-paralysable channel live at 0.

    Registrations after the first are tau_d + E apart (E ~ Exp(r)); none has formed a
    coincidence iff every E > w'. The defective renewal equation int_{w'}^inf r e^(-r x)
    e^(theta (tau_d + x)) dx = 1 gives (r - theta) e^((r - theta) w') = r e^(theta tau_d)
    (tau_d = 0: (r - theta) w = W(r w), Lambert's W), solved by bisection (its left side
    minus the right is decreasing in theta on [0, r]).
    """
    lo = np.zeros_like(r)
    hi = r.copy()
    for _ in range(200):
        th = 0.5 * (lo + hi)
        with np.errstate(over="ignore", invalid="ignore"):
            f = (r - th) * np.exp((r - th) * w_live) - r * np.exp(th * td)
        lo = np.where(f > 0, th, lo)
        hi = np.where(f > 0, hi, th)
    return 0.5 * (lo + hi)


def photon_counting_false_alarm_rate_hz(*, background_rate_hz, threshold_counts, coincidence_window_s,
                                        dead_time_s=0.0):
    """Rate of the first k-coincidence of background + dark photo-events on a live channel [1/s].

    The decay rate nu of P(no coincidence in a gate of length T) ~ exp(-nu T), the law the
    simulator draws the first false alarm from. k = 1: nu = r (the first event registers).
    k = 2: exact, :func:`_k2_dead_time_rate` (Lambert-W form without dead time). k >= 3: Naus'
    per-event hazard on the live window, nu = r / (1 + r tau_d) x h_k(r w') with w' of
    :func:`live_window_s` (exact without dead time up to Naus' approximation; with it, the
    live-time share 1 / (1 + r tau_d) of the unconditioned process: for k = 2 this mapping is
    within 0.3 % of the exact rate at r tau_d = 0.03 and 7 % low at r tau_d = 0.2). 0 if
    w' <= 0 and k >= 2: k registered events can never fit. No bin width enters.

    Parameters
    ----------
    background_rate_hz : (...) float
        Raw photo-event rate r >= 0 (solar background + dark counts) [1/s].
    threshold_counts : (...) float
        k >= 1 [counts].
    coincidence_window_s : (...) float
        tau > 0 [s].
    dead_time_s : (...) float
        Non-paralysable dead time tau_d >= 0 [s].

    Returns
    -------
    (...) float64
        [1/s].

    References
    ----------
    Naus (1982), doi:10.1080/01621459.1982.10477783
    Mueller, J. W. (1973). Dead-time problems. Nucl. Instrum. Methods 112, 47-57.
    doi:10.1016/0029-554X(73)90773-8
    Cox, D. R. (1962). Renewal Theory. Methuen, London, sec. 9.2 (defective renewal equation).
    """
    r = check_value("background_rate_hz", background_rate_hz, lo=0.0)
    k = _check_counts("threshold_counts", threshold_counts)
    td = check_value("dead_time_s", dead_time_s, lo=0.0)
    w = live_window_s(coincidence_window_s=coincidence_window_s, dead_time_s=td, threshold_counts=k)
    r, k, td, w = np.broadcast_arrays(r, k, td, w)
    h = coincidence_hazard(threshold_counts=k, window_mean_counts=r * np.maximum(w, 0.0))
    nu = np.where(w > 0.0, r / (1.0 + r * td) * h, 0.0)
    nu = np.where(k == 1, r, nu)
    two = (k == 2) & (w > 0.0) & (r * w > 1e-6)
    if np.any(two):
        nu = nu.copy()
        nu[two] = _k2_dead_time_rate(r[two], w[two], td[two])
    return nu


def photon_counting_false_alarm_probability(*, background_rate_hz, threshold_counts, coincidence_window_s,
                                            duration_s, dead_time_s=0.0):
    """P(at least one background k-coincidence in a gate of ``duration_s``) = 1 - exp(-nu T).

    nu from :func:`photon_counting_false_alarm_rate_hz` (Naus' form without its boundary factor
    Q2 (Q2 / Q3)^2 = 1 + O(psi^k); the simulator draws the first false alarm from the same
    exponential law).

    Parameters
    ----------
    background_rate_hz, threshold_counts, coincidence_window_s, dead_time_s : (...) float
        As :func:`photon_counting_false_alarm_rate_hz`.
    duration_s : (...) float
        Gate length T >= 0 [s].

    Returns
    -------
    (...) float64
        Probability in [0, 1].

    References
    ----------
    Naus (1982), doi:10.1080/01621459.1982.10477783
    """
    nu = photon_counting_false_alarm_rate_hz(background_rate_hz=background_rate_hz, threshold_counts=threshold_counts,
                                             coincidence_window_s=coincidence_window_s, dead_time_s=dead_time_s)
    t = check_value("duration_s", duration_s, lo=0.0)
    return -np.expm1(-nu * t)


def photon_counting_detection_probability(*, signal_rate_hz, background_rate_hz, time_step_s, threshold_counts,
                                          coincidence_window_s, dead_time_s=0.0, valid=None):
    """P(a k-coincidence occurs) for photo-events of rate lambda(t) = signal(t) + r_b on a uniform grid.

    Inhomogeneous Poisson photo-events (signal pulse + background + dark), a non-paralysable
    channel live at the start, detection at the k-th of k registered events within tau.
    Naus' stationary hazard (:func:`coincidence_hazard`) applied to the local window content
    ("local Naus"):

        S = exp(-sum_j lambda_j l_j h_k(psi_j) dt),   psi_j = (w' / tau) int_{t_j - tau}^{t_j} lambda dt,
        P_d = max(1 - S, P(Poisson(max_j psi_j) >= k))   (second term for tau_d = 0, k >= 2),

    with the trapezoid cumulative of lambda, the live window w' of :func:`live_window_s` and
    the probability that the channel is live, l_j = exp(-int_{t_j - tau_d}^{t_j} (lambda_reg -
    r_b,reg) dt) / (1 + r_b tau_d), lambda_reg = lambda / (1 + lambda tau_d) (so that a pure
    background gives the stationary live-time mapping exactly; l = 1 for k = 1, whose first
    event always registers). The second term, the best single window, is a strict lower bound
    and exact for a window much longer than the echo. k = 1: P_d = 1 - exp(-int lambda dt),
    exact. Against the event simulation (tests/test_photon_counting.py), for a Gaussian echo of
    rms sigma and tau = FWHM = 2.35 sigma: below the simulated P_d by up to 0.04 (k = 2),
    0.08 (k = 3, 4); tau = FWHM / 2: within 0.03; tau >> the echo: exact; dead time 0.5-2 ns:
    below by up to 0.10. A lower bound in every case tested. No bin enters (grid step:
    trapezoid rule only). Events before the first node are not counted.

    Parameters
    ----------
    signal_rate_hz : (..., n_t) float
        Expected signal photo-event rate at the grid nodes [1/s].
    background_rate_hz : (...) float
        Raw background + dark rate r_b [1/s].
    time_step_s : float
        Grid step [s].
    threshold_counts : (...) float
        k >= 1 [counts].
    coincidence_window_s : float
        tau > 0 [s].
    dead_time_s : float
        tau_d >= 0 [s].
    valid : (..., n_t) bool, optional
        Nodes inside the profile (default all); lambda = 0 elsewhere.

    Returns
    -------
    (...) float64
        P_d in [0, 1].

    References
    ----------
    Naus (1982), doi:10.1080/01621459.1982.10477783
    Glaz, Naus & Wallenstein (2001), doi:10.1007/978-1-4757-3460-7
    Mueller (1973), doi:10.1016/0029-554X(73)90773-8
    """
    sig = check_value("signal_rate_hz", signal_rate_hz, lo=0.0)
    rb = check_value("background_rate_hz", background_rate_hz, lo=0.0) * np.ones(sig.shape[:-1])
    dt = float(check_value("time_step_s", time_step_s, lo=0.0, lo_open=True))
    td = float(check_value("dead_time_s", dead_time_s, lo=0.0))
    tau = float(check_value("coincidence_window_s", coincidence_window_s, lo=0.0, lo_open=True))
    k = np.broadcast_to(_check_counts("threshold_counts", threshold_counts), sig.shape[:-1])
    ok = np.ones(sig.shape, dtype=bool) if valid is None else np.broadcast_to(np.asarray(valid, dtype=bool), sig.shape)
    lam = np.where(ok, sig + rb[..., None], 0.0)
    w = live_window_s(coincidence_window_s=tau, dead_time_s=td, threshold_counts=k)
    psi = window_counts(lam * dt, window_steps=tau / dt) * (np.maximum(w, 0.0) / tau)[..., None]
    live = np.ones(lam.shape)
    if td > 0.0:
        rb_reg = (rb / (1.0 + rb * td))[..., None]
        extra = np.where(ok, lam / (1.0 + lam * td) - rb_reg, 0.0)
        live = np.exp(-window_counts(extra * dt, window_steps=td / dt)) / (1.0 + rb[..., None] * td)
    live = np.where((k == 1)[..., None], 1.0, live)
    use = (lam > 0.0) & (w > 0.0)[..., None]
    h = np.zeros(lam.shape)
    h[use] = coincidence_hazard(threshold_counts=np.broadcast_to(k[..., None], lam.shape)[use],
                                window_mean_counts=psi[use])
    p = -np.expm1(-_row_sum(lam * live * h) * dt)
    if td == 0.0:
        p = np.where(k > 1, np.maximum(p, _poisson_sf(k, np.max(psi, axis=-1, initial=0.0))), p)
    return p


def _row_sum(a) -> np.ndarray:
    """Sum over the last axis in index order (a sequential cumulative sum: trailing zero padding, as in
    a chunk of shots with windows of different lengths, changes no bit; numpy's pairwise sum would)."""
    a = np.asarray(a, dtype=np.float64)
    if a.shape[-1] == 0:
        return np.zeros(a.shape[:-1])
    return np.cumsum(a, axis=-1)[..., -1]


def window_counts(counts, *, window_steps):
    """Expected events in the trailing window (t - w, t] at each grid node.

    Trapezoid cumulative sum C of the node values (counts per grid step), and C(t) - C(t - w)
    with C linearly interpolated and 0 before the first node.

    Parameters
    ----------
    counts : (..., n_t) float
        Rate x grid step at each node [counts per step].
    window_steps : float or (...) float
        Window length in grid steps (>= 0).

    Returns
    -------
    (..., n_t) float64
    """
    c = np.asarray(counts, dtype=np.float64)
    cum = np.concatenate([np.zeros(c.shape[:-1] + (1,)), np.cumsum(0.5 * (c[..., 1:] + c[..., :-1]), axis=-1)],
                         axis=-1)
    n = c.shape[-1]
    x = np.arange(n, dtype=np.float64) - np.asarray(window_steps, dtype=np.float64)[..., None]
    shape = np.broadcast_shapes(cum.shape, x.shape)
    cum, x = np.broadcast_to(cum, shape), np.broadcast_to(x, shape)
    i0 = np.clip(np.floor(x), 0, n - 1).astype(np.int64)
    fr = np.clip(x - i0, 0.0, 1.0)
    c0 = np.take_along_axis(cum, i0, axis=-1)
    c1 = np.take_along_axis(cum, np.minimum(i0 + 1, n - 1), axis=-1)
    before = np.where(x < 0.0, 0.0, c0 + fr * (c1 - c0))
    return np.maximum(cum - before, 0.0)


def photon_counting_threshold_for_false_alarm_rate(*, false_alarm_rate_hz, background_rate_hz, coincidence_window_s,
                                                   dead_time_s=0.0, max_counts=1000):
    """Smallest integer k whose background coincidence rate (:func:`photon_counting_false_alarm_rate_hz`) is <= nu.

    Per second of gate, independent of any digitiser bin.

    Parameters
    ----------
    false_alarm_rate_hz : float
        Allowed rate nu > 0 [1/s].
    background_rate_hz : (...) float
        Raw background + dark photo-event rate [1/s].
    coincidence_window_s, dead_time_s : float
        tau > 0 and tau_d >= 0 [s].
    max_counts : int
        Search limit (ValueError if not reached).

    Returns
    -------
    (...) float64
        Threshold k [counts] (integer valued).
    """
    nu = float(check_value("false_alarm_rate_hz", false_alarm_rate_hz, lo=0.0, lo_open=True))
    r = check_value("background_rate_hz", background_rate_hz, lo=0.0)
    flat = r.ravel()
    out = np.zeros(flat.shape)
    todo = np.ones(flat.shape, dtype=bool)
    for k in range(1, int(max_counts) + 1):
        if not todo.any():
            break
        ok = photon_counting_false_alarm_rate_hz(background_rate_hz=flat[todo], threshold_counts=float(k),
                                                 coincidence_window_s=coincidence_window_s,
                                                 dead_time_s=dead_time_s) <= nu
        idx = np.flatnonzero(todo)[ok]
        out[idx] = k
        todo[idx] = False
    if todo.any():
        raise ValueError(f"false_alarm_rate_hz={nu!r} needs more than max_counts={max_counts}")
    return out.reshape(r.shape)
