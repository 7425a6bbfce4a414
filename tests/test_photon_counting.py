"""Photon-counting receiver (sim.sensor.photon_counting): per-event simulation, non-paralysable dead
time and the k-coincidence detector against closed forms, and the analytic statistics of
sim.sensor.coincidence against the event simulation (binomial / count confidence bounds).

(a) k = 1: P_d = 1 - exp(-N) at every sample period, the window irrelevant, FA rate = the
    registered rate; (b) k = 2, 3: P_d on a flat plate does not depend on the digitiser's sample
    period (the old "k counts in one bin" model moved it by a factor 3-11); (c) event simulation vs
    the exact k = 2 scan probability, Naus' approximation, a window longer than the echo, and
    the local-Naus P_d of pulses (a lower bound); (d) registered rate r / (1 + r tau_d);
    (e) every value identical whatever the chunking and memory blocks.
"""

import numpy as np
import pytest
from scipy import stats

from sim.sensor import coincidence as cn
from sim.sensor import photon_counting as pcm
from sim.sensor.detection import DetectorParams
from sim.sensor.receiver import FWHM_PER_SIGMA
from sim.sensor.waveform import simulate_returns

C = 299_792_458.0
SIG_T = 6e-9 / FWHM_PER_SIGMA  # rms of the 6 ns FWHM pulse [s]
CONF = 0.999  # two-sided confidence of every binomial / count bound below


def pc(**kw):
    return DetectorParams(detector="photon_counting", **{"dark_count_rate_hz": 0.0, **kw})


def plate(n_pe, det, *, n=4000, sample_period_ns=0.5, seed=1, background=0.0, **kw):
    """n shots of a flat plate at normal incidence, 10 km (one ray, random sub-sample phases)."""
    rr = 10_000.0 + np.random.default_rng(seed).uniform(0, 1.0, (n, 1))
    res = simulate_returns(ray_range_m=rr, ray_signal_pe=np.full((n, 1), float(n_pe)), background_pe_per_s=background,
                           detector=det, pulse_width_ns=6.0, sample_period_ns=sample_period_ns, min_range_m=9_000.0,
                           max_range_m=11_000.0, range_noise_m=0.0, range_bias_m=0.0, seed=seed, **kw)
    return res, rr[:, 0]


def on_echo(res):
    return res.detected_first & ~res.false_alarm_first


def binomial_ok(successes, n, p, conf=CONF):
    lo, hi = stats.binom.interval(conf, n, p)
    return lo <= successes <= hi


def flat(rate_hz, *, duration_s, n, k, window_s, dead_s=0.0, seed=0, dt=2e-9):
    """The event simulator on a stationary Poisson process of ``rate_hz`` over [0, duration_s]."""
    m = int(round(2 * duration_s / dt))
    return pcm.simulate_events(np.zeros((n, m + 1)), np.full(n, rate_hz * dt / 2), c_lo=np.zeros(n, np.int64),
                               c_hi=np.full(n, m, np.int64), k=np.full(n, k), window_half_steps=2 * window_s / dt,
                               dead_half_steps=2 * dead_s / dt, seed=seed, shot=np.arange(n),
                               beam=np.zeros(n, np.int64), n_bins=m // 2 + 1)


# ----------------------------------------------------------------------------------------- (a) k = 1

@pytest.mark.parametrize("sample_period_ns", [0.25, 0.5, 1.0])
def test_k1_fires_on_the_first_event_whatever_the_sample_period(sample_period_ns):
    det = pc(threshold_pe=1)
    for n_pe in (0.3, 1.0, 3.0):
        res, rr = plate(n_pe, det, sample_period_ns=sample_period_ns)
        assert binomial_ok(on_echo(res).sum(), res.p_detect.size, 1 - np.exp(-n_pe))
        np.testing.assert_allclose(res.p_detect, 1 - np.exp(-n_pe), rtol=1e-5)  # analytic: per event, not per bin
    # the window is irrelevant for k = 1: identical outputs
    a, _ = plate(1.0, pc(threshold_pe=1, coincidence_window_ns=0.5), n=300, sample_period_ns=sample_period_ns)
    b, _ = plate(1.0, pc(threshold_pe=1, coincidence_window_ns=50.0), n=300, sample_period_ns=sample_period_ns)
    for name in ("range_first_m", "range_last_m", "detected_first", "p_detect"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_k1_false_alarm_is_the_first_background_event():
    """k = 1: the first false alarm of a live channel is the first raw event, rate r whatever the dead time."""
    r = np.array([1e5, 1e7, 1e9])
    for td in (0.0, 10e-9):
        nu = cn.photon_counting_false_alarm_rate_hz(background_rate_hz=r, threshold_counts=1, coincidence_window_s=6e-9,
                                                    dead_time_s=td)
        np.testing.assert_allclose(nu, r, rtol=1e-12)
    _, out = flat(1e7, duration_s=1e-7, n=20_000, k=1, window_s=6e-9, dead_s=50e-9)
    assert binomial_ok(np.isfinite(out[:, 0]).sum(), 20_000, -np.expm1(-1e7 * 1e-7))
    # threshold from a false-alarm rate: k = 1 when the whole rate is below it
    assert cn.photon_counting_threshold_for_false_alarm_rate(false_alarm_rate_hz=1e6, background_rate_hz=9e5,
                                                             coincidence_window_s=6e-9) == 1


# ---------------------------------------------------------------------- (b) the digitiser is not the instrument

def _old_bin_model_p(n_pe, k, sample_period_ns):
    """The replaced model: k or more Poisson counts in one bin (bins = the sample period here)."""
    dt = sample_period_ns * 1e-9
    p = []
    for phase in np.linspace(0.0, 1.0, 40, endpoint=False):
        t = (np.arange(-60, 61) + phase) * dt
        lam = n_pe * dt * stats.norm.pdf(t, scale=SIG_T)
        p.append(1 - np.prod(stats.poisson.cdf(k - 1, lam)))
    return float(np.mean(p))


@pytest.mark.parametrize("k,n_pe", [(2, 2.5), (3, 4.0)])
def test_sample_period_does_not_change_the_detection_probability(k, n_pe):
    """P_d of a fixed echo (about E50) at 0.25 / 0.5 / 1 ns: equal within 0.03 (6000 shots each, sd
    0.0065) with the default dark count rate; the per-bin model it replaces changes by a factor > 2.5."""
    det = DetectorParams(detector="photon_counting", threshold_pe=k)
    sps = (0.25, 0.5, 1.0)
    runs = {sp: plate(n_pe, det, n=6000, sample_period_ns=sp)[0] for sp in sps}
    frac = [on_echo(runs[sp]).mean() for sp in sps]
    assert max(frac) - min(frac) < 0.03, frac
    analytic = [runs[sp].p_detect.mean() for sp in sps]
    assert max(analytic) - min(analytic) < 0.003, analytic  # the analytic P_d: trapezoid rule only
    old = [_old_bin_model_p(n_pe, k, sp) for sp in sps]
    assert max(old) / min(old) > 2.5, old


# ---------------------------------------------------------------- (c) event simulation vs the analytic forms

def test_k2_scan_probability_exact_closed_form():
    """Stationary Poisson, k = 2: P(no two events within w in [0, T]) =
    sum_n Poisson(n; rT) (1 - (n - 1) w / T)_+^n (spacings of n uniform points) - exact."""
    r, t, w, n = 1e7, 1e-6, 6e-9, 20_000
    _, out = flat(r, duration_s=t, n=n, k=2, window_s=w)
    j = np.arange(200)
    p_none = np.sum(stats.poisson.pmf(j, r * t) * np.clip(1 - (j - 1) * w / t, 0, None) ** j)
    assert 0.3 < 1 - p_none < 0.7
    assert binomial_ok(np.isfinite(out[:, 0]).sum(), n, 1 - p_none)
    # Naus' rate (the simulator's false-alarm law) agrees with the exact value to 1 %
    nu = cn.photon_counting_false_alarm_rate_hz(background_rate_hz=r, threshold_counts=2, coincidence_window_s=w)
    assert -np.expm1(-nu * t) == pytest.approx(1 - p_none, rel=0.01)


@pytest.mark.parametrize("k,r", [(3, 3.5e7), (4, 7e7)])
def test_background_coincidences_follow_naus(k, r):
    """Stationary background, k = 3, 4: fraction of gates with a coincidence vs Naus' Q2 (Q3/Q2)^(L-2)."""
    t, w, n = 1e-6, 6e-9, 20_000
    _, out = flat(r, duration_s=t, n=n, k=k, window_s=w, seed=k)
    nu = cn.photon_counting_false_alarm_rate_hz(background_rate_hz=r, threshold_counts=k, coincidence_window_s=w)
    h = cn.coincidence_hazard(threshold_counts=k, window_mean_counts=r * w)
    assert nu == pytest.approx(r * h)
    psi = r * w  # Naus (1982): P(no coincidence in L = T / w windows) ~ Q2 (Q3 / Q2)^(L - 2)
    g, pk = cn._poisson_sf(k, psi), cn._poisson_pmf(k, psi)
    q2 = (1 - g) ** 2 - (k - 1) * pk * cn._poisson_pmf(k - 2, psi) - (k - 1 - psi) * pk * cn._poisson_cdf(k - 3, psi)
    lr = cn._naus_log_ratio(k, np.array(psi))
    p = 1 - q2 * np.exp(float(lr) * (t / w - 2))
    assert 0.2 < p < 0.8
    assert binomial_ok(np.isfinite(out[:, 0]).sum(), n, p)


@pytest.mark.parametrize("k", [2, 3, 5])
def test_window_longer_than_the_echo_is_poisson_at_least_k(k):
    """tau = 100 ns >> the 6 ns echo (its window +/- 5 sigma = 25 ns): P = P(Poisson(N) >= k) exactly,
    simulated and analytic."""
    n_pe = {2: 1.7, 3: 2.7, 5: 4.7}[k]
    res, _ = plate(n_pe, pc(threshold_pe=k, coincidence_window_ns=100.0), n=6000)
    p = stats.poisson.sf(k - 1, n_pe)
    assert binomial_ok(on_echo(res).sum(), 6000, p)
    np.testing.assert_allclose(res.p_detect, p, rtol=1e-4)


@pytest.mark.parametrize("k,tau_ns,tol", [(2, 6.0, 0.04), (3, 6.0, 0.09), (2, 3.0, 0.03), (3, 3.0, 0.04)])
def test_analytic_pulse_detection_is_a_close_lower_bound(k, tau_ns, tol):
    """Gaussian echo, tau = FWHM and FWHM / 2: the local-Naus analytic P_d is below the simulated
    rate (99.9 % bound) and within ``tol`` of it (the stated accuracy, docstring of
    photon_counting_detection_probability)."""
    det = pc(threshold_pe=k, coincidence_window_ns=tau_ns)
    for n_pe in (2.0, 4.0, 8.0):
        res, _ = plate(n_pe, det, n=6000)
        lo, hi = stats.binom.interval(CONF, 6000, np.clip(res.p_detect.mean(), 1e-9, 1 - 1e-9))
        fired = on_echo(res).sum()
        assert fired >= lo, (n_pe, fired / 6000, res.p_detect.mean())
        assert fired / 6000 - res.p_detect.mean() <= tol, (n_pe, fired / 6000, res.p_detect.mean())


def test_first_and_last_returns_are_unbiased_for_the_default_window():
    """Blom's walk correction: mean first / last return within 5 cm (sigma 0.76 m) of the plate at 3 pe."""
    for k in (1, 2, 3):
        res, rr = plate(3.0, pc(threshold_pe=k), n=4000)
        ok = on_echo(res)
        for name in ("range_first_m", "range_last_m"):
            err = (getattr(res, name) - rr)[ok]
            assert abs(err.mean()) < 0.05 + 4 * err.std() / np.sqrt(err.size), (k, name, err.mean())


# -------------------------------------------------------------------------------------------- (d) dead time

@pytest.mark.parametrize("r", [1e7, 1e8, 1e9])
def test_dead_time_is_non_paralysable(r):
    """Registered rate r / (1 + r tau_d) (paralysable would be r exp(-r tau_d): 37 % lower at r tau_d = 1),
    within 4 sd of the renewal count (var T sigma^2 / mu^3, mu = tau_d + 1/r, sigma = 1/r) plus the
    start-up offset (< 1 event); no two registered events closer than tau_d."""
    td, t, n = 10e-9, 2e-6, 2000
    hist, out = flat(r, duration_s=t, n=n, k=1, window_s=6e-9, dead_s=td, dt=1e-9)
    mu = td + 1 / r
    mean = out[:, 2].mean()
    sd = np.sqrt((1 / r) ** 2 * t / mu**3 / n)
    assert abs(mean - t / mu) < 4 * sd + 1.0
    assert abs(mean - r * t * np.exp(-r * td)) > 10 * sd or r * td < 0.2
    np.testing.assert_array_equal(hist.sum(axis=1), out[:, 2])
    occupied = hist > 0
    assert hist.max() == 1
    for lag in range(1, int(td / 1e-9)):  # 1 ns bins, 10 ns dead time
        assert not np.any(occupied[:, lag:] & occupied[:, :-lag])


@pytest.mark.parametrize("r,td", [(1.5e7, 2e-9), (3e7, 4e-9)])
def test_dead_time_false_alarms_k2_exact_renewal(r, td):
    """k = 2 with tau_d: a coincidence iff a live waiting time E <= tau - tau_d; the defective renewal
    equation's decay rate (coincidence._k2_dead_time_rate) against the simulated gates."""
    t, w, n = 1e-6, 6e-9, 20_000
    _, out = flat(r, duration_s=t, n=n, k=2, window_s=w, dead_s=td)
    nu = cn.photon_counting_false_alarm_rate_hz(background_rate_hz=r, threshold_counts=2, coincidence_window_s=w,
                                                dead_time_s=td)
    # (r - nu) exp((r - nu) w') = r exp(nu td)
    assert (r - nu) * np.exp((r - nu) * (w - td)) == pytest.approx(r * np.exp(nu * td), rel=1e-9)
    p = -np.expm1(-nu * t)
    assert 0.3 < p < 0.95
    lo, hi = stats.binom.interval(CONF, n, p)
    assert lo - 0.005 * n <= np.isfinite(out[:, 0]).sum() <= hi + 0.005 * n  # + the start-up transient


def test_dead_time_false_alarms_k3_live_window_mapping():
    """k = 3, r tau_d = 0.05: Naus on the live window w' = tau - 2 tau_d with the live-time share
    1 / (1 + r tau_d), within 0.02 + binomial of the simulated gates; and never when w' <= 0."""
    r, t, w, td, n = 5e7, 1e-6, 8e-9, 1e-9, 20_000
    _, out = flat(r, duration_s=t, n=n, k=3, window_s=w, dead_s=td)
    nu = cn.photon_counting_false_alarm_rate_hz(background_rate_hz=r, threshold_counts=3, coincidence_window_s=w,
                                                dead_time_s=td)
    p = -np.expm1(-nu * t)
    assert 0.3 < p < 0.9
    lo, hi = stats.binom.interval(CONF, n, p)
    assert lo - 0.02 * n <= np.isfinite(out[:, 0]).sum() <= hi + 0.02 * n
    assert cn.photon_counting_false_alarm_rate_hz(background_rate_hz=1e9, threshold_counts=3, coincidence_window_s=5e-9,
                                                  dead_time_s=3e-9) == 0.0
    _, out = flat(1e9, duration_s=2e-7, n=200, k=3, window_s=5e-9, dead_s=3e-9)
    assert not np.isfinite(out[:, 0]).any()


@pytest.mark.parametrize("k,td", [(2, 0.5), (2, 2.0), (3, 1.0)])
def test_dead_time_on_an_echo(k, td):
    """k = 2, 3 with tau_d = 0.5-2 ns on a 6 ns echo: the lost events cost sensitivity; the analytic P_d
    stays a lower bound of the simulated one, within 0.11."""
    for n_pe in (2.0, 4.0, 8.0):
        res, _ = plate(n_pe, pc(threshold_pe=k, dead_time_ns=td), n=6000)
        free, _ = plate(n_pe, pc(threshold_pe=k), n=6000)
        fired = on_echo(res).sum()
        assert on_echo(free).sum() > fired
        lo, _ = stats.binom.interval(CONF, 6000, np.clip(res.p_detect.mean(), 1e-9, 1 - 1e-9))
        assert fired >= lo and fired / 6000 - res.p_detect.mean() <= 0.11, (n_pe, fired / 6000, res.p_detect.mean())


# ------------------------------------------------------------------------------------------- (e) determinism

@pytest.mark.parametrize("dead_time_ns", [0.0, 2.0])
def test_chunking_never_changes_a_row(dead_time_ns):
    rng = np.random.default_rng(0)
    n = 60
    rr = 12_000.0 + rng.normal(0, 2.0, (n, 37))
    rr[5] = np.nan
    rr[17, :10] = 40_000.0
    nn = rng.uniform(0.05, 1.0, (n, 37))
    nn[20] *= 1e5  # a strong echo (counts above the compiled Poisson limit, first-k / last-k cells)
    rr[20] = 12_000.0 + rng.normal(0, 0.1, 37)
    shot, beam = np.repeat(np.arange(n // 2), 2), np.tile([0, 1], n // 2)
    det = DetectorParams(detector="photon_counting", threshold_pe=3, dead_time_ns=dead_time_ns,
                         pulse_energy_jitter=0.05, speckle_modes=20.0)
    kw = dict(background_pe_per_s=1e7, detector=det, pulse_width_ns=6.0, sample_period_ns=0.5, min_range_m=11_000.0,
              max_range_m=13_000.0, range_noise_m=0.5, range_bias_m=0.0, seed=9, keep_waveforms=True)
    whole = simulate_returns(ray_range_m=rr, ray_signal_pe=nn, shot_id=shot, beam_id=beam, **kw)
    assert 0 < whole.false_alarm_first.sum() < whole.detected_first.sum()
    parts = [simulate_returns(ray_range_m=rr[s], ray_signal_pe=nn[s], shot_id=shot[s], beam_id=beam[s], **kw)
             for s in (slice(0, 7), slice(7, 31), slice(31, n))]
    names = ("range_first_m", "range_avg_m", "range_peak_m", "range_last_m", "range_first_wc_m", "echo_width_m",
             "snr", "p_detect", "detected_first", "false_alarm_first", "threshold_pe")
    for name in names:
        np.testing.assert_array_equal(getattr(whole, name), np.concatenate([getattr(p, name) for p in parts]))
    for i, (a, p) in enumerate(zip((0, 7, 31), parts)):
        w = p.waveforms
        np.testing.assert_array_equal(whole.waveforms[a:a + w.shape[0], :w.shape[1]], w)
    import sim.sensor.waveform as wf

    old, wf._BLOCK_ELEMENTS = wf._BLOCK_ELEMENTS, 2000
    try:
        blocked = simulate_returns(ray_range_m=rr, ray_signal_pe=nn, shot_id=shot, beam_id=beam, **kw)
    finally:
        wf._BLOCK_ELEMENTS = old
    for name in names:
        np.testing.assert_array_equal(getattr(whole, name), getattr(blocked, name))
    other = simulate_returns(ray_range_m=rr, ray_signal_pe=nn, shot_id=shot + 1000, beam_id=beam, **kw)
    assert not np.array_equal(other.range_avg_m, whole.range_avg_m, equal_nan=True)


def test_compiled_event_uniforms_are_the_seeding_ones():
    """The kernel's per-event and per-cell uniforms are sim.seeding.counter_uniform bit for bit: the
    large-mean cells drawn by scipy outside the kernel give the same counts as the kernel would."""
    from sim import seeding
    from sim.sensor import _wavekernels as kern

    key = np.uint64(seeding.stream_key(5, "detection.counts"))
    base = np.uint64((7 * seeding.HASH_K2 + 2 * seeding.HASH_K3) & seeding.MASK64)
    got = [kern._uniform(key, base, np.uint64(c)) for c in (0, 1, 12345)]
    np.testing.assert_array_equal(got, seeding.counter_uniform(5, "detection.counts", 7, 2, np.array([0, 1, 12345])))
    u = seeding.counter_uniform(5, "detection.counts", 7, 2, np.arange(200))
    for mu in (0.01, 3.0, 29.0):
        np.testing.assert_array_equal([kern._poisson_inverse(x, mu) for x in u], stats.poisson.ppf(u, mu))
    # the vectorised inverse used above the compiled limit is scipy's, for means 30 .. 1e7
    u = np.random.default_rng(0).uniform(size=20_000)
    mu = 10 ** np.random.default_rng(1).uniform(np.log10(30.0), 7, size=20_000)
    np.testing.assert_array_equal(pcm.poisson_ppf(u, mu), stats.poisson.ppf(u, mu))


# --------------------------------------------------------------------------------------- noise-free detector

def test_noise_free_threshold_is_k_expected_events_in_the_window():
    """waveform_noise = false: the first return fires iff the expected events in the best window reach k:
    N (2 Phi(tau / 2 sigma) - 1) >= k (k = 1: N >= 1), whatever the sample period."""
    frac = 2 * stats.norm.cdf(3.0 / (SIG_T * 1e9)) - 1  # tau = FWHM = 6 ns, centred window
    for k in (1, 2, 4):
        n_req = 1.0 if k == 1 else k / frac
        for sp in (0.25, 1.0):
            det = pc(threshold_pe=k, noise=False)
            below, _ = plate(0.999 * n_req, det, n=20, sample_period_ns=sp)
            above, _ = plate(1.001 * n_req, det, n=20, sample_period_ns=sp)
            assert not below.detected_first.any() and above.detected_first.all()
            np.testing.assert_array_equal(above.p_detect, 1.0)


def test_scene_keys_reach_the_detector():
    """[lidar] coincidence_window_ns (default the pulse FWHM) and dead_time_ns reach DetectorParams."""
    import tomllib
    from pathlib import Path

    from sim.scene import parse_scene
    from sim.setup import detector_params

    d = tomllib.loads((Path(__file__).resolve().parents[1] / "scenes" / "quickstart.toml").read_text())
    d["lidar"].update(detector="photon_counting", threshold_pe=2, dead_time_ns=1.5)
    det = detector_params(parse_scene(d))
    assert det.coincidence_window_ns is None
    assert det.coincidence_window_s(d["lidar"].get("pulse_width_ns", 6.0)) == pytest.approx(
        d["lidar"].get("pulse_width_ns", 6.0) * 1e-9)
    d["lidar"]["coincidence_window_ns"] = 4.0
    det = detector_params(parse_scene(d))
    assert det.coincidence_window_s(6.0) == pytest.approx(4e-9) and det.dead_time_ns == 1.5
    d["lidar"]["coincidence_window_ns"] = 0.0
    with pytest.raises(Exception, match="coincidence_window_ns"):
        parse_scene(d)
