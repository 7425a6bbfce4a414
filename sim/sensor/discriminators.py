"""The four range detectors and the false-alarm model, on a chunk of synthesised waveforms.

Inputs are padded (n_shots, L) arrays: waveform x above the baseline on the internal grid of
:mod:`sim.sensor.receiver` (local coordinate rho_j = j dr from each shot's window start) and
the echo region [lo, hi] of each shot (samples where the expected signal >= 1e-3 of the
threshold), so every value depends on the shot alone, never on the chunk it is in.

- first return: first up-crossing of the threshold in the echo region, linearly
  interpolated, plus the amplitude walk correction of the system pulse
  (:func:`template_walk`);
- last return: last down-crossing, mirrored correction;
- peak return: maximum sample, parabolic interpolation of log(x) (exact for a Gaussian;
  plain parabola if a neighbour is <= 0);
- average return: energy centroid of x over [first - pad, last + pad], pad = half the
  crossing span + 3 sigma_sys; reported when the window energy E > 0 and
  E >= ``avg_min_snr`` x its noise rms;
- echo width: rms from the second moment over the same window; where noise makes that
  moment <= 0 (weak echoes) the Gaussian-equivalent width from the threshold-crossing span
  and the peak, span / (2 sqrt(2 ln(A / V))), which is always defined for a detected echo
  (LOLA measures the pulse width from the threshold crossings the same way);
- false alarms: outside the echo region the noise is not synthesised; the first noise
  crossing in the gate before the echo region (and after it, when the echo fired nothing)
  is drawn from one uniform per region with the analogue comparator's Rice rate (APD) or the
  geometric per-bin law (photon counting).

References
----------
Gardner (1992), doi:10.1109/36.175341; Rice (1944), doi:10.1002/j.1538-7305.1944.tb00874.x;
Smith, D. E., et al. (2010). The Lunar Orbiter Laser Altimeter investigation on the Lunar
Reconnaissance Orbiter mission. Space Sci. Rev. 150, 209-241. doi:10.1007/s11214-009-9512-y
"""

from __future__ import annotations

import numpy as np

from sim.sensor.linkbudget import SPEED_OF_LIGHT_MPS

__all__ = ["template_walk", "first_false_alarm", "crossings", "peak", "centroid", "echo_width_m"]


def _take(a, idx):
    return np.take_along_axis(a, idx[:, None], axis=1)[:, 0]


def template_walk(amp, thr, sigma, rho_p, dr, *, leading: bool):
    """Walk of the linear-interpolated crossing of a sampled Gaussian template.

    The correction a single-pulse echo of amplitude ``amp`` and rms ``sigma`` centred at
    ``rho_p`` shows with the same linear interpolation on the same grid of step ``dr``, so a
    flat target at normal incidence is unbiased to machine precision.

    Parameters
    ----------
    amp, thr, rho_p : (n,) float
        Measured peak and threshold [pe-eq]; peak position [m].
    sigma, dr : float
        System-pulse rms and grid step [m].
    leading : bool
        Leading (first) or trailing (last) edge.

    Returns
    -------
    (n,) float64
        Correction [m] (0 where undefined).
    """
    ok = (amp > thr) & (thr > 0) & np.isfinite(amp) & np.isfinite(rho_p)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = sigma * np.sqrt(2.0 * np.log(np.where(ok, amp / thr, 1.0)))
        if leading:
            k = np.ceil((rho_p - d) / dr)
            k_in, k_out = k, k - 1.0
        else:
            k = np.floor((rho_p + d) / dr)
            k_in, k_out = k, k + 1.0
        g_in = amp * np.exp(-0.5 * ((k_in * dr - rho_p) / sigma) ** 2)
        g_out = amp * np.exp(-0.5 * ((k_out * dr - rho_p) / sigma) ** 2)
        ok &= (g_in >= thr) & (g_out < thr)
        if leading:
            corr = rho_p - (k_out + (thr - g_out) / (g_in - g_out)) * dr
        else:
            corr = (k_in + (g_in - thr) / (g_in - g_out)) * dr - rho_p
    return np.where(ok, corr, 0.0)


def first_false_alarm(u, *, start_m, length_m, rate_hz):
    """First false alarm in [start, start + length) from one uniform per shot, for false alarms
    at ``rate_hz`` per second of round-trip time (exponential waiting time).

    Returns
    -------
    hit : (n,) bool
    range_m : (n,) float64
        NaN where no false alarm.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dist = SPEED_OF_LIGHT_MPS * (-np.log1p(-u) / rate_hz) / 2.0
    hit = np.isfinite(dist) & (dist < length_m)
    return hit, np.where(hit, start_m + np.minimum(dist, length_m), np.nan)


def crossings(x, v_eff, region, lo, hi, dr):
    """First up- and last down-crossing of ``v_eff`` inside ``region`` (linear interpolation).

    Returns
    -------
    fired : (n,) bool
    rho_first, rho_last : (n,) float64
        Crossing positions from the window start [m].
    """
    from sim.sensor._wavekernels import crossing_indices

    n_samp = x.shape[1]
    x = np.ascontiguousarray(x, dtype=np.float64)
    v_eff = np.ascontiguousarray(np.broadcast_to(np.asarray(v_eff, dtype=np.float64), (x.shape[0],)))
    kf, kl = np.empty(x.shape[0], np.int64), np.empty(x.shape[0], np.int64)
    # first up- and last down-crossing samples in one compiled pass per row (the same indices as
    # argmax over region & above & (~prev_above | j == lo) and its mirror)
    fired = crossing_indices(x, v_eff, np.ascontiguousarray(region, dtype=np.bool_),
                             np.ascontiguousarray(lo, dtype=np.int64), np.ascontiguousarray(hi, dtype=np.int64), kf, kl)
    xk, xkm = _take(x, kf), _take(x, np.maximum(kf - 1, 0))
    interp = (kf > 0) & (xkm < v_eff)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(interp, (v_eff - xkm) / (xk - xkm), 1.0)
    rho_first = (kf - 1.0 + frac) * dr
    xk, xkp = _take(x, kl), _take(x, np.minimum(kl + 1, n_samp - 1))
    interp = (kl < n_samp - 1) & (xkp < v_eff)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(interp, (xk - v_eff) / (xk - xkp), 0.0)
    return fired, rho_first, (kl + frac) * dr


def peak(x, region, dr):
    """Peak sample with log-parabolic interpolation; returns (amplitude [pe-eq], rho_peak [m])."""
    from sim.sensor._wavekernels import masked_argmax

    n_samp = x.shape[1]
    km = np.empty(x.shape[0], np.int64)  # np.argmax(np.where(region, x, -inf), axis=1), in one pass
    masked_argmax(np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(region, dtype=np.bool_), km)
    ya, yb, yc = (_take(x, np.clip(km + o, 0, n_samp - 1)) for o in (-1, 0, 1))
    use_log = (ya > 0) & (yb > 0) & (yc > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        la, lb, lc = (np.where(use_log, np.log(np.where(use_log, y, 1.0)), y) for y in (ya, yb, yc))
        den = la - 2.0 * lb + lc
        delta = np.clip(np.where(den < 0, 0.5 * (la - lc) / den, 0.0), -0.5, 0.5)
    top = lb - 0.25 * (la - lc) * delta
    return np.where(use_log, np.exp(top), top), (km + delta) * dr


def centroid(x, win, dr):
    """Energy, centroid [m] and second central moment [m^2] of x over ``win``."""
    rho = np.arange(x.shape[1]) * dr
    xw = np.where(win, x, 0.0)
    energy = xw.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho_avg = (xw * rho).sum(axis=1) / energy
        var_w = (xw * (rho - rho_avg[:, None]) ** 2).sum(axis=1) / energy
    return energy, rho_avg, var_w


def echo_width_m(var_w, *, rho_first, rho_last, amplitude, threshold, detected):
    """rms echo width: sqrt of the second moment, or the crossing-span width where it is <= 0.

    Parameters
    ----------
    var_w : (n,) float
        Second central moment over the average-return window [m^2].
    rho_first, rho_last : (n,) float
        Raw crossing positions [m].
    amplitude, threshold : (n,) float
        Measured peak and threshold [pe-eq].
    detected : (n,) bool

    Returns
    -------
    (n,) float64
        [m]; NaN only where not detected (or the peak does not exceed the threshold).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ln = np.log(amplitude / threshold)
        span_w = (rho_last - rho_first) / (2.0 * np.sqrt(2.0 * ln))
        mom = np.sqrt(np.where(var_w > 0, var_w, np.nan))
    w = np.where(var_w > 0, mom, np.where((ln > 0) & (rho_last >= rho_first), span_w, np.nan))
    return np.where(detected, w, np.nan)
