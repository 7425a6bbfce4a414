"""Closed-form and hand-value tests of sim.sensor.linkbudget and sim.sensor.detection (physics.md sections 3-4)."""

import numpy as np
import pytest
from scipy import integrate, stats

from sim.sensor import coincidence, detection
from sim.sensor import linkbudget as lb

LAM_M = 1064e-9
# physics.md's LOLA-like example: "total efficiency 0.15" = optics x quantum efficiency.
E_T, D_M, R_M, ALBEDO = 2.7e-3, 0.14, 30_000.0, 0.3
OPTICS, QE = 0.375, 0.4


def rounds_to(value, quoted, sig_figs=2):
    """physics.md quotes ~2 significant figures: the value must round to the quoted one."""
    return float(f"{value:.{sig_figs}g}") == pytest.approx(quoted)


def test_photon_energy_and_area():
    assert lb.photon_energy_j(LAM_M) == pytest.approx(1.867e-19, rel=2e-4)
    assert lb.receiver_area_m2(D_M) == pytest.approx(0.0153938, rel=1e-5)
    with pytest.raises(ValueError, match="wavelength_m"):
        lb.photon_energy_j(-1.0)


def test_flat_lambert_plate_matches_closed_form():
    rng = np.random.default_rng(0)
    w = rng.random(37)
    w /= w.sum()
    a_r = lb.receiver_area_m2(D_M)
    e = lb.received_energy_j(pulse_energy_j=E_T, weight=w, brdf_sr=ALBEDO / np.pi,
                             cos_emission=1.0, range_m=R_M, receiver_area_m2=a_r,
                             optics_efficiency=0.7)
    closed = E_T * 0.7 * ALBEDO * a_r / (np.pi * R_M**2)
    assert e.shape == (37,)
    assert e.sum() == pytest.approx(closed, rel=1e-12)
    # tilted plate: cos(e) factor, T^2 factor, missed rays and back faces contribute nothing
    e2 = lb.received_energy_j(pulse_energy_j=E_T, weight=np.array([0.5, 0.25, 0.25]),
                              brdf_sr=ALBEDO / np.pi, cos_emission=np.array([0.5, 0.5, -0.2]),
                              range_m=np.array([R_M, np.nan, R_M]), receiver_area_m2=a_r,
                              optics_efficiency=0.7, atmospheric_transmission=0.9)
    np.testing.assert_allclose(e2, [0.5 * closed * 0.5 * 0.81, 0.0, 0.0], rtol=1e-12)
    with pytest.raises(ValueError, match="optics_efficiency"):
        lb.received_energy_j(pulse_energy_j=E_T, weight=1.0, brdf_sr=0.1, cos_emission=1.0,
                             range_m=R_M, receiver_area_m2=a_r, optics_efficiency=1.5)


def test_lola_example_photons_and_photoelectrons():
    a_r = lb.receiver_area_m2(D_M)
    e_aperture = lb.received_energy_j(pulse_energy_j=E_T, weight=1.0, brdf_sr=ALBEDO / np.pi,
                                      cos_emission=1.0, range_m=R_M, receiver_area_m2=a_r,
                                      optics_efficiency=1.0)
    photons = e_aperture / lb.photon_energy_j(LAM_M)
    assert rounds_to(photons, 2.4e4)  # 23 620: photons at the aperture, before efficiencies
    pe = lb.target_signal_pe(range_m=R_M, reflectance=ALBEDO, pulse_energy_j=E_T,
                             optics_efficiency=OPTICS, quantum_efficiency=QE,
                             receiver_area_m2=a_r, wavelength_m=LAM_M)
    assert pe == pytest.approx(photons * OPTICS * QE, rel=1e-12)
    assert rounds_to(pe, 3500)  # 3542
    pe_bennu = lb.target_signal_pe(range_m=R_M, reflectance=0.046, pulse_energy_j=E_T,
                                   optics_efficiency=OPTICS, quantum_efficiency=QE,
                                   receiver_area_m2=a_r, wavelength_m=LAM_M)
    assert rounds_to(pe_bennu, 540)  # 543
    n = lb.signal_photoelectrons(energy_j=e_aperture * OPTICS, quantum_efficiency=QE,
                                 wavelength_m=LAM_M)
    assert n == pytest.approx(pe, rel=1e-12)


def test_solar_spectrum():
    f = lb.solar_spectral_irradiance_w_m2_nm(1064.0)
    assert rounds_to(f, 0.64)  # physics.md: ~0.64 W m^-2 nm^-1 at 1064 nm, 1 AU
    bb = lb.solar_spectral_irradiance_w_m2_nm(1064.0, model="blackbody")
    assert bb == pytest.approx(0.631, abs=0.002)
    # the blackbody is scaled so that it integrates to the solar constant
    total, _ = integrate.quad(lambda nm: lb.solar_spectral_irradiance_w_m2_nm(
        nm, model="blackbody"), 100.0, 1e5, limit=400, points=[300, 500, 1000, 3000])
    assert total == pytest.approx(lb.SOLAR_CONSTANT_W_M2, rel=2e-3)
    nm = np.arange(1040.0, 1090.5, 0.5)
    table = lb.solar_spectral_irradiance_w_m2_nm(nm, model="gueymard2004")
    np.testing.assert_allclose(table, lb.solar_spectral_irradiance_w_m2_nm(nm, model="blackbody"),
                               rtol=0.07)
    assert lb.solar_spectral_irradiance_w_m2_nm(1064.0, 2.0) == pytest.approx(f / 4.0)
    assert lb.solar_spectral_irradiance_w_m2_nm(1550.0) == pytest.approx(
        lb.solar_spectral_irradiance_w_m2_nm(1550.0, model="blackbody"))
    with pytest.raises(ValueError, match="wavelength_nm"):
        lb.solar_spectral_irradiance_w_m2_nm(532.0, model="gueymard2004")
    with pytest.raises(ValueError, match="model"):
        lb.solar_spectral_irradiance_w_m2_nm(1064.0, model="astm")


def test_background_example():
    a_r = lb.receiver_area_m2(D_M)
    kw = dict(wavelength_nm=1064.0, filter_bandwidth_nm=1.0, receiver_area_m2=a_r,
              fov_rad=0.5e-3, optics_efficiency=OPTICS, quantum_efficiency=QE)
    rate = lb.background_rate_pe_per_s(radiance_factor=0.3, **kw)
    f_sun = lb.solar_spectral_irradiance_w_m2_nm(1064.0)
    closed = (0.3 * f_sun / np.pi * 1.0 * a_r * np.pi * (0.5e-3) ** 2 / 4 * OPTICS * QE
              / lb.photon_energy_j(LAM_M))
    assert rate == pytest.approx(closed, rel=1e-12)
    assert rounds_to(rate, 1.5e8)  # physics.md: ~1.5e8 pe/s with total efficiency 0.15
    assert round(rate * 20e-9) == 3  # ~3 pe per 20 ns
    shadow = lb.background_rate_pe_per_s(radiance_factor=np.array([0.0, np.nan, -1.0]), **kw)
    np.testing.assert_array_equal(shadow, 0.0)


def test_apd_noise_hand_values():
    assert detection.apd_excess_noise_factor(gain=1.0, k_eff=0.3) == pytest.approx(1.0)
    assert detection.apd_excess_noise_factor(gain=100.0, k_eff=0.02) == pytest.approx(3.9502)
    assert detection.apd_excess_noise_factor(gain=1e9, k_eff=0.0) == pytest.approx(2.0)
    assert detection.apd_excess_noise_factor(gain=50.0, k_eff=1.0) == pytest.approx(50.0)
    s = detection.apd_noise_sigma_pe(signal_pe_per_sample=100.0, background_pe_per_sample=1.0,
                              dark_pe_per_sample=0.0, gain=100.0, k_eff=0.02,
                              amplifier_noise_pe=3.0)
    assert s == pytest.approx(np.sqrt(3.9502 * 101 + 9))
    with pytest.raises(ValueError, match="gain"):
        detection.apd_excess_noise_factor(gain=0.5, k_eff=0.02)


def test_apd_detection_probability_hand_values():
    p = detection.apd_detection_probability(signal_pe=np.array([20.0, 25.0, 10.0, 30.0]),
                                     threshold_pe=20.0, noise_sigma_pe=5.0)
    np.testing.assert_allclose(p, [0.5, 0.8413447460685429, 0.022750131948179195,
                                   0.9772498680518208], rtol=1e-12)
    step = detection.apd_detection_probability(signal_pe=np.array([19.0, 20.0, 21.0]),
                                        threshold_pe=20.0, noise_sigma_pe=0.0)
    np.testing.assert_array_equal(step, [0.0, 0.5, 1.0])


def test_rice_rate_and_inverse():
    nu = detection.rice_false_alarm_rate_hz(threshold_pe=12.0, noise_sigma_pe=3.0, bandwidth_hz=1e8)
    assert nu == pytest.approx(1e8 / np.sqrt(3) * np.exp(-8.0), rel=1e-12)  # 19 368 Hz
    assert nu == pytest.approx(19368.0, rel=1e-4)
    v = detection.threshold_for_false_alarm_rate(false_alarm_rate_hz=nu, noise_sigma_pe=3.0,
                                          bandwidth_hz=1e8)
    assert v == pytest.approx(12.0, rel=1e-12)
    assert detection.threshold_for_false_alarm_rate(false_alarm_rate_hz=1e9, noise_sigma_pe=3.0,
                                             bandwidth_hz=1e8) == 0.0


def test_sampled_upcrossing_limits():
    u, dt = np.array([1.0, 2.0, 3.0]), 1e-9
    white = detection.sampled_upcrossing_rate_hz(threshold_pe=u, noise_sigma_pe=1.0, sample_period_s=dt,
                                          lag1_correlation=0.0)
    phi = stats.norm.cdf(u)
    np.testing.assert_allclose(white * dt, phi * (1 - phi), rtol=1e-12)
    # densely sampled Gaussian-autocorrelation noise (rms width sqrt2 sigma_h) -> Rice
    sigma_h = 5e-9
    dt = sigma_h / 200
    rho = np.exp(-dt**2 / (4 * sigma_h**2))
    dense = detection.sampled_upcrossing_rate_hz(threshold_pe=u, noise_sigma_pe=1.0, sample_period_s=dt,
                                          lag1_correlation=rho)
    b_rice = np.sqrt(3) / (2 * np.pi * np.sqrt(2) * sigma_h)
    rice = detection.rice_false_alarm_rate_hz(threshold_pe=u, noise_sigma_pe=1.0, bandwidth_hz=b_rice)
    np.testing.assert_allclose(dense, rice, rtol=2e-3)
    # bivariate-normal Monte Carlo at rho = 0.7
    rng = np.random.default_rng(5)
    z = rng.multivariate_normal([0, 0], [[1, 0.7], [0.7, 1]], size=400_000)
    hits = np.sum((z[:, 0] < 2.0) & (z[:, 1] >= 2.0))
    p = detection.sampled_upcrossing_rate_hz(threshold_pe=2.0, noise_sigma_pe=1.0, sample_period_s=1.0,
                                      lag1_correlation=0.7)
    lo, hi = stats.binom.interval(0.99, z.shape[0], p)
    assert lo <= hits <= hi


def test_photon_counting_against_scipy_poisson():
    ns = np.array([0.0, 0.3, 2.0, 7.5, 40.0])[:, None, None]
    nb = np.array([0.0, 0.05, 1.0])[None, :, None]
    k = np.array([1, 2, 3, 5, 10])[None, None, :]
    p = coincidence.photon_counting_window_probability(signal_pe=ns, background_pe=nb, threshold_counts=k)
    ref = 1.0 - stats.poisson.cdf(k - 1, ns + nb)
    np.testing.assert_allclose(p, ref, rtol=1e-10, atol=1e-15)
    with pytest.raises(ValueError, match="threshold_counts"):
        coincidence.photon_counting_window_probability(signal_pe=1.0, background_pe=0.0, threshold_counts=1.5)
    # per-second background coincidence rate: k = 1 every event; small psi: r P(k - 1 events in the window)
    r = np.array([1e4, 1e6])
    np.testing.assert_allclose(coincidence.photon_counting_false_alarm_rate_hz(
        background_rate_hz=r, threshold_counts=1, coincidence_window_s=5e-9), r)
    nu = coincidence.photon_counting_false_alarm_rate_hz(background_rate_hz=r, threshold_counts=3,
                                                         coincidence_window_s=5e-9)
    np.testing.assert_allclose(nu, r * stats.poisson.pmf(2, r * 5e-9), rtol=3e-2)
    pfa = coincidence.photon_counting_false_alarm_probability(background_rate_hz=r, threshold_counts=3,
                                                              coincidence_window_s=5e-9, duration_s=1e-4)
    np.testing.assert_allclose(pfa, -np.expm1(-nu * 1e-4), rtol=1e-12)
    b = np.array([1e6, 1e8])
    kk = coincidence.photon_counting_threshold_for_false_alarm_rate(false_alarm_rate_hz=1e3, background_rate_hz=b,
                                                                    coincidence_window_s=5e-9)
    for bi, ki in zip(b, kk):
        rate = [coincidence.photon_counting_false_alarm_rate_hz(background_rate_hz=bi, threshold_counts=j,
                                                                coincidence_window_s=5e-9) for j in (ki, ki - 1)]
        assert rate[0] <= 1e3 < rate[1]


LINK = dict(pulse_energy_j=E_T, optics_efficiency=OPTICS, quantum_efficiency=QE,
            receiver_area_m2=lb.receiver_area_m2(D_M), wavelength_m=LAM_M)


def test_lambert_max_range_closed_form():
    n_30km = float(lb.target_signal_pe(range_m=R_M, reflectance=ALBEDO, **LINK))
    r = lb.lambert_max_range_m(albedo=ALBEDO, required_pe=n_30km, **LINK)
    assert r == pytest.approx(R_M, rel=1e-12)
    r_bennu = lb.lambert_max_range_m(albedo=0.046, required_pe=n_30km, **LINK)
    assert r_bennu == pytest.approx(R_M * np.sqrt(0.046 / 0.3), rel=1e-12)


def _apd_pd(n_total, threshold=20.0, peak_fraction=0.055):
    a = n_total * peak_fraction
    sig = detection.apd_noise_sigma_pe(signal_pe_per_sample=a, background_pe_per_sample=0.004,
                                dark_pe_per_sample=0.0, gain=100.0, k_eff=0.02,
                                amplifier_noise_pe=3.0)
    return detection.apd_detection_probability(signal_pe=a, threshold_pe=threshold, noise_sigma_pe=sig)


@pytest.mark.parametrize("model", ["apd", "photon_counting"])
@pytest.mark.parametrize("reflectance", [0.3, 0.3 * np.cos(np.radians(40.0)), 0.046])
def test_max_range_solver_crosses_target(model, reflectance):
    if model == "apd":
        pd = _apd_pd
    else:
        def pd(n):
            return coincidence.photon_counting_window_probability(signal_pe=0.1 * n, background_pe=0.07,
                                                                  threshold_counts=3)
    r = lb.max_range_m(reflectance=reflectance, detection_probability=pd, p_detect_target=0.9,
                       **LINK)

    def pd_at(rng_m):
        return pd(float(lb.target_signal_pe(range_m=rng_m, reflectance=reflectance, **LINK)))

    assert pd_at(r) == pytest.approx(0.9, abs=1e-6)
    assert pd_at(0.99 * r) > 0.9 > pd_at(1.01 * r)


def test_max_range_solver_noise_free_limit():
    n_req = 500.0

    def pd(n):  # threshold at n_req, vanishing noise
        return detection.apd_detection_probability(signal_pe=n, threshold_pe=n_req,
                                            noise_sigma_pe=1e-9 * n_req)
    r = lb.max_range_m(reflectance=ALBEDO, detection_probability=pd, p_detect_target=0.9, **LINK)
    closed = lb.lambert_max_range_m(albedo=ALBEDO, required_pe=n_req, **LINK)
    assert r == pytest.approx(closed, rel=1e-6)
    with pytest.raises(ValueError, match="p_detect_target"):
        lb.max_range_m(reflectance=ALBEDO, detection_probability=pd, p_detect_target=0.9,
                       range_bracket_m=(1e6, 1e7), **LINK)


def test_detector_params():
    assert detection.DetectorParams().threshold_pe == 20.0
    d = detection.DetectorParams(false_alarm_rate_hz=100.0)
    assert d.threshold_pe is None
    with pytest.raises(ValueError, match="both set"):
        detection.DetectorParams(threshold_pe=10.0, false_alarm_rate_hz=100.0)
    with pytest.raises(ValueError, match="detector"):
        detection.DetectorParams(detector="pmt")
    with pytest.raises(ValueError, match="threshold_pe"):
        detection.DetectorParams(detector="photon_counting", threshold_pe=2.5)
    with pytest.raises(ValueError, match="apd_k_eff"):
        detection.DetectorParams(apd_k_eff=2.0)
    assert detection.DetectorParams().excess_noise_factor == pytest.approx(3.9502)
    assert detection.DetectorParams(detector="photon_counting", threshold_pe=1).excess_noise_factor == 1
    # default receiver matched to the pulse; explicit bandwidth is the -3 dB point
    assert detection.DetectorParams().receiver_rms_s(6.0) == pytest.approx(6e-9 / 2.3548200450309493)
    sig_h = detection.DetectorParams(bandwidth_hz=80e6).receiver_rms_s(6.0)
    assert np.exp(-(2 * np.pi * sig_h * 80e6) ** 2) == pytest.approx(0.5)
