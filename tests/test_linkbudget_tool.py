"""Tests of sim.sensor.sizing (+ sizing_tables): closed forms, the simulator's own waveform, flags and the CLI."""

import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from sim.sensor import beam, linkbudget as lb, sizing as tool, sizing_tables as tables, waveform
from sim.cli import main
from sim.scene import parse_scene
from sim.setup import detector_params

REPO = Path(__file__).resolve().parents[1]
QUICKSTART = REPO / "scenes" / "quickstart.toml"
C = 299792458.0


def scene_with(**lidar):
    d = tomllib.loads(QUICKSTART.read_text())
    surface = lidar.pop("surface", {})
    d["lidar"].update(lidar)
    d["surface"].update(surface)
    return parse_scene(d)


def lambert_scene(**lidar):
    # FOV 10 mrad: the Gaussian beam's energy outside it is exp(-800) (none)
    return scene_with(fov_mrad=10.0, surface={"photometry": "lambert"}, **lidar)


def required_pe_at_threshold(scene, *, receiver=True):
    """Echo photoelectrons that just reach the threshold without noise.

    APD (matched filter): the threshold is in pe-eq, the peak of an N-pe unspread echo is N, so
    N = V. Photon counting (no filter): k expected events in the best coincidence window, the
    one centred on the echo: N (2 Phi(tau / 2 sigma_f) - 1) = k (tau = FWHM: 0.761 N = k)."""
    lid = scene.lidar
    if receiver:
        return lid.threshold_pe
    sigma_f = lid.pulse_width_ns / (2 * np.sqrt(2 * np.log(2)))
    tau = lid.coincidence_window_ns or lid.pulse_width_ns
    return lid.threshold_pe / (2 * stats.norm.cdf(tau / (2 * sigma_f)) - 1)


def closed_form(scene, albedo, required_pe, n_beams=1):
    lid = scene.lidar
    return lb.lambert_max_range_m(pulse_energy_j=lid.pulse_energy_j / n_beams, optics_efficiency=lid.optics_efficiency,
                                  quantum_efficiency=lid.quantum_efficiency, albedo=albedo,
                                  receiver_area_m2=np.pi * lid.receiver_diameter_m**2 / 4,
                                  wavelength_m=lid.wavelength_nm * 1e-9, required_pe=required_pe)


@pytest.mark.parametrize("albedo", [0.05, 0.2, 0.5])
@pytest.mark.parametrize("p_detect", [0.5, 0.99])
def test_noise_free_lambert_normal_incidence_is_closed_form(albedo, p_detect):
    sc = lambert_scene(waveform_noise=False)
    r = tool.max_range_for(sc, albedo=albedo, incidence_rad=0.0, p_detect=p_detect)
    assert r == pytest.approx(closed_form(sc, albedo, required_pe_at_threshold(sc)), rel=1e-9)


def test_noisy_apd_at_half_probability_is_closed_form_and_higher_p_is_shorter():
    # P_d = 0.5 erfc(0) = 1/2 exactly at peak = threshold, whatever the noise (false alarms ~1e-6)
    sc = lambert_scene()
    r50 = tool.max_range_for(sc, albedo=0.3, incidence_rad=0.0, p_detect=0.5)
    assert r50 == pytest.approx(closed_form(sc, 0.3, required_pe_at_threshold(sc)), rel=1e-5)
    assert tool.max_range_for(sc, albedo=0.3, incidence_rad=0.0, p_detect=0.99) < 0.95 * r50


def test_photon_counting_noise_free_and_beams_share_the_energy():
    sc = lambert_scene(detector="photon_counting", threshold_pe=3.0, waveform_noise=False, dark_count_rate_hz=0.0)
    n_req = required_pe_at_threshold(sc, receiver=False)  # no receiver filter in photon counting
    assert tool.max_range_for(sc, albedo=0.2, incidence_rad=0.0) == pytest.approx(closed_form(sc, 0.2, n_req), rel=1e-9)
    sc5 = lambert_scene(waveform_noise=False, beams=[[0.5, 0], [0, 0.5], [-0.5, 0], [0, -0.5]])
    r5 = tool.max_range_for(sc5, albedo=0.2, incidence_rad=0.0)
    assert r5 == pytest.approx(closed_form(sc5, 0.2, required_pe_at_threshold(sc5), n_beams=5), rel=1e-9)


def plane_echo(scene, *, range_m, incidence_rad, albedo, n_rays=1024):
    """Rays of a sampled beam on a tilted Lambert plane (exact ray-plane ranges)."""
    lid = scene.lidar
    pat = beam.sample_beam(rays_per_beam=n_rays, divergence_rad=lid.divergence_mrad * 1e-3, profile="gaussian",
                           rng_or_seed=3)
    d = beam.ray_directions_sc(boresight_sc=[0, 0, 1], offsets_rad=pat.offsets_rad)
    m = np.array([np.sin(incidence_rad), 0.0, np.cos(incidence_rad)])
    cos_e = d @ m
    rr = range_m * np.cos(incidence_rad) / cos_e
    e = lb.received_energy_j(pulse_energy_j=lid.pulse_energy_j, weight=pat.weights, brdf_sr=albedo / np.pi,
                             cos_emission=cos_e, range_m=rr, receiver_area_m2=lb.receiver_area_m2(lid.receiver_diameter_m),
                             optics_efficiency=lid.optics_efficiency)
    n = lb.signal_photoelectrons(energy_j=e, quantum_efficiency=lid.quantum_efficiency, wavelength_m=1064e-9)
    return rr, n


@pytest.mark.parametrize("detector,threshold", [("apd", 20.0), ("photon_counting", 4.0)])
@pytest.mark.parametrize("inc_deg", [0.0, 30.0, 60.0])
def test_detection_model_matches_the_simulators_waveform(detector, threshold, inc_deg):
    """At the tool's R_max(P_d = 0.7) a 1024-ray beam on a tilted plane, run through
    sim.sensor.waveform.simulate_returns, has analytic p_detect 0.7 (peak sampling: +-0.005)."""
    sc = lambert_scene(detector=detector, threshold_pe=threshold)
    inc = np.radians(inc_deg)
    range_m = tool.max_range_for(sc, albedo=0.2, incidence_rad=inc, p_detect=0.7)
    rr, n = plane_echo(sc, range_m=range_m, incidence_rad=inc, albedo=0.2)
    res = waveform.simulate_returns(ray_range_m=rr[None], ray_signal_pe=n[None], background_pe_per_s=0.0,
                                    detector=detector_params(sc), pulse_width_ns=6.0, sample_period_ns=0.5,
                                    min_range_m=100.0, max_range_m=3e6, range_noise_m=0.5, range_bias_m=0.0, seed=0)
    # photon counting at 60 deg: the plane's echo (tens of ns) is not exactly Gaussian, and the coincidence
    # P_d depends on its shape within the window, not only on its peak
    assert res.p_detect[0] == pytest.approx(0.7, abs=0.02 if detector == "photon_counting" and inc_deg > 45 else 0.005)
    model = tool.receiver_model(sc)
    rms = tool.echo_rms_m(range_m=range_m, system_rms_m=model.system_rms_m, divergence_rad=0.5e-3, incidence_rad=inc)
    pd = tool.detection_probability(model, signal_pe=n.sum(), echo_rms_m=rms, pre_echo_gate_m=range_m - 100.0)
    assert pd == pytest.approx(0.7, abs=0.01)  # the sampled beam's signal = the flat-target link budget


def test_slope_spreading_and_darkening_shorten_the_range():
    tab = tables.max_range_table(scene_with(), albedos=(0.1, 0.3), incidences_deg=(0, 30, 60))
    r = tab.max_range_m
    assert r.shape == (2, 3) and np.all(np.diff(r, axis=1) < 0) and np.all(r[1] > r[0])
    # Lambert darkens by cos(i) on top of the spreading that lunar-Lambert (g = 0) shows alone
    lam = tables.max_range_table(lambert_scene(), albedos=(0.3,), incidences_deg=(30, 60)).max_range_m[0]
    ll = tables.max_range_table(scene_with(fov_mrad=10.0), albedos=(0.3,), incidences_deg=(30, 60)).max_range_m[0]
    assert np.all(lam < ll)


def test_footprint_crossover_is_pixel_over_divergence():
    fp = tables.footprint_table(scene_with(divergence_mrad=0.4), incidences_deg=(0.0, 60.0))
    px = np.array([5.0, 10.0, 20.0, 30.0, 60.0])
    np.testing.assert_allclose(fp.pixel_size_m, px)
    np.testing.assert_allclose(fp.crossover_range_m[0], px / 0.4e-3, rtol=1e-12)
    np.testing.assert_allclose(fp.crossover_range_m[1], px * 0.5 / 0.4e-3, rtol=1e-12)
    back = beam.footprint_diameter_m(range_m=fp.crossover_range_m[1], divergence_rad=0.4e-3, incidence_rad=np.radians(60))
    np.testing.assert_allclose(back, px, rtol=1e-12)
    # seed operating points: 3.75 km altitude, 30 deg pitch -> 4330 m slant, 0.4 mrad -> 1.732 m
    k = int(np.argmin(fp.operating_altitude_m))
    assert fp.operating_range_m[k] == pytest.approx(3750 / np.cos(np.radians(30)))
    assert fp.operating_footprint_normal_m[k] == pytest.approx(3750 / np.cos(np.radians(30)) * 0.4e-3)
    # 2 mrad: 17.3 km x 2 mrad / cos 30 = 40 m > 20 m pixel
    wide = tables.footprint_table(divergence_rad=2e-3)
    assert not wide.operating_met[wide.operating_pixel_m == 20.0].any()
    assert wide.operating_met[wide.operating_pixel_m == 60.0].all()


def flags(scene, **kw):
    return {r.parameter: r.met for r in tables.requirements_check(scene, **kw)}


def test_requirement_flags_flip():
    base = flags(scene_with(waveform_noise=False), design_incidence_deg=0.0)
    assert base == {"Maximum range": True, "Points per second": True, "Beam divergence": True, "Range noise": True}
    # the range-noise row is computed: 0.5 m extra alone meets the bound only without waveform jitter
    assert flags(scene_with(range_noise_m=0.5), design_incidence_deg=0.0)["Range noise"] is False
    assert flags(scene_with(range_noise_m=0.5, waveform_noise=False), design_incidence_deg=0.0)["Range noise"] is True
    assert flags(scene_with(divergence_mrad=0.6), design_incidence_deg=0.0)["Beam divergence"] is False
    f = flags(scene_with(range_noise_m=0.8, waveform_noise=False), design_incidence_deg=0.0)
    assert f["Range noise"] is False and f["Beam divergence"] is True
    assert flags(scene_with(prf_hz=28.0), design_incidence_deg=0.0)["Points per second"] is False
    lola = scene_with(prf_hz=28.0, beams=[[0.5, 0], [0, 0.5], [-0.5, 0], [0, -0.5]])
    assert flags(lola, design_incidence_deg=0.0)["Points per second"] is True  # 28 Hz x 5 spots = 140 /s
    # the range gate limits the maximum range, and a dark steep target is out of reach
    assert flags(scene_with(max_range_m=25000.0), design_incidence_deg=0.0)["Maximum range"] is False
    rows = tables.requirements_check(scene_with(), design_albedo=0.005, design_incidence_deg=60.0)
    assert rows[0].met is False and rows[0].value < 30000.0


def test_cli_writes_tables_and_nonblank_pngs(tmp_path, capsys):
    import matplotlib.image as mpimg

    assert main(["linkbudget", str(QUICKSTART), "--out", str(tmp_path), "--p-detect", "0.9"]) == 0
    out = capsys.readouterr().out
    assert "Maximum range" in out and "NOT MET" in out and "Seed Table 4-1" in out and str(tmp_path) in out
    for name in ("max_range_vs_incidence.png", "footprint_vs_range.png"):
        img = mpimg.imread(tmp_path / name)
        assert img.shape[0] > 200 and img.shape[1] > 300
        assert img[..., :3].std() > 0.05 and len(np.unique(img[..., :3].reshape(-1, 3), axis=0)) > 20
    assert (tmp_path / "linkbudget.txt").read_text().startswith("link budget of scene 'quickstart'")


def test_cli_bad_scene_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(QUICKSTART.read_text().replace("prf_hz = 100.0", "prf_hz = -5.0"))
    assert main(["linkbudget", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "lidar.prf_hz" in err and "-5.0" in err
    assert main(["linkbudget", str(tmp_path / "missing.toml")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["linkbudget", str(QUICKSTART), "--out", str(tmp_path / "o"), "--p-detect", "1.5"]) == 2
    assert "--p-detect" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_first_return_jitter_matches_the_simulated_spread():
    """The computed waveform jitter sigma_n / (V d / s^2) of the range-noise row equals the std of
    simulated first returns (single ray, no extra noise) within its 99 % chi-square interval + 5 %."""
    from scipy import stats

    sc = scene_with()
    model = tool.receiver_model(sc)
    n_pe, n = 300.0, 4000  # (the small-noise form is ~13 % low at 60 pe, where the edge is curved over the noise)
    jit = tool.first_return_jitter_m(model, signal_pe=n_pe, echo_rms_m=model.system_rms_m)
    res = waveform.simulate_returns(ray_range_m=np.full((n, 1), 10_000.0), ray_signal_pe=np.full((n, 1), n_pe),
                                    background_pe_per_s=0.0, detector=detector_params(sc), pulse_width_ns=6.0,
                                    sample_period_ns=0.5, min_range_m=9_000.0, max_range_m=11_000.0, range_noise_m=0.0,
                                    range_bias_m=0.0, seed=3)
    ok = res.detected_first & ~res.false_alarm_first
    r = res.range_first_m[ok] - res.walk_correction_m[ok]
    lo, hi = stats.chi2.ppf([0.005, 0.995], ok.sum() - 1)
    sd = np.std(r, ddof=1)
    assert ok.mean() > 0.99
    assert jit * np.sqrt(lo / ok.sum()) * 0.95 < sd < jit * np.sqrt(hi / ok.sum()) * 1.05


def test_background_sees_the_receive_path_only():
    """Issue 11.4: solar background scales with receive_efficiency (default optics_efficiency,
    i.e. transmit 1); the signal keeps optics_efficiency = transmit x receive."""
    from sim.scene import SceneError

    sun = dict(sun={"elevation_deg": 30.0, "azimuth_deg": 0.0})
    d = tomllib.loads(QUICKSTART.read_text())
    d.update(sun)
    base = parse_scene(d)
    d["lidar"]["receive_efficiency"] = 0.9
    rx = parse_scene(d)
    from sim.setup import resolve_setup

    b0, b1 = tool._background_pe_per_s(resolve_setup(base), 0.3), tool._background_pe_per_s(resolve_setup(rx), 0.3)
    assert b0 > 0 and b1 / b0 == pytest.approx(0.9 / 0.7, rel=1e-12)
    assert tool.max_range_for(rx, albedo=0.3, incidence_rad=0.0) <= tool.max_range_for(base, albedo=0.3, incidence_rad=0.0)
    d["lidar"]["receive_efficiency"] = 0.5
    with pytest.raises(SceneError, match="receive_efficiency"):
        parse_scene(d)
    d["lidar"].pop("receive_efficiency")
    d["lidar"]["amplifier_noise_pe"] = 3.0
    with pytest.raises(SceneError, match="amplifier_noise_a_per_rthz"):
        parse_scene(d)


def test_photon_counting_pd_of_a_very_wide_echo_on_the_bounded_grid(monkeypatch):
    """An echo 2000x wider than the coincidence window (the root search's far bracket end): the
    tool's grid is bounded (sigma / 4096 instead of tau / 8: 4x fewer nodes here, and millions
    fewer at the 1e9 m bracket end, where a k = 3 table used to take > 20 min and 6 GB) and
    its P_d equals the one on the unbounded tau / 8 grid to 1e-4."""
    sc = lambert_scene(detector="photon_counting", threshold_pe=3.0, dead_time_ns=1.0, coincidence_window_ns=4.0)
    model = tool.receiver_model(sc, background_pe_per_s=2e3)
    tau = model.coincidence_window_s
    sig_t = 2000.0 * tau
    assert sig_t / tool._MAX_STEPS_PER_SIGMA > 3.9 * tau / 8.0
    echo_rms = sig_t * C / 2.0
    seen = []
    for signal_pe in (300.0, 600.0, 1000.0):
        pd, _, _ = tool._photon_counting_pd(model, signal_pe=signal_pe, echo_rms_m=echo_rms)
        with monkeypatch.context() as m:
            m.setattr(tool, "_MAX_STEPS_PER_SIGMA", np.inf)
            fine, _, _ = tool._photon_counting_pd(model, signal_pe=signal_pe, echo_rms_m=echo_rms)
        assert pd == pytest.approx(fine, abs=1e-4)
        seen.append(fine)
    assert min(seen) < 0.5 < max(seen) < 1.0  # the comparison spans the transition
