"""Photon-counting receiver: individual photo-events, dead time and a k-coincidence first return.

The physical model (:class:`sim.sensor.detection.DetectorParams` with ``detector =
"photon_counting"``), independent of the digitiser:

1. Photo-events of each shot are an inhomogeneous Poisson process in time with rate
   lambda(t) = sum_i N_i phi(t - t_i; sigma_f) + r_b (each ray's N_i expected photoelectrons
   shaped as the transmitted Gaussian pulse; r_b solar background + dark count rate).
2. The detector channel (one per beam) is non-paralysable: after each registered event it is
   blind for ``dead_time_ns``; events in that time are lost and do not extend it. A stationary
   rate r registers r / (1 + r tau_d); k registered events span at least (k - 1) tau_d, so a
   single channel never makes a k-coincidence when tau < (k - 1) tau_d.
3. The first return fires at the k-th registered event when the k most recent registered
   events lie within the coincidence window tau (``coincidence_window_ns``, default the
   pulse FWHM; k = ``threshold_pe``; tau is irrelevant for k = 1). The last return is the
   first event of the last such coincidence. Each is walk-corrected to the echo centre
   (below) and the first return is quantised by ``tof_resolution_ns`` downstream.
4. The stored waveform (and the peak, average and width detectors) is the histogram of the
   registered events on the digitiser grid: a record, not a detector.

Simulation (:func:`sim.sensor._wavekernels.photon_events`), over each shot's whole waveform
window (from 5 sigma, or from where the expected signal falls to 1e-3 k events per pulse width,
before the first ray to as far after the last): event times are continuous. The
intensity is evaluated at half-steps h of the internal grid (h <= sigma / 4) and taken linear
between them (second order: within (h / sigma)^2 / 8 of the pulse at its peak, 0.8 % at most,
0.12 % for 6 ns pulses at 0.5 ns);
with no dead time the raw counts per half-cell are Poisson and the times within it sorted
uniform order statistics; with dead time the registered events are drawn directly by time
rescaling (Exp(1) steps of the cumulative intensity from each end of dead time). Every
uniform is :func:`sim.seeding.counter_uniform` of (seed, stream, shot, beam, index), so no
chunking or thread count changes a value. Background coincidences in the gate before and after
the window are drawn from Naus' rate (:func:`sim.sensor.coincidence.photon_counting_false_alarm_rate_hz`).
The channel is live at the window start (background registrations in the last tau_d before it,
probability ~ r tau_d, are neglected), and a coincidence window longer than the shot's window
sees the background of the window only.

Walk correction (the k-th event of a coincidence comes before the echo centre): with
N^ = registered events in the window minus the expected background there, noisy shots
add -sigma Phi^-1((k - 0.375) / (N^ + 0.25)) (Blom's approximation of the expected k-th order
statistic of N^ Gaussian event times; the last return mirrored); it is unbiased when the
first k events coincide (tau >= FWHM), early otherwise. Noise-free shots use the exact
expected-count rule (the time at which the expected events in the window reach k) and its
inverse for a Gaussian template, so they are exact. Measured on a flat plate (6 ns, no dead
time, k = 1 and 3, 3 to 1e5 pe): first, last, average and width-corrected returns within 3 cm
of the truth (sigma = 0.38 m). Not corrected: pile-up. Under dead time the registered count
N^ and the histogram are saturated (e.g. tau_d = 2 ns, 1e3 pe: first return 0.4-0.7 m early,
peak 1.2 m early), as a real saturated photon counter's are without a calibration table.

References
----------
Degnan, J. J. (2002). Photon-counting multikilohertz microlaser altimeters for airborne and
spaceborne topographic measurements. J. Geodyn. 34, 503-549. doi:10.1016/S0264-3707(02)00045-5
Mueller, J. W. (1973). Dead-time problems. Nucl. Instrum. Methods 112, 47-57.
doi:10.1016/0029-554X(73)90773-8
Brown, E. N., Barbieri, R., Ventura, V., Kass, R. E., Frank, L. M. (2002). The time-rescaling
theorem and its application to neural spike train data analysis. Neural Comput. 14(2),
325-346. doi:10.1162/08997660252741149
Devroye, L. (1986). Non-Uniform Random Variate Generation. Springer, ch. V.3 (sorted uniforms
by the sequential method). doi:10.1007/978-1-4613-8643-8
Blom, G. (1958). Statistical Estimates and Transformed Beta-Variables. Wiley, New York.
Naus, J. I. (1982). Approximations for distributions of scan statistics. J. Am. Stat. Assoc.
77(377), 177-183. doi:10.1080/01621459.1982.10477783
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import gammaln, ndtr, ndtri, pdtr, xlogy

from sim import seeding
from sim.sensor import _wavekernels as kern
from sim.sensor.coincidence import (
    photon_counting_detection_probability,
    photon_counting_threshold_for_false_alarm_rate,
    window_counts,
)
from sim.sensor.detection import DetectorParams
from sim.sensor.linkbudget import SPEED_OF_LIGHT_MPS

__all__ = ["ECHO_FRACTION", "PhotonDetections", "thresholds", "window_threshold", "half_grid_rates", "poisson_ppf",
           "simulate_events", "walk_offset_m", "detect", "range_m"]

#: The window spans the echo down to this x k expected events per equivalent pulse width sqrt(2 pi) sigma.
ECHO_FRACTION = 1e-3


@dataclass(frozen=True)
class PhotonDetections:
    """Per-shot outputs of :func:`detect` (all (n,) unless stated; ranges from the window start [m]).

    Attributes
    ----------
    x : (n, L) float64
        Registered events per internal bin minus the expected registered background.
    s_eff : (n, L) float64
        Expected registered signal events per internal bin (point sampled; the dead time saturates
        the expected rate, lambda / (1 + lambda tau_d)).
    b_bin : (n,) float64
        Expected registered background events per internal bin.
    lo, hi : (n,) int64
        Simulated region [bins] (the window); has_echo : (n,) bool.
    echo_fired : (n,) bool
        A k-coincidence in the echo region.
    rho_first, rho_last : (n,) float64
        Raw first (k-th event of the first coincidence) and last (first event of the last
        coincidence) times in range units [m].
    walk_m : (n,) float64
        Walk correction added to the first and subtracted from the last return [m].
    n_signal : (n,) float64
        N^, registered events in the echo region minus the expected background.
    p_echo : (n,) float64
        Analytic probability of a coincidence in the echo region.
    snr : (n,) float64
        S / sqrt(S + B) in the best coincidence window (expected events).
    """

    x: np.ndarray
    s_eff: np.ndarray
    b_bin: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    has_echo: np.ndarray
    echo_fired: np.ndarray
    rho_first: np.ndarray
    rho_last: np.ndarray
    walk_m: np.ndarray
    n_signal: np.ndarray
    p_echo: np.ndarray
    snr: np.ndarray


def thresholds(det: DetectorParams, *, background_rate_hz, pulse_width_ns: float) -> np.ndarray:
    """Threshold k per shot: ``threshold_pe`` or the smallest k meeting ``false_alarm_rate_hz``.

    Parameters
    ----------
    det : DetectorParams
    background_rate_hz : (n,) float
        Raw background + dark event rate [1/s].
    pulse_width_ns : float
        Transmitted FWHM (default coincidence window) [ns].

    Returns
    -------
    (n,) float64
        k [counts].
    """
    r = np.asarray(background_rate_hz, dtype=np.float64)
    if det.threshold_pe is not None:
        return np.full(r.shape, float(det.threshold_pe))
    return photon_counting_threshold_for_false_alarm_rate(
        false_alarm_rate_hz=det.false_alarm_rate_hz, background_rate_hz=r,
        coincidence_window_s=det.coincidence_window_s(pulse_width_ns), dead_time_s=det.dead_time_ns * 1e-9)


def window_threshold(chain, k) -> np.ndarray:
    """The window-sizing level of k in expected signal counts per internal bin: k dt / (sqrt(2 pi) sigma)
    (the peak per bin of a k-event unspread echo), so that the window does not depend on the bin."""
    return np.asarray(k, dtype=np.float64) * chain.amplitude_per_pe()


def half_grid_rates(rr, nn, w, chain) -> np.ndarray:
    """Expected signal events per half-step at the half-step nodes of each shot's window.

    Node m is at internal-grid position (m - 1) / 2 (m = 2 j + 1 is sample j).

    Parameters
    ----------
    rr, nn : (n, r) float64
        Ray ranges [m] and expected photoelectrons.
    w : sim.sensor.waveform._Windows
    chain : sim.sensor.receiver.ReceiverChain

    Returns
    -------
    (n, 2 L + 2) float64
    """
    dr = chain.sample_range_m
    n = rr.shape[0]
    m_len = 2 * w.length + 2
    lam = np.zeros((n, m_len))
    dummy = np.zeros((n, m_len))
    centre = np.where(w.valid, 2.0 * (rr - w.r0[:, None]) / dr + 1.0, 0.0)
    weight = np.where(w.valid, nn, 0.0)
    s2 = 2.0 * chain.sigma_sys_m / dr
    kern.gaussian_sums(np.ascontiguousarray(centre), np.ascontiguousarray(weight), 2 * w.n_len + 2,
                       0.5 * chain.amplitude_per_pe(), s2, w.half_sigmas * s2, 0.0, 1.0, w.half_sigmas, lam, dummy)
    return lam


def poisson_ppf(u, mu) -> np.ndarray:
    """Smallest integer j with P(X <= j) >= u, X ~ Poisson(mu) (vectorised; as scipy.stats.poisson.ppf).

    A Cornish-Fisher start j0 = mu + z sqrt(mu) + (z^2 - 1) / 6 (z = Phi^-1(u)), the CDF there
    from the regularised gamma function, then steps of one with the pmf recurrence until
    P(X <= j - 1) < u <= P(X <= j) (a few steps for any mu).

    Parameters
    ----------
    u, mu : (m,) float64
        Uniforms in (0, 1) and means >= 0.

    Returns
    -------
    (m,) int64
    """
    u = np.asarray(u, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    z = ndtri(u)
    j = np.maximum(np.floor(mu + z * np.sqrt(mu) + (z * z - 1.0) / 6.0), 0.0)
    f = pdtr(j, mu)
    with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
        pj = np.exp(xlogy(j, mu) - mu - gammaln(j + 1.0))
    for _ in range(10_000):
        up = f < u
        down = ~up & (j > 0) & (f - pj >= u)
        if not (up.any() or down.any()):
            break
        j1 = np.where(up, j + 1.0, np.where(down, j - 1.0, j))
        p1 = np.where(up, pj * mu / j1, np.where(down, pj * j / np.maximum(mu, 1e-300), pj))
        f = np.where(up, f + p1, np.where(down, f - pj, f))
        j, pj = j1, p1
    return j.astype(np.int64)


def simulate_events(lam, bg_half, *, c_lo, c_hi, k, window_half_steps: float, dead_half_steps: float, seed: int,
                    shot, beam, n_bins: int):
    """Registered photo-events of each shot (:func:`sim.sensor._wavekernels.photon_events`) and their detector.

    Parameters
    ----------
    lam : (n, M) float64
        Expected signal events per half-step at the half-step nodes.
    bg_half : (n,) float64
        Background + dark events per half-step.
    c_lo, c_hi : (n,) int64
        Half-steps simulated, [c_lo, c_hi), c_hi <= M - 1.
    k : (n,) int64
        Coincidence threshold.
    window_half_steps, dead_half_steps : float
        Coincidence window and dead time [half-steps].
    seed : int
    shot, beam : (n,) int64
        Keys of the draws.
    n_bins : int
        Histogram length (bin j = half-steps 2 j, 2 j + 1).

    Returns
    -------
    hist : (n, n_bins) float64
        Registered events per bin.
    out : (n, 3) float64
        First coincidence (time of its k-th event), start of the last coincidence (its first
        event) [half-steps; NaN = none] and the number of registered events.
    """
    n, m_nodes = lam.shape
    lam = np.ascontiguousarray(lam, dtype=np.float64)
    bg_half = np.ascontiguousarray(bg_half, dtype=np.float64)
    c_lo, c_hi = np.asarray(c_lo, dtype=np.int64), np.minimum(np.asarray(c_hi, dtype=np.int64), m_nodes - 1)
    shot, beam = np.asarray(shot, dtype=np.int64), np.asarray(beam, dtype=np.int64)
    k = np.asarray(k, dtype=np.int64)
    if dead_half_steps > 0.0:
        counts = np.zeros((1, 1), dtype=np.int64)
    else:  # -1: the kernel draws it; means above its limit are drawn here (poisson_ppf), same uniforms
        m_cells = m_nodes - 1
        cell = np.arange(m_cells)[None, :]
        mu = 0.5 * (lam[:, :-1] + lam[:, 1:]) + bg_half[:, None]
        big = (cell >= c_lo[:, None]) & (cell < c_hi[:, None]) & (mu > kern.POISSON_INVERSE_MAX_MEAN)
        counts = np.full((n, m_cells), -1, dtype=np.int64)
        if big.any():
            rows, cols = np.nonzero(big)
            u = seeding.counter_uniform(seed, "detection.counts", shot[rows], beam[rows], cols)
            counts[rows, cols] = poisson_ppf(u, mu[rows, cols])
    hist = np.zeros((n, int(n_bins)))
    out = np.empty((n, 3))
    kern.photon_events(lam, bg_half, c_lo, c_hi, counts, k, float(window_half_steps), float(dead_half_steps),
                       np.uint64(seeding.stream_key(seed, "detection.counts")),
                       np.uint64(seeding.stream_key(seed, "detection.events")),
                       np.uint64(seeding.stream_key(seed, "detection.events_down")),
                       np.uint64(seeding.stream_key(seed, "detection.events_live")), shot, beam, hist, out)
    return hist, out


def walk_offset_m(*, n_signal, sigma_m, window_m: float, k, exact: bool) -> np.ndarray:
    """Offset d of the detecting event from the echo centre (negative: early) [m]; 0 where undefined.

    ``exact`` (noise-free): the expected-count rule on a Gaussian of N^ events and rms sigma:
    N^ Phi(d / sigma) = 1 (k = 1) or N^ [Phi(d / sigma) - Phi((d - tau) / sigma)] = k, the
    earliest root (bisection). Otherwise Blom's expected k-th order statistic of max(N^, k)
    Gaussian times, d = sigma Phi^-1((k - 0.375) / (N^ + 0.25)).

    Parameters
    ----------
    n_signal, sigma_m, k : (n,) float
        N^ [events], echo rms [m], threshold.
    window_m : float
        Coincidence window tau in range units [m].
    exact : bool

    Returns
    -------
    (n,) float64
    """
    n_hat = np.asarray(n_signal, dtype=np.float64)
    sig = np.asarray(sigma_m, dtype=np.float64) * np.ones_like(n_hat)
    k = np.asarray(k, dtype=np.float64) * np.ones_like(n_hat)
    ok = np.isfinite(n_hat) & np.isfinite(sig) & (sig > 0)
    if not exact:
        n_eff = np.maximum(np.where(ok, n_hat, k), k)
        return np.where(ok, sig * ndtri((k - 0.375) / (n_eff + 0.25)), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(k == 1, 1.0 / n_hat, k / n_hat)
        tau = np.where(k == 1, np.inf, window_m)
        g_max = np.where(k == 1, 1.0, 2.0 * ndtr(0.5 * tau / sig) - 1.0)
        ok &= (n_hat > 0) & (frac < g_max)
        lo = sig * ndtri(np.clip(frac, 1e-300, 1.0 - 1e-16)) - 1e-9
        hi = np.where(k == 1, sig * ndtri(np.clip(frac, 1e-300, 1.0 - 1e-16)) + 1e-9, 0.5 * tau)
        hi = np.where(np.isfinite(hi), hi, 0.0)
        lo = np.where(ok, lo, 0.0)
        hi = np.where(ok, hi, 0.0)

        def g(d):
            return np.where(k == 1, ndtr(d / sig), ndtr(d / sig) - ndtr((d - np.where(k == 1, 0.0, tau)) / sig))

        for _ in range(80):
            mid = 0.5 * (lo + hi)
            above = n_hat * g(mid) >= k
            hi = np.where(above, mid, hi)
            lo = np.where(above, lo, mid)
    return np.where(ok, 0.5 * (lo + hi), 0.0)


def detect(det: DetectorParams, chain, *, rr, nn, win, thr, background_rate_hz, pulse_width_ns: float, seed: int,
           shot, beam) -> PhotonDetections:
    """Simulate each shot's photo-events over its window and run the coincidence detector.

    Parameters
    ----------
    det : DetectorParams
        Photon-counting receiver.
    chain : sim.sensor.receiver.ReceiverChain
    rr, nn : (n, r) float64
        Ray ranges (light time applied) [m] and expected photoelectrons (energy factors applied).
    win : sim.sensor.waveform._Windows
    thr : (n,) float64
        k per shot.
    background_rate_hz : (n,) float64
        Raw background + dark event rate [1/s].
    pulse_width_ns : float
        Transmitted FWHM [ns].
    seed : int
    shot, beam : (n,) int64

    Returns
    -------
    PhotonDetections
    """
    n = rr.shape[0]
    dt, dr = chain.dt_s, chain.sample_range_m
    tau_s = det.coincidence_window_s(pulse_width_ns)
    td_s = det.dead_time_ns * 1e-9
    k = thr.astype(np.int64)
    r_b = np.asarray(background_rate_hz, dtype=np.float64)
    lam = half_grid_rates(rr, nn, win, chain)
    n_samp = win.length
    s = 2.0 * lam[:, 1:2 * n_samp + 1:2]  # expected signal counts per bin at the samples
    inside = np.arange(n_samp)[None, :] < win.n_len[:, None]
    s = np.where(inside, s, 0.0)

    # the whole window is simulated (it spans the echo to 1e-3 k events per pulse width, >= 5 sigma)
    has_echo = win.has_rays & (np.max(s, axis=1, initial=0.0) > 0.0)
    lo = np.zeros(n, dtype=np.int64)
    hi = np.where(has_echo, win.n_len - 1, -1).astype(np.int64)
    region = (np.arange(n_samp)[None, :] >= lo[:, None]) & (np.arange(n_samp)[None, :] <= hi[:, None])

    bgh = r_b * dt / 2.0  # raw background events per half-step
    b_reg_rate = r_b / (1.0 + r_b * td_s)
    b_bin = b_reg_rate * dt
    c_lo = np.where(has_echo, 2 * lo, 0).astype(np.int64)
    c_hi = np.where(has_echo, 2 * hi + 2, 0).astype(np.int64)
    tau_h, dead_h = 2.0 * tau_s / dt, 2.0 * td_s / dt  # in half-steps
    lam_tot = s / dt + r_b[:, None]
    s_reg = np.where(region, (lam_tot / (1.0 + lam_tot * td_s) - b_reg_rate[:, None]) * dt, 0.0)
    if det.noise:
        hist, out = simulate_events(lam, bgh, c_lo=c_lo, c_hi=c_hi, k=k, window_half_steps=tau_h,
                                    dead_half_steps=dead_h, seed=seed, shot=shot, beam=beam, n_bins=n_samp)
        first_h, last_h = out[:, 0], out[:, 1]
        x = np.where(region, hist - b_bin[:, None], 0.0)
    else:
        x = s_reg  # the expected registered signal (the dead time saturates the expected rate)
        out = np.empty((n, 2))
        t_lo = np.where(has_echo, 2.0 * lo, 0.0)
        t_hi = np.where(has_echo, 2.0 * hi + 2.0, 0.0)
        if td_s == 0.0:
            centre = np.where(win.valid, 2.0 * (rr - win.r0[:, None]) / dr + 1.0, 0.0)
            weight = np.where(win.valid, nn, 0.0)
            kern.expected_coincidences(np.ascontiguousarray(centre), np.ascontiguousarray(weight), weight.sum(axis=1),
                                       t_lo, t_hi, k, 2.0 * chain.sigma_sys_m / dr, tau_h, out)
        else:
            out[:] = _grid_crossings(x, k, tau_s / dt)
        first_h, last_h = out[:, 0], out[:, 1]
    # half-step time m -> sample position (m - 1) / 2 -> range
    rho_first = (first_h - 1.0) / 2.0 * dr
    rho_last = (last_h - 1.0) / 2.0 * dr
    fired = np.isfinite(first_h) & has_echo
    n_signal = np.cumsum(x, axis=1)[:, -1] if n_samp else np.zeros(n)  # in sample order (padding-independent)
    walk = walk_offset_m(n_signal=n_signal, sigma_m=chain.sigma_sys_m, window_m=range_m(tau_s), k=thr,
                         exact=not det.noise)
    p_echo, snr = _analytic(det, s=np.where(region, s, 0.0), region=region, r_b=r_b, dt=dt, thr=thr, tau_s=tau_s,
                            td_s=td_s, has_echo=has_echo, fired=fired)
    return PhotonDetections(x=x, s_eff=s_reg, b_bin=b_bin, lo=lo, hi=hi, has_echo=has_echo,
                            echo_fired=fired, rho_first=np.where(fired, rho_first, np.nan),
                            rho_last=np.where(fired, rho_last, np.nan), walk_m=np.where(fired, -walk, 0.0),
                            n_signal=n_signal, p_echo=p_echo, snr=snr)


def range_m(t_s: float) -> float:
    """Range equivalent c t / 2 of a round-trip time [m]."""
    return SPEED_OF_LIGHT_MPS * t_s / 2.0


def _grid_crossings(x, k, window_steps: float) -> np.ndarray:
    """Noise-free with dead time: first / last crossing of the expected registered count on the grid
    (linear interpolation), in half-step time units."""
    n, L = x.shape
    fwd = window_counts(x, window_steps=np.where(k == 1, L + 1.0, window_steps))
    bwd = window_counts(x[:, ::-1], window_steps=np.where(k == 1, L + 1.0, window_steps))[:, ::-1]
    out = np.full((n, 2), np.nan)
    for i in range(n):
        a = np.flatnonzero(fwd[i] >= k[i])
        if a.size:
            j = a[0]
            f = 1.0 if j == 0 else (k[i] - fwd[i, j - 1]) / (fwd[i, j] - fwd[i, j - 1])
            out[i, 0] = 2.0 * (j - 1 + f) + 1.0
        b = np.flatnonzero(bwd[i] >= k[i])
        if b.size:
            j = b[-1]
            f = 0.0 if j == L - 1 else (bwd[i, j] - k[i]) / (bwd[i, j] - bwd[i, j + 1])
            out[i, 1] = 2.0 * (j + f) + 1.0
    return out


def _analytic(det, *, s, region, r_b, dt, thr, tau_s, td_s, has_echo, fired):
    """Analytic P(coincidence in the simulated window) and SNR in the best coincidence window."""
    if det.noise:
        p = photon_counting_detection_probability(signal_rate_hz=s / dt, background_rate_hz=r_b, valid=region,
                                                  time_step_s=dt, threshold_counts=thr, coincidence_window_s=tau_s,
                                                  dead_time_s=td_s)
    else:
        p = fired.astype(np.float64)
    sig_w = np.max(window_counts(s, window_steps=tau_s / dt), axis=1, initial=0.0)
    b_w = r_b / (1.0 + r_b * td_s) * tau_s
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = np.where(has_echo & (sig_w + b_w > 0), sig_w / np.sqrt(sig_w + b_w), 0.0)
    return np.where(has_echo, p, 0.0), snr
