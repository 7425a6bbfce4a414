"""Analytic and statistical tests of sim.sensor.waveform (physics.md section 6)."""


import numpy as np
import pytest
from scipy import optimize, stats

from sim.sensor.coincidence import photon_counting_detection_probability, photon_counting_false_alarm_rate_hz
from sim.sensor.detection import (
    DetectorParams,
    sampled_upcrossing_rate_hz,
    threshold_for_false_alarm_rate,
)
from sim.sensor.linkbudget import SPEED_OF_LIGHT_MPS as C
from sim.sensor.receiver import receiver_chain
from sim.sensor.waveform import (
    FWHM_PER_SIGMA,
    gardner_rms_spread_m,
    gaussian_pulse,
    plane_rms_spread_m,
    range_walk_m,
    receiver_kernel,
    rice_bandwidth_hz,
    simulate_returns,
)

THETA_T = 0.5e-3 / 4  # rms half-angle of a 0.5 mrad (1/e^2 full width) Gaussian beam
QUIET = dict(amplifier_noise_a_per_rthz=0.0, dark_current_a=0.0, dark_count_rate_hz=0.0, noise=False)
BASE = dict(pulse_width_ns=6.0, sample_period_ns=0.5, min_range_m=100.0, max_range_m=31_000.0,
            range_noise_m=0.0, range_bias_m=0.0)


def run(ranges, signal, *, detector, background=0.0, rng=0, **kw):
    """simulate_returns on rays; ``rng`` is the scene seed of the counter-based draws."""
    args = {**BASE, **kw}
    ranges = np.asarray(ranges, dtype=float)
    return simulate_returns(ray_range_m=ranges, ray_signal_pe=np.broadcast_to(signal, ranges.shape),
                            background_pe_per_s=background, detector=detector, seed=rng, **args)


def binomial_ok(successes, n, p, conf=0.99):
    lo, hi = stats.binom.interval(conf, n, p)
    return lo <= successes <= hi


def test_pulse_and_walk_closed_forms():
    t = np.linspace(-60, 60, 240_001)
    g = gaussian_pulse(t, 6.0)
    assert np.trapezoid(g, t) == pytest.approx(1.0, rel=1e-9)
    assert gaussian_pulse(3.0, 6.0) == pytest.approx(0.5 * gaussian_pulse(0.0, 6.0))
    w = range_walk_m(sigma_m=2.0, amplitude_pe=np.array([100.0, 10.0]), threshold_pe=20.0)
    assert 100.0 * np.exp(-w[0] ** 2 / (2 * 2.0**2)) == pytest.approx(20.0)
    assert np.isnan(w[1])


def test_gardner_spread_matches_physics_md_numbers():
    """physics.md: 30 km, 0.5 mrad -> 2.2 m at 30 deg, 4.5 m at 50, 6.5 m at 60.

    They follow with theta_T = divergence / 4, nadir pointing, slope = incidence, as the
    one-way range-equivalent rms (c sigma_t / 2): 2.165, 4.469, 6.495 m.
    """
    s = gardner_rms_spread_m(range_m=30_000.0, rms_half_angle_rad=THETA_T,
                             slope_rad=np.radians([30.0, 50.0, 60.0]))
    for value, quoted in zip(s, [2.2, 4.5, 6.5]):
        assert float(f"{value:.2g}") == quoted
    # in time units, (4/c^2)[...] form
    sig_t = 2 * s / C
    np.testing.assert_allclose(sig_t**2, 4 / C**2 * (30_000 * np.tan(THETA_T)) ** 2
                               * np.tan(np.radians([30, 50, 60])) ** 2, rtol=1e-12)
    # pulse, receiver and roughness add in quadrature
    assert gardner_rms_spread_m(range_m=30_000.0, rms_half_angle_rad=THETA_T, slope_rad=0.5,
                                pulse_rms_m=0.3, receiver_rms_m=0.4, roughness_m=1.2) == \
        pytest.approx(np.sqrt(0.09 + 0.16 + 1.44 + (30_000 * np.tan(THETA_T) * np.tan(0.5)) ** 2))
    # off nadir the small-angle form uses z = R cos(phi): cos(phi) x the exact plane spread
    phi = np.radians(30.0)
    assert gardner_rms_spread_m(range_m=30_000.0, rms_half_angle_rad=THETA_T,
                                off_nadir_rad=phi) == pytest.approx(
        np.cos(phi) * plane_rms_spread_m(range_m=30_000.0, rms_half_angle_rad=THETA_T,
                                         incidence_rad=phi))


def test_receiver_kernel_and_rice_bandwidth():
    h = receiver_kernel(5.0)
    assert h.sum() == pytest.approx(1.0)
    assert np.sum(h**2) == pytest.approx(1 / (2 * np.sqrt(np.pi) * 5.0), rel=1e-3)  # +/-4 sigma
    assert receiver_kernel(0.3).tolist() == [1.0]
    b3 = 50e6
    sig_h = np.sqrt(np.log(2)) / (2 * np.pi * b3)
    assert rice_bandwidth_hz(sig_h) == pytest.approx(np.sqrt(3 / (2 * np.log(2))) * b3)


@pytest.mark.parametrize("kind", ["apd", "photon_counting"])
@pytest.mark.parametrize("sample_period_ns", [0.5, 0.2])
def test_single_ray_noise_free_all_detectors_exact(kind, sample_period_ns):
    """(a) one ray, no noise: first = avg = peak = last = true range (< 1 mm)."""
    rng = np.random.default_rng(1)
    truth = 30_000.0 + rng.uniform(-50, 50, 24)  # random sub-sample phases
    det = DetectorParams(detector=kind, threshold_pe=20.0 if kind == "apd" else 2, **QUIET)
    chain = receiver_chain(det, pulse_width_ns=6.0, sample_period_ns=sample_period_ns)
    sig_sys = chain.sigma_sys_m
    # peak amplitudes from 1.5 to 5e7 x the threshold
    signal = (np.geomspace(1.5, 5e7, truth.size) * det.threshold_pe / chain.amplitude_per_pe())[:, None]
    res = run(truth[:, None], signal, detector=det, sample_period_ns=sample_period_ns,
              range_bias_m=0.25)
    for name in ("range_first_m", "range_avg_m", "range_peak_m", "range_last_m"):
        np.testing.assert_allclose(getattr(res, name) - 0.25, truth, atol=1e-3, rtol=0)
    assert res.detected_first.all() and res.detected_avg.all()
    assert not res.false_alarm_first.any()
    np.testing.assert_allclose(res.signal_pe, signal[:, 0])
    np.testing.assert_allclose(res.echo_width_m, sig_sys, rtol=1e-3)
    if kind == "apd":  # walk correction = closed-form walk of the system pulse (up to the interpolation)
        np.testing.assert_allclose(res.walk_correction_m, range_walk_m(
            sigma_m=sig_sys, amplitude_pe=res.peak_amplitude_pe,
            threshold_pe=res.threshold_pe), atol=0.01 * (sample_period_ns / 0.5) ** 2)
    else:  # the expected events in the coincidence window (tau = FWHM) reach k = 2 at -walk
        tau = C / 2 * 6e-9
        for n_i, w_i in zip(signal[:, 0], res.walk_correction_m):
            d = optimize.brentq(lambda d: n_i * (stats.norm.cdf(d / sig_sys) - stats.norm.cdf((d - tau) / sig_sys))
                                - 2.0, -12 * sig_sys, tau / 2)
            assert w_i == pytest.approx(-d, abs=1e-4)


def _plane_ranges(range_m, incidence_rad, tx, ty):
    """Ranges of rays (tan tx, tan ty, 1) to the plane through (0, 0, R) tilted about y."""
    n = np.array([np.sin(incidence_rad), 0.0, -np.cos(incidence_rad)])
    d = np.stack([np.tan(tx), np.tan(ty), np.ones_like(tx)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return -range_m * np.cos(incidence_rad) / (d @ n)


@pytest.mark.parametrize("incidence_deg", [30.0, 40.0, 50.0])
def test_tilted_plane_beam(incidence_deg):
    """(b) Gaussian beam on a tilted plane at 30 km (noisy APD, 50 shots averaged)."""
    r0, inc = 30_000.0, np.radians(incidence_deg)
    qx = stats.norm.ppf((np.arange(61) + 0.5) / 61)  # Gaussian-distributed angles, equal weights
    qy = stats.norm.ppf((np.arange(7) + 0.5) / 7)
    tx, ty = (a.ravel() * THETA_T for a in np.meshgrid(qx, qy))
    rays = _plane_ranges(r0, inc, tx, ty)
    n_shots, n_total = 50, 20_000.0
    det = DetectorParams()
    res = run(np.tile(rays, (n_shots, 1)), n_total / rays.size, detector=det, background=1.5e8,
              rng=3)
    assert res.detected_first.all() and res.detected_avg.all() and not res.false_alarm_first.any()
    sig_sys = C / 2 * np.hypot(6e-9 / FWHM_PER_SIGMA, det.receiver_rms_s(6.0))
    sigma_r = gardner_rms_spread_m(range_m=r0, rms_half_angle_rad=THETA_T, slope_rad=inc)
    sigma_p = np.hypot(sigma_r, sig_sys)
    chain = receiver_chain(det, pulse_width_ns=6.0, sample_period_ns=0.5)
    amp = n_total * chain.amplitude_per_pe() * sig_sys / sigma_p
    # average return: the centre range within a few cm
    assert abs(np.mean(res.range_avg_m) - r0) < 0.05
    # echo rms width: Gardner spreading combined with the system pulse, within 10 %
    assert np.mean(res.echo_width_m) == pytest.approx(sigma_p, rel=0.10)
    # raw leading-edge crossing: early by sigma_p sqrt(2 ln(A/V)) within 20 %
    raw_lead = np.mean(res.range_avg_m - (res.range_first_m - res.walk_correction_m))
    assert raw_lead == pytest.approx(range_walk_m(sigma_m=sigma_p, amplitude_pe=amp,
                                                  threshold_pe=20.0), rel=0.20)
    # reported first return (walk-corrected for the system pulse): early by
    # (sigma_p - sigma_sys) sqrt(2 ln(A/V)) within 20 %
    lead = np.mean(res.range_avg_m - res.range_first_m)
    assert lead == pytest.approx((sigma_p - sig_sys) * np.sqrt(2 * np.log(amp / 20.0)), rel=0.20)
    assert np.mean(res.range_last_m - res.range_avg_m) == pytest.approx(lead, rel=0.20)


def test_range_noise_statistics():
    """(c) drawn range noise std = range_noise_m / 3 (99 % chi-square interval), 1e4 shots."""
    n = 10_000
    truth = np.full((n, 1), 20_000.0)
    det = DetectorParams(**QUIET)
    res = run(truth, 2000.0, detector=det, range_noise_m=0.5, range_bias_m=0.1, rng=11)
    sigma = 0.5 / 3
    lo, hi = stats.chi2.ppf([0.005, 0.995], n - 1)
    for name in ("first", "avg"):
        err = getattr(res, f"range_{name}_m") - truth[:, 0] - 0.1
        np.testing.assert_allclose(err, getattr(res, f"range_noise_{name}_m"), atol=1e-6)
        var = np.var(err, ddof=1)
        assert lo <= (n - 1) * var / sigma**2 <= hi
        assert abs(err.mean()) < 3.3 * sigma / np.sqrt(n)
    r = np.corrcoef(res.range_noise_first_m, res.range_noise_avg_m)[0, 1]
    assert abs(r) < 3.3 / np.sqrt(n)
    np.testing.assert_array_equal(res.range_bias_m, 0.1)


def _noise_model(det, background, sample_period_ns=0.5, pulse_width_ns=6.0):
    """The documented APD noise model at the baseline, rebuilt from the closed forms of
    sim.sensor.receiver: sigma^2 = tau^2 [F A_h (b + I_d / q) + (i_n / q M)^2 A_h / 2]."""
    q = 1.602176634e-19
    sig_f = pulse_width_ns * 1e-9 / FWHM_PER_SIGMA
    sig_h = det.receiver_rms_s(pulse_width_ns)
    a_h, tau = 1 / (2 * np.sqrt(np.pi) * sig_h), 2 * np.sqrt(np.pi) * sig_f
    rate = background + det.dark_current_a / q
    var = tau**2 * (det.excess_noise_factor * a_h * rate
                    + (det.amplifier_noise_a_per_rthz / (q * det.apd_gain)) ** 2 * a_h / 2)
    dt = sample_period_ns * 1e-9
    return np.sqrt(var), np.exp(-dt**2 / (4 * sig_h**2)), dt


def test_false_alarm_statistics_apd():
    """(d) pure background: P(false alarm) = 1 - exp(-expected) (binomial 99 %)."""
    n = 10_000
    sigma = _noise_model(DetectorParams(), 1.5e8)[0]
    thr = 4.3 * sigma
    det = DetectorParams(threshold_pe=thr)
    # the analogue comparator's Rice rate, 1 / (2 pi sqrt(2) sigma_h) exp(-V^2 / 2 sigma^2)
    rate = np.exp(-0.5 * (thr / sigma) ** 2) / (2 * np.pi * np.sqrt(2) * det.receiver_rms_s(6.0))
    gate = 2 * (BASE["max_range_m"] - BASE["min_range_m"]) / C
    p = 1 - np.exp(-rate * gate)
    assert 0.2 < p < 0.9
    res = run(np.full((n, 3), np.nan), 0.0, detector=det, background=1.5e8, rng=2)
    assert binomial_ok(res.false_alarm_first.sum(), n, p)
    np.testing.assert_array_equal(res.false_alarm_first, res.detected_first)
    assert not res.detected_avg.any() and np.all(res.p_detect == 0)
    fa = res.range_first_m[res.false_alarm_first]
    assert np.all((fa >= BASE["min_range_m"]) & (fa <= BASE["max_range_m"]))
    # first event of a Poisson process, truncated to the gate: KS against its CDF
    lam = rate * 2 / C  # per metre of range
    length = BASE["max_range_m"] - BASE["min_range_m"]

    def cdf(x):
        return (1 - np.exp(-lam * (x - BASE["min_range_m"]))) / (1 - np.exp(-lam * length))
    assert stats.kstest(fa, cdf).pvalue > 0.001
    np.testing.assert_allclose(res.background_pe, 1.5e8 * gate)


def test_false_alarm_rate_matches_synthesised_noise():
    """The analytic up-crossing rate equals the crossings of the noise actually synthesised."""
    n = 4000
    det = DetectorParams(threshold_pe=4.0, amplifier_noise_a_per_rthz=1e-12)
    res = run(np.full((n, 1), np.nan), 0.0, detector=det, background=1.5e8, rng=4,
              keep_waveforms=True)
    sigma, rho1, dt = _noise_model(det, 1.5e8)
    x = res.waveforms.astype(np.float64)
    x = x[:, ~np.isnan(x).any(axis=0)]
    assert np.std(x) == pytest.approx(sigma, rel=0.01)
    ups = np.sum((x[:, :-1] < 4.0) & (x[:, 1:] >= 4.0))
    p = sampled_upcrossing_rate_hz(threshold_pe=4.0, noise_sigma_pe=sigma, sample_period_s=dt,
                                   lag1_correlation=rho1) * dt
    lag1 = np.mean(x[:, :-1] * x[:, 1:]) / np.mean(x * x)
    assert lag1 == pytest.approx(rho1, abs=0.005)
    lo, hi = stats.poisson.interval(0.99, p * x.shape[0] * (x.shape[1] - 1))
    assert lo <= ups <= hi


def test_false_alarm_statistics_photon_counting():
    """No echo: the first background k-coincidence in the gate follows Naus' rate (per second, no bin)."""
    n = 10_000
    det = DetectorParams(detector="photon_counting", threshold_pe=3, dark_count_rate_hz=0.0)
    bg = 5.7e6
    gate_s = 2 * (BASE["max_range_m"] - BASE["min_range_m"]) / C
    nu = photon_counting_false_alarm_rate_hz(background_rate_hz=bg, threshold_counts=3, coincidence_window_s=6e-9)
    p = -np.expm1(-nu * gate_s)
    assert 0.2 < p < 0.9
    res = run(np.full((n, 1), np.nan), 0.0, detector=det, background=bg, rng=6)
    assert binomial_ok(res.false_alarm_first.sum(), n, p)


def test_threshold_from_false_alarm_rate():
    det = DetectorParams(false_alarm_rate_hz=1e3)
    bg = np.array([0.0, 1e8, 1e9])
    res = run(np.full((3, 1), np.nan), 0.0, detector=det, background=bg)
    sigma = np.array([_noise_model(det, b)[0] for b in bg])
    expected = threshold_for_false_alarm_rate(false_alarm_rate_hz=1e3, noise_sigma_pe=sigma,
                                              bandwidth_hz=rice_bandwidth_hz(
                                                  det.receiver_rms_s(6.0)))
    np.testing.assert_allclose(res.threshold_pe, expected, rtol=1e-12)
    assert np.all(np.diff(res.threshold_pe) > 0)  # adaptive: brighter scene, higher threshold
    pc = DetectorParams(detector="photon_counting", false_alarm_rate_hz=1e3)
    res = run(np.full((3, 1), np.nan), 0.0, detector=pc, background=bg)
    b = bg + pc.dark_count_rate_hz
    for bi, ki in zip(b, res.threshold_pe):
        nu = [photon_counting_false_alarm_rate_hz(background_rate_hz=bi, threshold_counts=kk, coincidence_window_s=6e-9)
              for kk in (ki, ki - 1)] if ki > 1 else [photon_counting_false_alarm_rate_hz(
                  background_rate_hz=bi, threshold_counts=1, coincidence_window_s=6e-9), np.inf]
        assert nu[0] <= 1e3 < nu[1]


def test_photon_counting_dead_time_saturates_the_expected_record():
    """Noise off: the stored record is the expected registered events per bin, lambda dt / (1 + lambda tau_d)."""
    kw = dict(detector="photon_counting", threshold_pe=1, dark_count_rate_hz=0.0, noise=False)
    truth, n_sig = 20_000.0, 40.0
    for det in (DetectorParams(**kw), DetectorParams(dead_time_ns=1.0, **kw)):
        res = run(np.full((1, 1), truth), n_sig, detector=det, keep_waveforms=True)
        w = res.waveforms[0].astype(np.float64)
        ok = np.isfinite(w)
        t = res.waveform_start_s[0] + np.arange(w.size) * 0.5e-9 - 2 * truth / C
        lam = n_sig * stats.norm.pdf(t, scale=6e-9 / FWHM_PER_SIGMA)
        expected = lam * 0.5e-9 / (1 + lam * det.dead_time_ns * 1e-9)
        np.testing.assert_allclose(w[ok], expected[ok], rtol=2e-6, atol=1e-5)  # 0 beyond each ray's +/- 5 sigma


def test_photon_counting_p_detect_is_the_coincidence_model():
    """p_detect = P(k-coincidence) of the shot's expected profile (coincidence.photon_counting_detection_probability
    on a fine closed-form grid, independent of the sample period) x P(no false alarm before the window)."""
    det = DetectorParams(detector="photon_counting", threshold_pe=3, dark_count_rate_hz=0.0)
    sig_t = 6e-9 / FWHM_PER_SIGMA
    t = np.arange(-5 * sig_t, 5 * sig_t, sig_t / 200)
    ref = photon_counting_detection_probability(signal_rate_hz=4.0 * stats.norm.pdf(t, scale=sig_t),
                                                background_rate_hz=0.0, time_step_s=sig_t / 200, threshold_counts=3,
                                                coincidence_window_s=6e-9)
    for sp in (0.25, 0.5, 1.0):
        res = run((20_000.0 + np.arange(4) * 0.01)[:, None], 4.0, detector=det, sample_period_ns=sp)
        np.testing.assert_allclose(res.p_detect, ref, rtol=2e-3)


def test_apd_p_detect_and_snr_at_expected_peak():
    det = DetectorParams()
    res = run(np.array([[25_000.0]]), 400.0, detector=det, background=1e8)
    chain = receiver_chain(det, pulse_width_ns=6.0, sample_period_ns=0.5)
    dr = C * 0.25e-9
    off = np.round(25_000.0 / dr) * dr - 25_000.0  # peak sample vs the echo centre
    amp = 400.0 * chain.amplitude_per_pe() * np.exp(-0.5 * (off / chain.sigma_sys_m) ** 2)
    # shot-noise variance profile of the echo (rms sqrt(sigma_f^2 + sigma_h^2 / 2)) + baseline
    sig_f = 6e-9 / FWHM_PER_SIGMA
    sig_h = det.receiver_rms_s(6.0)
    a_h, tau = 1 / (2 * np.sqrt(np.pi) * sig_h), 2 * np.sqrt(np.pi) * sig_f
    sig_shot = np.sqrt(sig_f**2 + sig_h**2 / 2) * C / 2
    shot = (400.0 * np.exp(-0.5 * (off / sig_shot) ** 2) / (np.sqrt(2 * np.pi) * sig_shot / (C / 2)))
    sigma = np.sqrt(_noise_model(det, 1e8)[0] ** 2 + tau**2 * det.excess_noise_factor * a_h * shot)
    assert res.snr[0] == pytest.approx(amp / sigma, rel=1e-6)
    assert res.p_detect[0] == pytest.approx(stats.norm.sf((20 - amp) / sigma), rel=1e-6)


def test_no_hit_noise_free_and_gate():
    det = DetectorParams(**QUIET)
    ranges = np.array([[np.nan, np.nan], [50.0, 40_000.0], [20_000.0, np.nan]])
    res = run(ranges, 1000.0, detector=det)
    assert not res.detected_first[:2].any() and not res.detected_avg[:2].any()
    assert np.isnan(res.range_first_m[:2]).all() and np.isnan(res.range_noise_first_m[:2]).all()
    np.testing.assert_array_equal(res.p_detect[:2], 0.0)
    assert res.detected_first[2] and res.signal_pe.tolist() == [0.0, 0.0, 1000.0]


def test_deterministic_and_truncation():
    rng = np.random.default_rng(0)
    ranges = 30_000.0 + rng.normal(0, 3.0, (200, 37))
    args = dict(detector=DetectorParams(), background=1.5e8, range_noise_m=0.5)
    a, b = run(ranges, 50.0, rng=5, **args), run(ranges, 50.0, rng=5, **args)
    c = run(ranges, 50.0, rng=6, **args)
    for name in ("range_first_m", "range_avg_m", "detected_first", "range_noise_avg_m"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.range_avg_m, c.range_avg_m, equal_nan=True)
    spread = np.array([[10_000.0, 10_300.0], [10_000.0, 10_001.0]])
    res = run(spread, 1000.0, detector=DetectorParams(**QUIET), max_window_samples=512,
              keep_waveforms=True)
    assert res.window_truncated.tolist() == [True, False]
    assert res.waveforms.shape == (2, 512) and res.waveforms.dtype == np.float32
    assert np.isnan(res.waveforms[1, -1]) and not np.isnan(res.waveforms[0]).any()
    assert res.range_first_m[0] == pytest.approx(10_000.0, abs=1e-3)
    assert np.all(res.waveform_start_s * C / 2 <= 10_000.0 - 2.5)


def test_validation_errors():
    det = DetectorParams()
    with pytest.raises(ValueError, match="ray_signal_pe"):
        simulate_returns(ray_range_m=np.ones((2, 3)), ray_signal_pe=np.ones((2, 2)),
                         background_pe_per_s=0.0, detector=det, seed=0, **BASE)
    for key in ("sample_period_ns", "pulse_width_ns"):
        with pytest.raises(ValueError, match=key):
            run(np.ones((1, 1)) * 1000, 1.0, detector=det, **{key: 1e-300})
    with pytest.raises(ValueError, match="min_range_m"):
        run(np.ones((1, 1)) * 1000, 1.0, detector=det, min_range_m=5e4)


def test_1000_shots_of_37_rays_give_one_answer_per_shot():
    """The size of the old timed test, checked for results (its timing is benchmarks/bench_kernels.py)."""
    rng = np.random.default_rng(0)
    ranges = 30_000.0 + rng.normal(0, 3.0, (1000, 37))
    res = run(ranges, 100.0, detector=DetectorParams(), background=1.5e8, range_noise_m=0.5)
    assert res.range_first_m.shape == (1000,) and res.range_avg_m.shape == (1000,)
    det = np.asarray(res.detected_avg)
    assert det.mean() > 0.99  # 100 pe per ray: every shot is seen
    assert np.all(np.abs(np.asarray(res.range_avg_m)[det] - 30_000.0) < 10.0)
