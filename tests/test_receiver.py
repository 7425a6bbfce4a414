"""Closed-form tests of the physical receiver chain (sim.sensor.receiver) and the per-shot
effects of sim.sensor.waveform: sample-period invariance, noise vs bandwidth, matched-filter
optimum, saturation, speckle, energy jitter, light time, TOF quantisation, chunk invariance,
sizes refused before work."""

import numpy as np
import pytest
from scipy import stats

from sim.sensor import _wavekernels as kern
from sim.sensor.detection import DetectorParams
from sim.sensor.receiver import FWHM_PER_SIGMA, receiver_chain, waveform_sizes
from sim.sensor.waveform import light_time_range_m, simulate_returns

C = 299_792_458.0
Q = 1.602176634e-19
B_MATCHED = np.sqrt(np.log(2)) / (2 * np.pi * 6e-9 / FWHM_PER_SIGMA)  # 52 MHz for 6 ns


def plate(n_pe, *, n=3000, det=None, sample_period_ns=0.5, seed=1, range_m=10_000.0, spread_m=1.0, **kw):
    """n shots of a flat plate at normal incidence (one ray, random sub-sample phases)."""
    det = det or DetectorParams()
    rr = range_m + np.random.default_rng(seed).uniform(0, spread_m, (n, 1))
    args = dict(background_pe_per_s=0.0, detector=det, pulse_width_ns=6.0, sample_period_ns=sample_period_ns,
                min_range_m=range_m - 1000.0, max_range_m=range_m + 1000.0, range_noise_m=0.0, range_bias_m=0.0,
                seed=seed)
    args.update(kw)
    return simulate_returns(ray_range_m=rr, ray_signal_pe=np.full((n, 1), float(n_pe)), **args), rr[:, 0]


def e50(det, sample_period_ns, grid=np.geomspace(2, 60, 16)):
    """Echo photoelectrons for 50 % first-return detection on the echo (log-interpolated)."""
    frac = []
    for n_pe in grid:
        res, _ = plate(n_pe, det=det, sample_period_ns=sample_period_ns)
        frac.append(np.mean(res.detected_first & ~res.false_alarm_first))
    frac = np.maximum.accumulate(np.asarray(frac))
    return float(np.exp(np.interp(0.5, frac, np.log(grid))))


def test_sample_period_changes_e50_by_sampling_loss_only():
    """Issue 11.1: 0.25 / 0.5 / 1 ns digitisers give the same 50 %-detection energy within 3 %."""
    det = DetectorParams()
    vals = [e50(det, sp) for sp in (0.25, 0.5, 1.0)]
    assert max(vals) / min(vals) < 1.03
    # and the analytic expectation at the peak is the same figure for all three
    p = [plate(25.0, det=det, sample_period_ns=sp, n=50)[0].p_detect.mean() for sp in (0.25, 0.5, 1.0)]
    assert max(p) - min(p) < 0.01


def test_matched_bandwidth_is_the_most_sensitive_at_fixed_false_alarm_rate():
    """Amplifier-noise-limited receiver (3 pA/sqrt(Hz)): wider (and narrower) than matched costs
    sensitivity at the same false-alarm rate. (Shot-noise-limited, a wider filter does not: the
    shot-noise SNR grows as the filter narrows the pulse less - physics, not a defect.)"""
    e = {f: e50(DetectorParams(bandwidth_hz=f * B_MATCHED, false_alarm_rate_hz=1e3, amplifier_noise_a_per_rthz=3e-12),
                0.5, grid=np.geomspace(20, 150, 16)) for f in (0.5, 1.0, 2.0)}
    assert e[2.0] > 1.03 * e[1.0] and e[0.5] > 1.05 * e[1.0]


@pytest.mark.parametrize("sample_period_ns", [0.25, 1.0])
@pytest.mark.parametrize("factor", [1.0, 4.0])
def test_noise_variance_vs_bandwidth_closed_form(sample_period_ns, factor):
    """Amplifier noise at the filter output: var = tau^2 (i_n / q M)^2 B_N, B_N = 1 / (4 sqrt(pi) sigma_h),
    so it grows with the bandwidth and does not depend on the sample period (99 % chi-square)."""
    det = DetectorParams(bandwidth_hz=factor * B_MATCHED, dark_current_a=0.0, amplifier_noise_a_per_rthz=2e-12,
                         threshold_pe=1e6)
    res, _ = plate(0.0, n=400, det=det, sample_period_ns=sample_period_ns, keep_waveforms=True)
    x = res.waveforms.astype(np.float64)
    x = x[:, ~np.isnan(x).any(axis=0)]
    sig_f = 6e-9 / FWHM_PER_SIGMA
    sig_h = np.sqrt(np.log(2)) / (2 * np.pi * factor * B_MATCHED)
    var = (2 * np.sqrt(np.pi) * sig_f) ** 2 * (2e-12 / (Q * 100.0)) ** 2 / (4 * np.sqrt(np.pi) * sig_h)
    # samples are correlated: use one sample per 4 sigma_h per shot as independent
    step = max(1, int(np.ceil(4 * sig_h / (sample_period_ns * 1e-9))))
    xs = x[:, ::step].ravel()
    lo, hi = stats.chi2.ppf([0.005, 0.995], xs.size - 1)
    assert lo <= (xs.size - 1) * np.var(xs, ddof=1) / var <= hi


def test_rays_per_window_recurrence_matches_direct_exp():
    """The compiled exp-free recurrence equals the direct Gaussian within 1e-12 relative."""
    rng = np.random.default_rng(0)
    centre = rng.uniform(20, 180, (5, 7))
    weight = rng.uniform(0.5, 2, (5, 7))
    n_len = np.array([200, 150, 200, 90, 200], dtype=np.int64)
    out1, out2 = np.zeros((5, 200)), np.zeros((5, 200))
    kern.gaussian_sums(centre, weight, n_len, 1.3, 6.0, np.full(5, 30.0), 0.7, 4.0, np.full(5, 20.0), out1, out2)
    k = np.arange(200)
    for i in range(5):
        d = k[None, :] - centre[i][:, None]
        for out, amp, sig, half in ((out1, 1.3, 6.0, 30.0), (out2, 0.7, 4.0, 20.0)):
            ref = (amp * weight[i][:, None] * np.exp(-0.5 * (d / sig) ** 2) * (np.abs(d) <= half)).sum(0)
            ref[n_len[i]:] = 0.0
            np.testing.assert_allclose(out[i], ref, rtol=1e-12, atol=1e-14)
    # the two sums run side by side: each equals the sum computed alone
    alone = np.zeros((5, 200))
    kern.gaussian_sums(centre, weight, n_len, 1.3, 6.0, np.full(5, 30.0), 0.0, 4.0, np.full(5, 20.0), alone,
                       np.zeros((5, 200)))
    assert alone.tobytes() == out1.tobytes()


def test_fused_noisy_waveform_equals_its_definition_bit_for_bit():
    """noisy_waveform = s + sqrt(v + sigma_0^2) (c * ndtri(counter uniforms)), clipped, 0 past n_len,
    bit for bit the numpy definition (waveform.noisy_waveform_definition), which is also checked
    against scipy's ufunc ndtri and a direct FIR sum here."""
    from scipy.special import ndtri

    from sim import seeding
    from sim.sensor.waveform import noisy_waveform_definition

    assert kern.ndtri_is_scipys()  # the compiled ndtri is scipy's here: the kernel route is tested
    rng = np.random.default_rng(4)
    n, length = 6, 120
    taps = np.exp(-0.5 * (np.arange(-9, 10) / 3.0) ** 2)
    taps /= np.sqrt(np.sum(taps**2))
    s, v = rng.uniform(0, 50, (n, length)), rng.uniform(0, 5, (n, length))
    nv = rng.uniform(1, 3, n)
    n_len = np.array([120, 100, 7, 120, 0, 64], dtype=np.int64)
    shot, beam = np.array([0, 5, 123456789, 7, 3, 2**40]), np.array([0, 4, 1, 0, 2, 3])
    key = np.uint64(seeding.stream_key(11, "detection.waveform"))
    z = ndtri(seeding.counter_uniform(11, "detection.waveform", shot[:, None], beam[:, None],
                                      np.arange(length + taps.size - 1)[None, :]))
    direct = np.array([[np.dot(taps, z[i, k:k + taps.size]) for k in range(length)] for i in range(n)])
    for sat in (np.nan, 40.0):
        ref = noisy_waveform_definition(seed=11, shot_id=shot, beam_id=beam, kernel=taps, s=s, v=v, noise_var=nv,
                                        n_len=n_len, saturation=sat)
        out = np.full((n, length), -1.0)
        kern.noisy_waveform(key, shot, beam, taps, s, v, nv, n_len, sat, out)
        assert out.tobytes() == ref.tobytes()
        inside = np.arange(length)[None, :] < n_len[:, None]
        expect = s + np.sqrt(v + nv[:, None]) * direct
        expect = np.minimum(expect, sat) if sat == sat else expect
        np.testing.assert_allclose(ref[inside], expect[inside], rtol=1e-12, atol=1e-12)
        assert np.all(ref[~inside] == 0.0)
        assert (sat != sat) or ref.max() == sat


def test_compiled_ndtri_is_scipys_bit_for_bit():
    """The compiled ndtri (Cephes' algorithm) returns scipy.special.ndtri's bits on 2 M points: all
    three branches, both tails down to 1e-300, and the uniforms the noise draws reach."""
    from scipy.special import ndtri

    rng = np.random.default_rng(12)
    h = rng.integers(0, 2**53, 1_000_000, dtype=np.int64).astype(np.float64)
    k = np.arange(20_000, dtype=np.float64)
    u = np.concatenate([(h + 0.5) * 2.0**-53, (k + 0.5) * 2.0**-53, 1.0 - (k + 0.5) * 2.0**-53,
                        np.geomspace(1e-300, 0.5, 400_000), 1.0 - np.geomspace(1e-16, 0.5, 400_000),
                        np.linspace(0.0, 1.0, 200_001)[1:-1], [np.exp(-2.0), 1.0 - np.exp(-2.0), 0.5]])
    out = np.empty_like(u)
    kern.ndtri_array(u, out)
    assert out.tobytes() == ndtri(u).tobytes()
    edge = np.array([0.0, 1.0, -1.0, 2.0, np.nan, 5e-324])
    kern.ndtri_array(edge, out[:6])
    want = ndtri(edge)  # -inf, inf, NaN x 3 (the payload aside), the smallest subnormal's
    assert np.array_equal(np.isnan(out[:6]), np.isnan(want)) and out[[0, 1, 5]].tobytes() == want[[0, 1, 5]].tobytes()


def test_waveform_without_the_compiled_ndtri_is_the_same(monkeypatch):
    """Where the compiled ndtri is not scipy's bit for bit, the numpy definition gives the same shots."""
    rng = np.random.default_rng(8)
    rr = 9000.0 + rng.normal(0.0, 1.5, (40, 9))
    kw = dict(ray_range_m=rr, ray_signal_pe=np.full((40, 9), 30.0), background_pe_per_s=5e7,
              detector=DetectorParams(saturation_pe=150.0), pulse_width_ns=6.0, sample_period_ns=0.5,
              min_range_m=100.0, max_range_m=20_000.0, range_noise_m=0.3, range_bias_m=0.0, seed=5,
              keep_waveforms=True)
    a = simulate_returns(**kw)
    monkeypatch.setattr(kern, "ndtri_is_scipys", lambda: False)
    b = simulate_returns(**kw)
    for name, value in vars(a).items():
        if isinstance(value, np.ndarray):
            assert value.tobytes() == getattr(b, name).tobytes(), name


def test_sub_ns_pulse_is_resolved_by_internal_subdivision():
    """Issue 16: a 0.3 ns pulse on a 0.5 ns digitiser works; noise-free ranges exact (< 1 mm)."""
    det = DetectorParams(noise=False, amplifier_noise_a_per_rthz=0.0, dark_current_a=0.0)
    truth = 5000.0 + np.random.default_rng(2).uniform(0, 1, 20)  # (also: 200 pe to 2e8 pe, up to 1e7 x V)
    res = simulate_returns(ray_range_m=truth[:, None], ray_signal_pe=np.geomspace(200.0, 2e8, 20)[:, None],
                           background_pe_per_s=0.0,
                           detector=det, pulse_width_ns=0.3, sample_period_ns=0.5, min_range_m=100.0,
                           max_range_m=10_000.0, range_noise_m=0.0, range_bias_m=0.0, keep_waveforms=True)
    assert receiver_chain(det, pulse_width_ns=0.3, sample_period_ns=0.5).subdivision == 6
    for name in ("range_first_m", "range_avg_m", "range_peak_m", "range_last_m"):
        np.testing.assert_allclose(getattr(res, name), truth, atol=1e-3)
    # the stored waveform is the digitiser's: every 6th internal sample, 0.5 ns apart
    assert res.sample_period_s == 0.5e-9


def test_fine_sampling_works_with_a_larger_window_and_is_refused_clearly_otherwise():
    """Issue 16: sample_period 0.01 ns is not a silent dropout: refused naming the key, or run."""
    with pytest.raises(ValueError, match=r"sample_period_ns = 0.01.*max_window_samples"):
        plate(30.0, n=4, sample_period_ns=0.01)
    res, truth = plate(300.0, n=20, sample_period_ns=0.01, max_window_samples=8192)
    assert res.detected_first.all()
    assert np.all(np.abs(res.range_avg_m - truth) < 0.1)


@pytest.mark.parametrize("kw,key", [(dict(bandwidth_hz=1.0), "bandwidth_hz"),
                                    (dict(bandwidth_hz=1e-300), "bandwidth_hz"),
                                    (dict(pulse_width_ns=1e-300), "pulse_width_ns"),
                                    (dict(sample_period_ns=1e-300), "sample_period_ns")])
def test_absurd_sizes_are_refused_before_work(kw, key):
    """Issue 16: bandwidth 1 Hz / 1e-300 values: ValueError naming the key and the memory, no allocation."""
    from sim.scene import SceneError, parse_scene
    import tomllib
    from pathlib import Path

    d = tomllib.loads((Path(__file__).resolve().parents[1] / "scenes" / "quickstart.toml").read_text())
    d["lidar"].update(kw)
    with pytest.raises(SceneError, match=key):
        parse_scene(d)
    s = waveform_sizes(pulse_width_ns=kw.get("pulse_width_ns", 6.0), sample_period_ns=kw.get("sample_period_ns", 0.5),
                       bandwidth_hz=kw.get("bandwidth_hz"))
    assert max(s["subdivision"], s["echo_samples"], s["kernel_taps"]) > 2048


def test_chunking_never_changes_a_row():
    """Issue 13.6: draws keyed by (seed, shot_id, beam_id): any split of the rows gives the same values."""
    rng = np.random.default_rng(0)
    n = 60
    rr = 12_000.0 + rng.normal(0, 2.0, (n, 37))
    rr[5] = np.nan
    rr[17, :10] = 40_000.0  # partly out of the gate
    nn = rng.uniform(0.5, 3.0, (n, 37))
    shot, beam = np.repeat(np.arange(n // 2), 2), np.tile([0, 1], n // 2)
    det = DetectorParams(pulse_energy_jitter=0.05, speckle_modes=20.0)
    kw = dict(background_pe_per_s=1e8, detector=det, pulse_width_ns=6.0, sample_period_ns=0.5, min_range_m=100.0,
              max_range_m=30_000.0, range_noise_m=0.5, range_bias_m=0.0, seed=9)
    whole = simulate_returns(ray_range_m=rr, ray_signal_pe=nn, shot_id=shot, beam_id=beam, **kw)
    parts = [simulate_returns(ray_range_m=rr[s], ray_signal_pe=nn[s], shot_id=shot[s], beam_id=beam[s], **kw)
             for s in (slice(0, 7), slice(7, 31), slice(31, n))]
    for name in ("range_first_m", "range_avg_m", "range_peak_m", "range_last_m", "echo_width_m", "snr",
                 "detected_first", "false_alarm_first", "energy_factor", "range_noise_first_m"):
        np.testing.assert_array_equal(getattr(whole, name), np.concatenate([getattr(p, name) for p in parts]))
    # memory blocks (rows x longest window bounded) change nothing either
    import sim.sensor.waveform as wf

    old, wf._BLOCK_ELEMENTS = wf._BLOCK_ELEMENTS, 2000
    try:
        blocked = simulate_returns(ray_range_m=rr, ray_signal_pe=nn, shot_id=shot, beam_id=beam, **kw)
    finally:
        wf._BLOCK_ELEMENTS = old
    for name in ("range_first_m", "range_avg_m", "echo_width_m", "snr", "energy_factor"):
        np.testing.assert_array_equal(getattr(whole, name), getattr(blocked, name))
    other = simulate_returns(ray_range_m=rr, ray_signal_pe=nn, shot_id=shot + 1000, beam_id=beam, **kw)
    assert not np.array_equal(other.range_avg_m, whole.range_avg_m, equal_nan=True)


def test_saturation_clips_the_peak_not_the_leading_edge():
    """A strong echo clips at saturation_pe; its raw leading-edge crossing stays where the
    unclipped Gaussian crosses the threshold (noise off)."""
    kw = dict(noise=False, amplifier_noise_a_per_rthz=0.0, dark_current_a=0.0)
    lin, _ = plate(2000.0, n=5, det=DetectorParams(**kw))
    sat, _ = plate(2000.0, n=5, det=DetectorParams(saturation_pe=300.0, **kw))
    np.testing.assert_allclose(sat.peak_amplitude_pe, 300.0, rtol=0.03)  # (log-parabola on a flat top)
    assert np.all(lin.peak_amplitude_pe > 1900.0)
    raw = lambda r: r.range_first_m - r.walk_correction_m  # noqa: E731
    np.testing.assert_allclose(raw(sat), raw(lin), atol=1e-9)
    # the walk correction from the clipped amplitude under-corrects: the first return is early
    assert np.all(sat.range_first_m < lin.range_first_m - 0.1)


def test_speckle_gamma_statistics_and_energy_jitter():
    """Speckle: energy factor ~ Gamma(M, 1/M) (mean 1, variance 1/M, KS); jitter: variance sigma^2."""
    n = 4000
    for m in (1.0, 8.0):
        res, _ = plate(100.0, n=n, det=DetectorParams(speckle_modes=m, noise=False), seed=4)
        f = res.energy_factor
        assert stats.kstest(f, stats.gamma(a=m, scale=1.0 / m).cdf).pvalue > 1e-3
        lo, hi = stats.chi2.ppf([0.005, 0.995], n - 1)
        assert lo <= (n - 1) * np.var(f, ddof=1) * m <= hi
        np.testing.assert_allclose(res.signal_pe, 100.0)  # expected signal stays the link budget's
    res, _ = plate(100.0, n=n, det=DetectorParams(pulse_energy_jitter=0.1, noise=False), seed=5)
    lo, hi = stats.chi2.ppf([0.005, 0.995], n - 1)
    assert lo <= (n - 1) * np.var(res.energy_factor, ddof=1) / 0.01 <= hi
    assert abs(res.energy_factor.mean() - 1) < 3.3 * 0.1 / np.sqrt(n)


def test_light_time_offset_closed_form():
    """Receive position after the round trip: R c (c - v_u) / (c^2 - v^2), -R v_u / c to first order
    (-4.9 cm at 17.3 km, 850 m/s towards the target); the detectors report it."""
    r, vu = 17_320.0, 850.0
    assert light_time_range_m(range_m=r, los_velocity_mps=vu) - r == pytest.approx(-r * vu / C, rel=1e-5)
    # exact: t = 2 R (c - v_u) / (c^2 - v^2) solves c t = R + |R u - v t| (v along u)
    t = 2 * r * (C - vu) / (C**2 - vu**2)
    assert C * t == pytest.approx(r + abs(r - vu * t), rel=1e-14)
    det = DetectorParams(noise=False, amplifier_noise_a_per_rthz=0.0, dark_current_a=0.0)
    res, truth = plate(500.0, n=6, det=det, range_m=r, los_velocity_mps=np.full(6, vu))
    np.testing.assert_allclose(res.range_avg_m - truth, -truth * vu / C, atol=1e-3)
    np.testing.assert_allclose(res.light_time_offset_m, -truth * vu / C, rtol=1e-4)


def test_tof_counter_quantisation():
    """First returns are multiples of c tau / 2; the error is uniform (variance q^2 / 12)."""
    det = DetectorParams(noise=False, amplifier_noise_a_per_rthz=0.0, dark_current_a=0.0, tof_resolution_ns=2.0)
    res, truth = plate(500.0, n=3000, det=det, spread_m=100.0)
    q = C * 2e-9 / 2
    k = res.range_first_m / q
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    free, _ = plate(500.0, n=3000, det=DetectorParams(noise=False, amplifier_noise_a_per_rthz=0.0, dark_current_a=0.0),
                    spread_m=100.0)
    err = res.range_first_m - free.range_first_m
    assert np.all(np.abs(err) <= q / 2 + 1e-9)
    lo, hi = stats.chi2.ppf([0.005, 0.995], err.size - 1)
    assert lo <= (err.size - 1) * np.var(err, ddof=1) / (q**2 / 12) <= hi


def test_echo_width_defined_for_every_detected_weak_echo():
    """Issue 14.9: echo_width_m is defined (finite, > 0) for every detected echo, even at low SNR."""
    res, _ = plate(22.0, n=3000)
    fired = res.detected_first & ~res.false_alarm_first
    assert fired.sum() > 500
    w = res.echo_width_m[fired]
    assert np.all(np.isfinite(w) & (w > 0))
    # and the high-SNR width is the system pulse's rms
    strong, _ = plate(5000.0, n=50)
    chain = receiver_chain(DetectorParams(), pulse_width_ns=6.0, sample_period_ns=0.5)
    assert np.median(strong.echo_width_m) == pytest.approx(chain.sigma_sys_m, rel=0.05)


def test_width_corrected_first_return_removes_the_slope_walk():
    """On a tilted plate (spread echo) the width-corrected first return sits at the centroid,
    while the pulse-template correction leaves the (sigma_p - sigma_sys) sqrt(2 ln(A/V)) lead."""
    rng = np.random.default_rng(3)
    n, spread = 200, 2.0
    rr = 10_000.0 + stats.norm.ppf((np.arange(101) + 0.5) / 101)[None, :] * spread + 0 * rng.random((n, 1))
    res = simulate_returns(ray_range_m=rr, ray_signal_pe=np.full(rr.shape, 20.0), background_pe_per_s=0.0,
                           detector=DetectorParams(), pulse_width_ns=6.0, sample_period_ns=0.5, min_range_m=9000.0,
                           max_range_m=11000.0, range_noise_m=0.0, range_bias_m=0.0, seed=2)
    ok = res.detected_first & ~res.false_alarm_first
    lead_template = np.mean(res.range_avg_m[ok] - res.range_first_m[ok])
    lead_wc = np.mean(res.range_avg_m[ok] - res.range_first_wc_m[ok])
    assert lead_template > 1.0
    assert abs(lead_wc) < 0.2 * lead_template


def test_preflight_knows_the_waveform_stage():
    """The waveform stage registers its (bounded) block memory and the stored waveforms with preflight."""
    import tomllib
    from pathlib import Path

    import sim.sensor.waveform  # noqa: F401 (registers the estimator)
    from sim.preflight import estimate_scene
    from sim.scene import parse_scene

    d = tomllib.loads((Path(__file__).resolve().parents[1] / "scenes" / "quickstart.toml").read_text())
    d["output"]["waveforms"] = True
    est = {e.key: e for e in estimate_scene(parse_scene(d))}
    assert 0 < est["lidar.max_window_samples"].nbytes < 2**30
    # 1000 shots x (10 sigma_sys / 0.5 ns = 72 samples) x float32 x 2 copies
    assert est["output.waveforms"].nbytes == pytest.approx(1000 * 72 * 4 * 2, rel=0.05)


def test_row_kernels_on_threads_give_the_same_bits(monkeypatch):
    """The Gaussian sums and the noise pass split in row blocks over threads (in_row_blocks): each
    row is computed from its own inputs, so the same bits as one call on the whole chunk."""
    rng = np.random.default_rng(21)
    n, r, length = 37, 9, 160
    centre, weight = rng.uniform(10, 150, (n, r)), rng.uniform(0, 50, (n, r))
    weight[rng.random((n, r)) < 0.2] = 0.0
    n_len = rng.integers(0, length + 1, n).astype(np.int64)
    half1, half2 = np.full(n, 25.0), np.full(n, 21.0)
    sums = []
    for min_samples in (1 << 40, 1):  # one call, then row blocks on every core
        monkeypatch.setattr(kern, "MIN_SAMPLES_PER_THREAD", min_samples)
        o1, o2 = np.zeros((n, length)), np.zeros((n, length))
        kern.in_row_blocks(kern.gaussian_sums, (centre, weight, n_len, 1.3, 5.0, half1, 0.7, 4.2, half2, o1, o2),
                           (0, 1, 2, 5, 8, 9, 10), n_rows=n, n_samples=n * length)
        x = np.full((n, length), -1.0)
        taps = np.array([0.2, 0.5, 0.8, 0.5, 0.2])
        kern.in_row_blocks(kern.noisy_waveform, (np.uint64(7), np.arange(n), np.zeros(n, np.int64), taps, o1, o2,
                                                 np.ones(n), n_len, np.nan, x), (1, 2, 4, 5, 6, 7, 9),
                           n_rows=n, n_samples=n * length)
        sums.append((o1, o2, x))
    direct1, direct2 = np.zeros((n, length)), np.zeros((n, length))
    kern.gaussian_sums(centre, weight, n_len, 1.3, 5.0, half1, 0.7, 4.2, half2, direct1, direct2)
    for (a1, a2, ax), (b1, b2, bx) in zip(sums[:1], sums[1:]):
        assert a1.tobytes() == b1.tobytes() == direct1.tobytes() and a2.tobytes() == b2.tobytes() == direct2.tobytes()
        assert ax.tobytes() == bx.tobytes() and np.all(ax[np.arange(length)[None, :] >= n_len[:, None]] == 0.0)
