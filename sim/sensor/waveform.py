"""Received waveform of each shot, synthesised on the receiver's analogue chain, and its detectors.

1. Expected waveform (:mod:`sim.sensor.receiver`, pe-eq units on the filtered analogue signal):
   each sub-ray i at range R_i adds N_i photoelectrons shaped as the *system* pulse (the
   transmitted Gaussian convolved with the Gaussian receiver filter, rms sigma_sys; Gardner
   1992's sigma_f, sigma_h), and its shot-noise variance profile (rms sigma_shot). Each ray
   is summed only over its own support (+/- 5 sigma) by the compiled recurrence of
   :mod:`sim.sensor._wavekernels`; each shot has its own window (first ray - 5 sigma_sys to
   last ray + 5 sigma_sys, capped at ``max_window_samples``) on the absolute grid k dr of the
   internal step (the digitiser's, subdivided for sub-ns pulses). Range units r = c t / 2.
2. Per-shot energy factors: pulse-energy jitter (Gaussian, rms fraction) and speckle
   (Gamma(M, 1/M), variance 1/M), both drawn per shot.
3. Noise: APD: Gaussian, variance F A_h tau_ref^2 (signal + background + dark) + amplifier
   (:class:`sim.sensor.receiver.ReceiverChain`), coloured with the filter's autocorrelation;
   saturation clips the analogue signal. Photon counting (:mod:`sim.sensor.photon_counting`):
   individual photo-events in continuous time, non-paralysable dead time, first return at the
   k-th of k registered events within the coincidence window; the waveform is their histogram.
4. Detectors on the same noisy waveform (:mod:`sim.sensor.discriminators`): first (leading
   edge + amplitude walk correction of the system pulse), last, peak, average (centroid),
   the echo width and an echo-width walk-corrected first return (``range_first_wc_m``: raw
   crossing + measured width x sqrt(2 ln(A/V)), as LOLA-type processing corrects with the
   measured pulse width); false alarms outside the echo region from the analogue Rice rate
   (photon counting: Naus' rate of background k-coincidences).
5. Timing: spacecraft motion during the round trip (light time, from the line-of-sight
   velocity), ``range_noise_m`` as 3-sigma *extra* Gaussian jitter (clock, electronics) on top
   of the jitter the waveform noise produces, the bias, and the time-of-flight counter
   quantisation of the first return.

Random draws are keyed by shot: every deviate is :func:`sim.seeding.counter_uniform` /
:func:`sim.seeding.counter_normal` of (seed, stream, shot_id, beam_id, draw index) (photon
counting: per half-step counts and per-event times the same way), so no chunking changes a value.

Verified (physics.md section 6): with theta_T = divergence / 4 (1/e^2 full width = 4 rms
half-angles), 30 km and nadir pointing on slopes S = 30, 50, 60 deg, Gardner's geometric term
z tan(theta_T) tan(S) = 2.17, 4.47, 6.50 m: physics.md's 2.2 / 4.5 / 6.5 m are the one-way
range-equivalent rms (c sigma_t / 2), not times or round-trip paths. For off-nadir pointing
the small-angle form uses the altitude z = R cos(phi); the exact first-order spread on a
plane is R tan(theta_T) tan(incidence) (:func:`plane_rms_spread_m`), larger by 1/cos(phi).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import gammaincinv, ndtri

from sim import seeding
from sim.preflight import Estimate, register_estimator
from sim.sensor import _wavekernels as kern
from sim.sensor import discriminators as disc
from sim.sensor import receiver as rx
from sim.sensor import photon_counting as pcm
from sim.sensor.coincidence import photon_counting_false_alarm_rate_hz
from sim.sensor.detection import (
    DetectorParams,
    apd_detection_probability,
    threshold_for_false_alarm_rate,
)
from sim.sensor.echo import (  # noqa: F401 (re-exported)
    gardner_rms_spread_m,
    gaussian_pulse,
    light_time_range_m,
    plane_rms_spread_m,
    range_walk_m,
    receiver_kernel,
    rice_bandwidth_hz,
)
from sim.sensor.linkbudget import SPEED_OF_LIGHT_MPS

__all__ = [
    "FWHM_PER_SIGMA",
    "gaussian_pulse",
    "gardner_rms_spread_m",
    "plane_rms_spread_m",
    "range_walk_m",
    "receiver_kernel",
    "rice_bandwidth_hz",
    "light_time_range_m",
    "DetectionResult",
    "simulate_returns",
    "warm_up_kernels",
]

FWHM_PER_SIGMA = rx.FWHM_PER_SIGMA
_ECHO_FRACTION_OF_THRESHOLD = 1e-3
#: Per-shot scalar draws (counter index): u_pre, u_post, range noise x 4, energy jitter, speckle.
_D_PRE, _D_POST, _D_NOISE, _D_JITTER, _D_SPECKLE = 0, 1, 2, 6, 7
_N_SCALAR_DRAWS = 8
#: Largest padded (rows x samples) block processed at once (16 MB per float64 array).
_BLOCK_ELEMENTS = 2_000_000


@dataclass(frozen=True)
class DetectionResult:
    """Per-shot detector outputs; all arrays (n_shots,) unless stated; NaN = no range.

    Attributes
    ----------
    signal_pe : float64
        Expected signal photoelectrons (sum over rays in the gate, before jitter and speckle).
    background_pe : float64
        Expected solar background photoelectrons in the whole range gate.
    snr : float64
        Expected peak signal / noise rms at the peak, on the filtered analogue signal (0 without an echo).
    p_detect : float64
        Analytic probability that the first-return detector fires on the surface echo:
        P_d at the expected peak x P(no false alarm before the echo).
    detected_first, detected_avg : bool
        The detector reported a range (first: echo or false alarm).
    false_alarm_first : bool
        The first return is a noise false alarm.
    range_first_m, range_avg_m, range_peak_m, range_last_m : float64
        Reported ranges, noise and bias included [m].
    range_first_wc_m : float64
        First return corrected for its walk with the measured echo width (LOLA-type), noise
        and bias included [m]; NaN for false alarms.
    range_noise_first_m, range_noise_avg_m, range_noise_peak_m, range_noise_last_m : float64
        Extra range noise added (``range_noise_m``; NaN where no range) [m].
    range_bias_m : float64
        Bias added [m].
    light_time_offset_m : float64
        Light-time range minus geometric range at the echo's mean range [m].
    echo_width_m : float64
        Measured rms width of the echo [m] (see :mod:`sim.sensor.discriminators`).
    peak_amplitude_pe : float64
        Measured echo peak above the baseline [pe-eq].
    walk_correction_m : float64
        Amplitude walk correction added to the raw first crossing [m] (0 for false alarms).
    threshold_pe : float64
        Threshold used (APD: pe-eq above the baseline; photon counting: k registered photo-events
        within the coincidence window).
    energy_factor : float64
        Drawn pulse-energy x speckle factor of the shot (1 when both are off).
    window_truncated : bool
        The rays spread beyond ``max_window_samples``; late rays were clipped.
    sample_period_s : float
        Digitiser sample period [s].
    waveforms : (n_shots, n_samples) float32 or None
        Noisy digitised waveforms [pe-eq, background level included; NaN past a shot's window];
        photon counting: registered photo-events per digitiser bin (expected ones without noise).
    waveform_start_s : float64 or None
        Round-trip time of each waveform's first sample [s].
    """

    signal_pe: np.ndarray
    background_pe: np.ndarray
    snr: np.ndarray
    p_detect: np.ndarray
    detected_first: np.ndarray
    detected_avg: np.ndarray
    false_alarm_first: np.ndarray
    range_first_m: np.ndarray
    range_avg_m: np.ndarray
    range_peak_m: np.ndarray
    range_last_m: np.ndarray
    range_first_wc_m: np.ndarray
    range_noise_first_m: np.ndarray
    range_noise_avg_m: np.ndarray
    range_noise_peak_m: np.ndarray
    range_noise_last_m: np.ndarray
    range_bias_m: np.ndarray
    light_time_offset_m: np.ndarray
    echo_width_m: np.ndarray
    peak_amplitude_pe: np.ndarray
    walk_correction_m: np.ndarray
    threshold_pe: np.ndarray
    energy_factor: np.ndarray
    window_truncated: np.ndarray
    sample_period_s: float
    waveforms: np.ndarray | None = None
    waveform_start_s: np.ndarray | None = None


@dataclass(frozen=True)
class _Windows:
    """Per-shot waveform windows on the internal grid (all (n,))."""

    valid: np.ndarray  # (n, r) bool: rays in the gate with signal
    has_rays: np.ndarray
    k0: np.ndarray  # absolute index of the first sample
    n_len: np.ndarray  # int64 window length
    length: int  # padded length (max n_len)
    truncated: np.ndarray
    r0: np.ndarray  # range of the first sample [m]
    half_sigmas: np.ndarray  # support half-width of each ray [rms]


def _check_inputs(rr, nn, bg, *, detector, pulse_width_ns, sample_period_ns, min_range_m, max_range_m,
                  range_noise_m, max_window_samples):
    if not isinstance(detector, DetectorParams):
        raise ValueError(f"detector={detector!r}; allowed a DetectorParams")
    if rr.ndim != 2 or rr.shape != nn.shape:
        raise ValueError(f"ray_range_m shape {rr.shape} and ray_signal_pe shape {nn.shape} "
                         "must be equal (n_shots, n_rays)")
    if np.any(~np.isfinite(bg)) or np.any(bg < 0):
        raise ValueError("background_pe_per_s must be finite and >= 0")
    for name, v in (("pulse_width_ns", pulse_width_ns), ("sample_period_ns", sample_period_ns)):
        if not v > 0:
            raise ValueError(f"{name}={v!r}; allowed > 0")
    if not 0.0 <= min_range_m < max_range_m:
        raise ValueError(f"min_range_m={min_range_m!r}, max_range_m={max_range_m!r}; "
                         "allowed 0 <= min_range_m < max_range_m")
    if not range_noise_m >= 0:
        raise ValueError(f"range_noise_m={range_noise_m!r}; allowed >= 0")
    if int(max_window_samples) < 16:
        raise ValueError(f"max_window_samples={max_window_samples!r}; allowed >= 16")
    rx.check_waveform_sizes(pulse_width_ns=pulse_width_ns, sample_period_ns=sample_period_ns,
                            bandwidth_hz=detector.bandwidth_hz, max_window_samples=int(max_window_samples),
                            photon_counting=detector.detector == "photon_counting", prefix="")


def _shot_windows(rr, nn, *, chain, min_range_m, max_range_m, max_window_samples, threshold=None) -> _Windows:
    """Each shot's window: first ray - h sigma_sys .. last ray + h sigma_sys, digitiser-aligned, with
    h = max(5, sqrt(2 ln(A / (1e-3 V)))) so that the echo region (expected signal >= 1e-3 of the
    threshold V; A = the shot's total signal as a peak) lies inside it even for echoes 1e6 x V."""
    dr = chain.sample_range_m
    sub = chain.subdivision
    valid = np.isfinite(rr) & (rr >= min_range_m) & (rr <= max_range_m) & np.isfinite(nn) & (nn > 0)
    has_rays = valid.any(axis=1)
    r_lo = np.where(has_rays, np.min(np.where(valid, rr, np.inf), axis=1), min_range_m)
    r_hi = np.where(has_rays, np.max(np.where(valid, rr, -np.inf), axis=1), min_range_m)
    h = np.full(rr.shape[0], rx.WINDOW_HALF_SIGMAS)
    if threshold is not None:
        a_tot = np.where(valid, nn, 0.0).sum(axis=1) * chain.amplitude_per_pe()
        eps = _ECHO_FRACTION_OF_THRESHOLD * np.maximum(np.asarray(threshold, dtype=np.float64), 1e-300)
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.maximum(h, np.sqrt(2.0 * np.log(np.maximum(a_tot / eps, 1.0))))
    half = h * chain.sigma_sys_m
    k0 = np.floor((r_lo - half) / (dr * sub)) * sub
    need = np.ceil((r_hi + half) / dr) - k0 + 1
    cap = int(max_window_samples) * sub
    n_len = np.minimum(need, cap).astype(np.int64)
    return _Windows(valid=valid, has_rays=has_rays, k0=k0, n_len=n_len, length=int(max(n_len.max(initial=1), 1)),
                    truncated=need > cap, r0=k0 * dr, half_sigmas=h)


def _energy_factors(det: DetectorParams, u_jit, u_spk):
    """2. Per-shot energy factor: (1 + jitter N(0, 1)) (clipped at 0) x Gamma(M, 1/M) speckle."""
    f = np.ones(u_jit.shape)
    if det.pulse_energy_jitter > 0:
        f = np.maximum(1.0 + det.pulse_energy_jitter * ndtri(u_jit), 0.0)
    if det.speckle_modes is not None:
        m = float(det.speckle_modes)
        f = f * gammaincinv(m, u_spk) / m
    return f


def _expected(rr, nn, w: _Windows, chain):
    """1b. Expected signal [pe-eq] and its shot-noise variance profile [pe-eq^2] per sample."""
    dr = chain.sample_range_m
    n = rr.shape[0]
    s = np.zeros((n, w.length))
    v = np.zeros((n, w.length))
    centre = np.where(w.valid, (rr - w.r0[:, None]) / dr, 0.0)
    weight = np.where(w.valid, nn, 0.0)
    s_sys, s_shot = chain.sigma_sys_m / dr, chain.sigma_shot_m / dr
    kern.in_row_blocks(kern.gaussian_sums, (np.ascontiguousarray(centre), np.ascontiguousarray(weight), w.n_len,
                                            chain.amplitude_per_pe(), s_sys, w.half_sigmas * s_sys,
                                            chain.shot_amplitude_per_pe(), s_shot, w.half_sigmas * s_shot, s, v),
                       (0, 1, 2, 5, 8, 9, 10), n_rows=n,
                       n_samples=int(np.count_nonzero(w.valid)) * 64)  # work: ~64+ support samples a ray
    return s, v


def _threshold(det: DetectorParams, chain, *, sigma_bg, n):
    """APD threshold per shot [pe-eq] (photon counting: :func:`sim.sensor.photon_counting.thresholds`)."""
    if det.threshold_pe is not None:
        return np.full(n, float(det.threshold_pe))
    return threshold_for_false_alarm_rate(false_alarm_rate_hz=det.false_alarm_rate_hz, noise_sigma_pe=sigma_bg,
                                          bandwidth_hz=np.sqrt(3.0) * chain.rice_rate0_hz)


def noisy_waveform_definition(*, seed, shot_id, beam_id, kernel, s, v, noise_var, n_len, saturation):
    """The noisy filtered waveform by its definition, in numpy (what the compiled
    :func:`sim.sensor._wavekernels.noisy_waveform` computes, bit for bit; used where its compiled
    ``ndtri`` is not scipy's bit for bit, and by the tests as the reference).

    x_k = s_k + sqrt(v_k + noise_var) u_k with u_k = sum_j c_j z_{k + j} (the taps added in
    order) and z_j = ndtri(counter_uniform(seed, "detection.waveform", shot, beam, j)); clipped
    at ``saturation`` (NaN: none); 0 from ``n_len`` on.

    Parameters
    ----------
    seed : int
    shot_id, beam_id : (n,) int64
    kernel : (m,) float64
        Noise colouring taps.
    s, v : (n, L) float64
        Expected signal [pe-eq] and its shot-noise variance [pe-eq^2].
    noise_var : (n,) float64
        Signal-free noise variance [pe-eq^2].
    n_len : (n,) int64
    saturation : float

    Returns
    -------
    (n, L) float64
    """
    n, length = s.shape
    z = ndtri(seeding.counter_uniform(seed, "detection.waveform", np.asarray(shot_id)[:, None],
                                      np.asarray(beam_id)[:, None], np.arange(length + kernel.size - 1)[None, :]))
    u = np.zeros((n, length))
    for j in range(kernel.size):
        u = u + kernel[j] * z[:, j:j + length]
    x = s + np.sqrt(v + np.asarray(noise_var)[:, None]) * u
    if saturation == saturation:
        x = np.minimum(x, saturation)
    return np.where(np.arange(length)[None, :] < np.asarray(n_len)[:, None], x, 0.0)


def _noisy(det, chain, *, s, v, b_rate, w: _Windows, seed, shot_id, beam_id):
    """3. Noisy APD waveform above the baseline (expected, when noise is off), clipped at saturation."""
    n = s.shape[0]
    sat = math.nan if det.saturation_pe is None else float(det.saturation_pe)
    if det.noise:
        nv = np.empty(n)  # a writeable array, as the kernel warm-up compiles it for
        nv[:] = chain.noise_var_pe2(signal_shot_rate=0.0, baseline_rate_pe_per_s=b_rate)
        if kern.ndtri_is_scipys():
            x = np.empty((n, w.length))
            kern.in_row_blocks(kern.noisy_waveform, (np.uint64(seeding.stream_key(seed, "detection.waveform")),
                                                     shot_id, beam_id, chain.kernel, s, v, nv, w.n_len, sat, x),
                               (1, 2, 4, 5, 6, 7, 9), n_rows=n,
                               n_samples=int(np.sum(w.n_len)) * 4)  # a noisy sample: ~4 sum samples' work
        else:
            x = noisy_waveform_definition(seed=seed, shot_id=shot_id, beam_id=beam_id, kernel=chain.kernel, s=s,
                                          v=v, noise_var=nv, n_len=w.n_len, saturation=sat)
        return x
    inside = np.arange(w.length)[None, :] < w.n_len[:, None]
    x = s.copy()
    if det.saturation_pe is not None:
        np.minimum(x, det.saturation_pe, out=x)
    return np.where(inside, x, 0.0)


def warm_up_kernels():
    """Load (or, on a machine's first run, compile) the waveform kernels in a background thread.

    See :func:`sim.sensor._wavekernels.warm_up`; returns its thread.
    """
    return kern.warm_up()


def simulate_returns(*, ray_range_m, ray_signal_pe, background_pe_per_s, detector: DetectorParams, pulse_width_ns,
                     sample_period_ns, min_range_m, max_range_m, range_noise_m, range_bias_m, seed=0, shot_id=None,
                     beam_id=None, los_velocity_mps=None, keep_waveforms=False,
                     max_window_samples=2048) -> DetectionResult:
    """Synthesise each shot's received waveform on the analogue chain and run the detectors on it.

    Parameters
    ----------
    ray_range_m : (n_shots, n_rays) float64
        Geometric range of each sub-ray's hit at emission [m]; NaN for rays that missed.
        Rays outside [min_range_m, max_range_m] are gated out.
    ray_signal_pe : (n_shots, n_rays) float
        Expected signal photoelectrons of each sub-ray (weights, BRDF, 1/R^2 included).
    background_pe_per_s : (n_shots,) float or float
        Solar background photoelectron rate [pe/s] (dark current comes from ``detector``).
    detector : DetectorParams
        Receiver electronics.
    pulse_width_ns : float
        FWHM of the transmitted Gaussian pulse [ns].
    sample_period_ns : float
        Digitiser sample period [ns] (the chain is subdivided internally when it is coarser
        than half the system-pulse rms).
    min_range_m, max_range_m : float
        Range gate [m].
    range_noise_m : float
        3-sigma *extra* Gaussian timing jitter (clock, electronics) added to each detector's
        range on top of the jitter of the waveform noise [m].
    range_bias_m : float
        Bias added to every reported range [m].
    seed : int
        Scene seed; every deviate is a counter-based function of (seed, shot_id, beam_id, index).
    shot_id, beam_id : (n_shots,) int, optional
        Row keys of the draws (default 0..n-1 and 0).
    los_velocity_mps : (n_shots,) float, optional
        Sensor velocity along the beam at emission (positive towards the target) for the
        light-time correction [m/s] (default: none).
    keep_waveforms : bool
        Return the noisy digitised waveforms (float32) and their start times.
    max_window_samples : int
        Cap on each shot's window [digitiser samples]; shots whose rays spread further keep
        the window from their first ray and set ``window_truncated``.

    Returns
    -------
    DetectionResult

    References
    ----------
    Gardner, C. S. (1992). Ranging performance of satellite laser altimeters. IEEE Trans.
    Geosci. Remote Sens. 30(5), 1061-1072. doi:10.1109/36.175341
    Rice (1944), doi:10.1002/j.1538-7305.1944.tb00874.x
    Smith, D. E., et al. (2010). The Lunar Orbiter Laser Altimeter investigation on the Lunar
    Reconnaissance Orbiter mission. Space Sci. Rev. 150, 209-241. doi:10.1007/s11214-009-9512-y
    Goodman, J. W. (1965). Some effects of target-induced scintillation on optical radar
    performance. Proc. IEEE 53(11), 1688-1700 (speckle: Gamma statistics, M modes).
    doi:10.1109/PROC.1965.4341
    """
    det = detector
    rr = np.atleast_2d(np.asarray(ray_range_m, dtype=np.float64))
    nn = np.atleast_2d(np.asarray(ray_signal_pe, dtype=np.float64))
    n_shots = rr.shape[0]
    bg = np.broadcast_to(np.asarray(background_pe_per_s, dtype=np.float64), (n_shots,))
    _check_inputs(rr, nn, bg, detector=det, pulse_width_ns=pulse_width_ns, sample_period_ns=sample_period_ns,
                  min_range_m=min_range_m, max_range_m=max_range_m, range_noise_m=range_noise_m,
                  max_window_samples=max_window_samples)
    shot = np.arange(n_shots, dtype=np.int64) if shot_id is None else np.asarray(shot_id, dtype=np.int64)
    beam = np.zeros(n_shots, dtype=np.int64) if beam_id is None else np.asarray(beam_id, dtype=np.int64)
    c = SPEED_OF_LIGHT_MPS
    pc = det.detector == "photon_counting"
    chain = rx.receiver_chain(det, pulse_width_ns=pulse_width_ns, sample_period_ns=sample_period_ns)
    dr = chain.sample_range_m
    blocks = _row_blocks(_shot_windows(rr, nn, chain=chain, min_range_m=min_range_m, max_range_m=max_range_m,
                                       max_window_samples=max_window_samples).n_len,
                         _BLOCK_ELEMENTS // 2 if pc else _BLOCK_ELEMENTS)
    if len(blocks) > 1:  # bounded memory: rows in blocks of <= _BLOCK_ELEMENTS samples (same values: keyed draws)
        v_los = None if los_velocity_mps is None else np.broadcast_to(np.asarray(los_velocity_mps, float), (n_shots,))
        parts = [simulate_returns(
            ray_range_m=rr[b], ray_signal_pe=nn[b], background_pe_per_s=bg[b], detector=det,
            pulse_width_ns=pulse_width_ns, sample_period_ns=sample_period_ns, min_range_m=min_range_m,
            max_range_m=max_range_m, range_noise_m=range_noise_m, range_bias_m=range_bias_m, seed=seed,
            shot_id=shot[b], beam_id=beam[b], los_velocity_mps=None if v_los is None else v_los[b],
            keep_waveforms=keep_waveforms, max_window_samples=max_window_samples) for b in blocks]
        return _concat(parts)

    # draws keyed by row: (n, 8) uniforms
    ud = seeding.counter_uniform(seed, "detection", shot[:, None], beam[:, None], np.arange(_N_SCALAR_DRAWS)[None, :])
    gated = np.isfinite(rr) & (rr >= min_range_m) & (rr <= max_range_m) & np.isfinite(nn) & (nn > 0)
    sig_tot = np.where(gated, nn, 0.0).sum(axis=1)
    if los_velocity_mps is not None:  # 5a. light time: the echo arrives at the light-time range
        v_los = np.broadcast_to(np.asarray(los_velocity_mps, dtype=np.float64), (n_shots,))
        rr_lt = light_time_range_m(range_m=rr, los_velocity_mps=v_los[:, None])
        with np.errstate(invalid="ignore", divide="ignore"):
            lt_off = np.where(sig_tot > 0, np.nansum(np.where(gated, (rr_lt - rr) * nn, 0.0), axis=1) / sig_tot, 0.0)
        rr = rr_lt
    else:
        lt_off = np.zeros(n_shots)
    factor = _energy_factors(det, ud[:, _D_JITTER], ud[:, _D_SPECKLE])
    nn = nn * factor[:, None]

    # 1. baseline, noise at the baseline, thresholds (they size the windows)
    b_rate = bg + det.dark_rate_pe_per_s
    sig_m = chain.sigma_sys_m
    if pc:  # 1.-4. individual photo-events, dead time, k-coincidence detector (sim.sensor.photon_counting)
        thr = pcm.thresholds(det, background_rate_hz=b_rate, pulse_width_ns=pulse_width_ns)
        win = _shot_windows(rr, nn, chain=chain, min_range_m=min_range_m, max_range_m=max_range_m,
                            max_window_samples=max_window_samples, threshold=pcm.window_threshold(chain, thr))
        pco = pcm.detect(det, chain, rr=rr, nn=nn, win=win, thr=thr, background_rate_hz=b_rate,
                         pulse_width_ns=pulse_width_ns, seed=seed, shot=shot, beam=beam)
        x, s_eff, b_eff, v, sigma_bg = pco.x, pco.s_eff, pco.b_bin, None, None
        lo, hi, has_echo = pco.lo, pco.hi, pco.has_echo
        n_samp = win.length
        j = np.arange(n_samp)
        region = (j >= lo[:, None]) & (j <= hi[:, None]) & has_echo[:, None]
        echo_fired, rho_first, rho_last = pco.echo_fired, pco.rho_first, pco.rho_last
        walk_lead = walk_trail = pco.walk_m
        amp_meas, rho_peak = disc.peak(x, region, dr)
    else:
        b_eff = np.zeros(n_shots)
        sigma_bg = chain.background_sigma_pe(b_rate)
        thr = np.asarray(_threshold(det, chain, sigma_bg=sigma_bg, n=n_shots), dtype=np.float64)

        # 2. windows and expected waveform
        win = _shot_windows(rr, nn, chain=chain, min_range_m=min_range_m, max_range_m=max_range_m,
                            max_window_samples=max_window_samples, threshold=thr)
        s, v = _expected(rr, nn, win, chain)
        n_samp = win.length

        # 3. noisy waveform above the baseline
        x = _noisy(det, chain, s=s, v=v, b_rate=b_rate, w=win, seed=seed, shot_id=shot, beam_id=beam)
        s_eff = s

        # echo region: expected signal >= 1e-3 of the threshold
        eps = _ECHO_FRACTION_OF_THRESHOLD * thr
        in_echo = s_eff >= eps[:, None]
        has_echo = in_echo.any(axis=1) & win.has_rays
        lo = np.argmax(in_echo, axis=1)
        hi = n_samp - 1 - np.argmax(in_echo[:, ::-1], axis=1)
        j = np.arange(n_samp)
        region = (j >= lo[:, None]) & (j <= hi[:, None]) & has_echo[:, None]

        # 4. detectors
        echo_fired, rho_first, rho_last = disc.crossings(x, thr, region, lo, hi, dr)
        amp_meas, rho_peak = disc.peak(x, region, dr)
        walk_lead = disc.template_walk(amp_meas, thr, sig_m, rho_peak, dr, leading=True)
        walk_trail = disc.template_walk(amp_meas, thr, sig_m, rho_peak, dr, leading=False)
    pad = 0.5 * (rho_last - rho_first) + 3.0 * sig_m
    rho = j * dr
    in_win = ((rho >= (rho_first - pad)[:, None]) & (rho <= (rho_last + pad)[:, None]) & echo_fired[:, None]
              & (j < win.n_len[:, None]))
    energy, rho_avg, var_w, sigma_e = _centroid(det, chain, x=x, v=v, b_rate=b_rate, s_eff=s_eff, b_eff=b_eff,
                                                in_win=in_win, n_len=win.n_len)
    det_avg = echo_fired & (energy > 0) & (energy >= det.avg_min_snr * sigma_e)
    if pc:  # crossing-span fallback: the template's span 2 |d| at the measured events
        with np.errstate(over="ignore"):
            amp_w, thr_w = np.exp(0.5 * (walk_lead / sig_m) ** 2), np.ones(n_shots)
    else:
        amp_w, thr_w = amp_meas, thr
    width = disc.echo_width_m(var_w, rho_first=rho_first, rho_last=rho_last, amplitude=amp_w, threshold=thr_w,
                              detected=det_avg | echo_fired)

    # false alarms before / after the echo region
    fa_pre, r_fa_pre, fa_post, r_fa_post, p_no_fa = _false_alarms(
        det, chain, has_echo=has_echo, echo_lo_m=win.r0 + lo * dr, echo_hi_m=win.r0 + hi * dr, thr=thr,
        sigma_bg=sigma_bg, b_rate=b_rate, pulse_width_ns=pulse_width_ns, u_pre=ud[:, _D_PRE], u_post=ud[:, _D_POST],
        min_range_m=min_range_m, max_range_m=max_range_m)
    use_echo = ~fa_pre & echo_fired
    use_post = ~fa_pre & ~echo_fired & fa_post
    det_first = fa_pre | use_echo | use_post
    false_alarm = fa_pre | use_post
    walk = np.where(use_echo, walk_lead, 0.0)
    r_first = np.where(fa_pre, r_fa_pre, np.where(use_echo, win.r0 + rho_first + walk_lead, r_fa_post))
    with np.errstate(invalid="ignore", divide="ignore"):
        if pc:
            wc = -pcm.walk_offset_m(n_signal=pco.n_signal, sigma_m=width, window_m=pcm.range_m(
                det.coincidence_window_s(pulse_width_ns)), k=thr, exact=not det.noise)
        else:
            wc = width * np.sqrt(2.0 * np.log(amp_meas / thr))
    r_first_wc = np.where(use_echo & np.isfinite(wc) & np.isfinite(width), win.r0 + rho_first + wc, np.nan)

    if pc:
        snr, p_detect = pco.snr, pco.p_echo * p_no_fa
    else:
        snr, p_detect = _expectations(det, chain, s_eff=s_eff, v=v, b_rate=b_rate, thr=thr, has_echo=has_echo,
                                      p_no_fa=p_no_fa)

    # 5. extra range noise, TOF quantisation (first returns), bias
    flags = (det_first, det_avg, echo_fired, echo_fired)
    raw = (r_first, win.r0 + rho_avg, win.r0 + rho_peak, win.r0 + rho_last - walk_trail)
    ranges, labels, r_wc = _timing(det, flags=flags, raw=raw, raw_wc=r_first_wc, u_noise=ud[:, _D_NOISE:_D_NOISE + 4],
                                   range_noise_m=range_noise_m, range_bias_m=range_bias_m)
    waveforms = start = None
    if keep_waveforms:
        sub = chain.subdivision
        inside = j[None, :] < win.n_len[:, None]
        if pc:  # registered events per digitiser bin (internal bin j -> digitiser bin round(j / sub))
            n_dig = (n_samp + sub - 1) // sub
            g = np.minimum((j + sub // 2) // sub, n_dig - 1)
            wf = np.zeros((n_shots, n_dig))
            np.add.at(wf, (slice(None), g), np.where(inside, x + b_eff[:, None], 0.0))
            wf = np.where(np.arange(n_dig)[None, :] * sub < win.n_len[:, None], wf, np.nan)
        else:
            wf = np.where(inside, x, np.nan)[:, ::sub]
        waveforms, start = wf.astype(np.float32), 2.0 * win.r0 / c
    return DetectionResult(
        signal_pe=sig_tot, background_pe=bg * 2.0 * (max_range_m - min_range_m) / c, snr=snr, p_detect=p_detect,
        detected_first=det_first, detected_avg=det_avg, false_alarm_first=false_alarm,
        range_first_m=ranges[0], range_avg_m=ranges[1], range_peak_m=ranges[2], range_last_m=ranges[3],
        range_first_wc_m=r_wc, range_noise_first_m=labels[0], range_noise_avg_m=labels[1],
        range_noise_peak_m=labels[2], range_noise_last_m=labels[3], range_bias_m=np.full(n_shots, float(range_bias_m)),
        light_time_offset_m=lt_off, echo_width_m=width, peak_amplitude_pe=np.where(echo_fired, amp_meas, np.nan),
        walk_correction_m=walk, threshold_pe=thr, energy_factor=factor, window_truncated=win.truncated,
        sample_period_s=sample_period_ns * 1e-9, waveforms=waveforms, waveform_start_s=start)


def _false_alarms(det, chain, *, has_echo, echo_lo_m, echo_hi_m, thr, sigma_bg, b_rate, pulse_width_ns, u_pre,
                  u_post, min_range_m, max_range_m):
    """First noise false alarm before the echo region and after it (one uniform each), and the
    probability of none before it: analogue Rice rate (APD) or Naus' rate of background
    k-coincidences (photon counting, per second: no bin enters), both exponential in time."""
    pc = det.detector == "photon_counting"
    n = has_echo.shape[0]
    gate = max_range_m - min_range_m
    pre_len = np.where(has_echo, np.clip(echo_lo_m - min_range_m, 0.0, gate), gate)
    post_start = np.where(has_echo, echo_hi_m, max_range_m)
    post_len = np.where(has_echo, np.clip(max_range_m - echo_hi_m, 0.0, gate), 0.0)
    if not det.noise:
        rate = np.zeros(n)
    elif pc:
        rate = photon_counting_false_alarm_rate_hz(background_rate_hz=b_rate, threshold_counts=thr,
                                                   coincidence_window_s=det.coincidence_window_s(pulse_width_ns),
                                                   dead_time_s=det.dead_time_ns * 1e-9)
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            rate = np.where(sigma_bg > 0, chain.rice_rate0_hz * np.exp(-0.5 * (thr / sigma_bg) ** 2), 0.0)
    fa_pre, r_fa_pre = disc.first_false_alarm(u_pre, start_m=min_range_m, length_m=pre_len, rate_hz=rate)
    fa_post, r_fa_post = disc.first_false_alarm(u_post, start_m=post_start, length_m=post_len, rate_hz=rate)
    p_no_fa = np.exp(-rate * 2.0 * pre_len / SPEED_OF_LIGHT_MPS)
    return fa_pre, r_fa_pre, fa_post, r_fa_post, p_no_fa


def _timing(det, *, flags, raw, raw_wc, u_noise, range_noise_m, range_bias_m):
    """Extra Gaussian range noise (independent per detector; the width-corrected first return shares
    the first return's), TOF quantisation of the first returns, then the bias."""
    rnoise = ndtri(u_noise).T * (range_noise_m / 3.0)
    labels = [np.where(f, n, np.nan) for f, n in zip(flags, rnoise)]
    ranges = [np.where(f, r + n, np.nan) for f, r, n in zip(flags, raw, rnoise)]
    r_wc = raw_wc + rnoise[0]
    if det.tof_resolution_ns > 0:
        q = SPEED_OF_LIGHT_MPS * det.tof_resolution_ns * 1e-9 / 2.0
        ranges[0] = np.round(ranges[0] / q) * q
        r_wc = np.round(r_wc / q) * q
    return [r + range_bias_m for r in ranges], labels, r_wc + range_bias_m


def _row_blocks(n_len, limit: int | None = None) -> list[slice]:
    """Contiguous row blocks whose padded size (rows x longest window) stays within ``limit``
    (default _BLOCK_ELEMENTS; photon counting: half of it, its half-step grids are twice as long)."""
    limit = _BLOCK_ELEMENTS if limit is None else int(limit)
    n_len = np.asarray(n_len)
    if n_len.size == 0 or n_len.size * int(n_len.max()) <= limit:  # the loop below would not split
        return [slice(0, len(n_len))]
    blocks, start, longest = [], 0, 0
    for i, n in enumerate(n_len):
        longest2 = max(longest, int(n))
        if i > start and (i - start + 1) * longest2 > limit:
            blocks.append(slice(start, i))
            start, longest2 = i, int(n)
        longest = longest2
    blocks.append(slice(start, len(n_len)))
    return blocks


def _concat(parts) -> DetectionResult:
    """Concatenate the DetectionResults of row blocks (waveforms padded with NaN to the longest)."""
    out = {}
    for f in DetectionResult.__dataclass_fields__:
        vals = [getattr(p, f) for p in parts]
        if f == "sample_period_s":
            out[f] = vals[0]
        elif vals[0] is None:
            out[f] = None
        elif f == "waveforms":
            n = max(v.shape[1] for v in vals)
            out[f] = np.concatenate([np.pad(v, ((0, 0), (0, n - v.shape[1])), constant_values=np.nan) for v in vals])
        else:
            out[f] = np.concatenate(vals)
    return DetectionResult(**out)


def _centroid(det, chain, *, x, v, b_rate, s_eff, b_eff, in_win, n_len):
    """Energy, centroid [m], second moment [m^2] over the average-return window and the rms noise of
    its energy (for ``avg_min_snr``; white-equivalent: per-sample variance x the noise correlation
    length in samples), summed per shot in sample order (no dependence on the chunk's padding)."""
    pc = det.detector == "photon_counting"
    if pc:
        var = s_eff + b_eff[:, None]
    else:
        var = v + chain.noise_var_pe2(signal_shot_rate=0.0, baseline_rate_pe_per_s=b_rate)[:, None]
    out = np.empty((x.shape[0], 4))
    kern.window_sums(x, np.ascontiguousarray(var), in_win, n_len, chain.sample_range_m, out)
    corr_len = 1.0 if pc else float(np.sum(chain.kernel)) ** 2
    sigma_e = np.sqrt(corr_len * out[:, 2]) if det.noise else np.zeros(x.shape[0])
    return out[:, 0], out[:, 1], out[:, 3], sigma_e


def _expectations(det, chain, *, s_eff, v, b_rate, thr, has_echo, p_no_fa):
    """Analytic APD SNR and p_detect at the expected peak (photon counting: :mod:`sim.sensor.photon_counting`)."""
    km = np.argmax(s_eff, axis=1)
    s_pk = np.take_along_axis(s_eff, km[:, None], axis=1)[:, 0]
    v_pk = np.take_along_axis(v, km[:, None], axis=1)[:, 0]
    noise_pk = np.sqrt(v_pk + chain.noise_var_pe2(signal_shot_rate=0.0, baseline_rate_pe_per_s=b_rate))
    pd_pk = apd_detection_probability(signal_pe=s_pk, threshold_pe=thr, noise_sigma_pe=noise_pk)
    if det.saturation_pe is not None:
        pd_pk = np.where(det.saturation_pe < thr, 0.0, pd_pk)
    if not det.noise:
        pd_pk = (s_pk >= thr).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = np.where(has_echo & (noise_pk > 0), s_pk / noise_pk, np.where(has_echo, np.inf, 0.0))
    return snr, np.where(has_echo, pd_pk * p_no_fa, 0.0)


#: float64 arrays of the padded block alive at once in :func:`simulate_returns` (measured peak ~10).
_BLOCK_ARRAYS = 12


@register_estimator
def _waveform_estimates(scene) -> list:
    """Preflight sizes of the waveform stage: its row blocks (bounded), and the stored waveforms."""

    lid = scene.lidar
    s = rx.waveform_sizes(pulse_width_ns=lid.pulse_width_ns, sample_period_ns=lid.sample_period_ns,
                          bandwidth_hz=lid.bandwidth_hz, photon_counting=lid.detector == "photon_counting")
    sub = s["subdivision"] if np.isfinite(s["subdivision"]) else 1.0
    cap = float(lid.max_window_samples) * sub
    out = [Estimate(key="lidar.max_window_samples", what=f"waveform blocks (<= {max(_BLOCK_ELEMENTS, cap):.3g} samples)",
                    nbytes=int(max(_BLOCK_ELEMENTS, cap) * 8 * _BLOCK_ARRAYS),
                    hint="a smaller lidar.max_window_samples or a coarser lidar.sample_period_ns")]
    if scene.output.waveforms:
        shots = scene.n_pulses * (1 + len(lid.beams))
        per = min(s["echo_samples"] / sub, float(lid.max_window_samples)) if np.isfinite(s["echo_samples"]) else 0.0
        out.append(Estimate(key="output.waveforms", what=f"{shots} stored waveforms of ~{per:.0f} samples",
                            nbytes=int(shots * per * 4 * 2), hint="output.waveforms = false or a shorter duration_s"))
    return out
