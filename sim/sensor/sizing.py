"""Sensor sizing physics: the analytic first-return detection model of a flat target and its maximum range.

The physics behind ``sim linkbudget SCENE`` (its tables, Table 4-1 check, report and plots are
built in :mod:`sim.sensor.sizing_tables`): for a scene's ``[lidar]`` and ``[surface]``
photometric model, :class:`ReceiverModel` / :func:`receiver_model` reduce the receiver to what
the analytic ``p_detect`` needs, :func:`detection_probability` gives the first-return P_d of one
echo, :func:`max_range_for` the range at which it falls to ``p_detect`` (solved with
:func:`sim.sensor.linkbudget.max_range_m`), :func:`first_return_jitter_m` the leading-edge
timing jitter and :func:`crossover_range_m` the range at which the footprint equals a DEM pixel.

Detection model (built like :func:`sim.sensor.waveform.simulate_returns` computes its analytic
``p_detect``): a flat target at incidence ``i`` returns ``N_s(R)`` photoelectrons
(:func:`sim.sensor.linkbudget.target_signal_pe` with the reflectance factor ``pi f_r cos(e)`` of the
scene's photometric model at ``i = e``, ``g = 0``, the per-beam energy ``E_t / n_beams``
and the Gaussian-beam energy fraction inside the receiver FOV). The echo is a Gaussian of
rms ``sigma_p^2 = sigma_sys^2 + (R tan(theta_T) tan(i))^2`` in range units
(:func:`sim.sensor.waveform.plane_rms_spread_m`), so its peak is ``N_s dr / (sqrt(2 pi) sigma_p)``
pe-eq on the filtered analogue signal (:mod:`sim.sensor.receiver`; continuous peak; the
simulator's sampled peak is lower by at most ``1 - exp(-dr^2 / (8 sigma_sys^2))``, 0.24 % for
the default 6 ns / 0.5 ns). ``P_d`` is the APD Gaussian or photon-counting Poisson probability
at that peak (scene threshold, shot noise with excess noise of signal, background and dark
current, amplifier noise density over the filter's noise bandwidth), times the probability of
no noise false alarm (analogue Rice rate) in the gate before the echo. Photon counting: the
coincidence model of :func:`sim.sensor.coincidence.photon_counting_detection_probability` on the
Gaussian echo profile plus background over the simulator's window, and Naus' background
coincidence rate before it. With ``lidar.waveform_noise = false`` the
detector is exact: ``P_d`` is the step at ``peak = threshold``.

Solar background (scene with ``[sun]``): level ground seen at nadir, solar incidence
``90 deg - sun.elevation_deg``, I/F of the scene's photometric model at each albedo.

References
----------
Gardner, C. S. (1992). Ranging performance of satellite laser altimeters. IEEE TGRS 30(5),
1061-1072. doi:10.1109/36.175341
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from sim.sensor import beam as beam_mod
from sim.sensor import coincidence, detection, photometry, photon_counting, waveform
from sim.sensor import linkbudget as lb
from sim.sensor.receiver import WINDOW_HALF_SIGMAS, receiver_chain
from sim.setup import RunSetup, resolve_setup

__all__ = [
    "ReceiverModel",
    "receiver_model",
    "fov_energy_fraction",
    "echo_rms_m",
    "detection_probability",
    "first_return_jitter_m",
    "max_range_for",
    "crossover_range_m",
]

_C = lb.SPEED_OF_LIGHT_MPS


# ----------------------------------------------------------------------------- detection model


@dataclass(frozen=True)
class ReceiverModel:
    """The receiver of a scene reduced to what the analytic ``p_detect`` needs.

    Attributes
    ----------
    detector : str
        ``"apd"`` or ``"photon_counting"``.
    threshold_pe : float
        APD: above the baseline on the filtered analogue signal [pe-eq]; photon counting: k registered
        photo-events within the coincidence window.
    sample_range_m : float
        Internal grid step c dt / 2 [m].
    system_rms_m : float
        rms of transmitted pulse (x) receiver impulse response, range units [m].
    chain : sim.sensor.receiver.ReceiverChain
        The analogue chain (amplitude per pe, noise variances).
    baseline_rate_pe_per_s : float
        Background + dark primary rate [pe/s].
    baseline_pe : float
        Photon counting: registered background + dark events per coincidence window [counts]; APD: 0.
    dead_time_s : float
        Photon-counting non-paralysable dead time [s] (0 for the APD).
    coincidence_window_s : float
        Photon-counting coincidence window [s] (0 for the APD).
    false_alarm_rate_hz : float
        Noise up-crossing rate before the echo [1/s] (0 when noise is off).
    noise : bool
        False: exact detector (step P_d, no false alarms).
    """

    detector: str
    threshold_pe: float
    sample_range_m: float
    system_rms_m: float
    chain: object
    baseline_rate_pe_per_s: float
    baseline_pe: float
    dead_time_s: float
    coincidence_window_s: float
    false_alarm_rate_hz: float
    noise: bool


def _setup(setup_or_scene) -> RunSetup:
    """The :class:`sim.setup.RunSetup` (a scene is resolved first)."""
    return setup_or_scene if isinstance(setup_or_scene, RunSetup) else resolve_setup(setup_or_scene)


def receiver_model(setup, *, background_pe_per_s: float = 0.0) -> ReceiverModel:
    """:class:`ReceiverModel` of the sensor (threshold, chain and rates as the simulator).

    Parameters
    ----------
    setup : sim.setup.RunSetup or sim.scene.Scene
    background_pe_per_s : float
        Solar background rate [pe/s] (dark current comes from the scene).

    Returns
    -------
    ReceiverModel

    References
    ----------
    Gardner (1992), doi:10.1109/36.175341; Rice (1944), doi:10.1002/j.1538-7305.1944.tb00874.x
    """

    if not background_pe_per_s >= 0:
        raise ValueError(f"background_pe_per_s={background_pe_per_s!r}; allowed >= 0")
    sensor = _setup(setup).sensor
    det = sensor.detector
    pc = det.detector == "photon_counting"
    chain = receiver_chain(det, pulse_width_ns=sensor.pulse_width_ns, sample_period_ns=sensor.sample_period_ns)
    b_rate = background_pe_per_s + det.dark_rate_pe_per_s
    if pc:
        tau_c, tau_d = det.coincidence_window_s(sensor.pulse_width_ns), det.dead_time_ns * 1e-9
        b_eff = b_rate / (1.0 + b_rate * tau_d) * tau_c
        thr = float(photon_counting.thresholds(det, background_rate_hz=np.array([b_rate]),
                                               pulse_width_ns=sensor.pulse_width_ns)[0])
        rate = float(coincidence.photon_counting_false_alarm_rate_hz(
            background_rate_hz=b_rate, threshold_counts=thr, coincidence_window_s=tau_c, dead_time_s=tau_d))
    else:
        tau_c = tau_d = b_eff = 0.0
        sigma_bg = float(chain.background_sigma_pe(b_rate))
        if det.threshold_pe is not None:
            thr = float(det.threshold_pe)
        else:
            thr = float(detection.threshold_for_false_alarm_rate(false_alarm_rate_hz=det.false_alarm_rate_hz,
                                                                 noise_sigma_pe=sigma_bg,
                                                                 bandwidth_hz=np.sqrt(3.0) * chain.rice_rate0_hz))
        rate = float(chain.rice_rate0_hz * np.exp(-0.5 * (thr / sigma_bg) ** 2)) if sigma_bg > 0 else 0.0
    if not det.noise:
        rate = 0.0
    return ReceiverModel(detector=det.detector, threshold_pe=thr, sample_range_m=chain.sample_range_m,
                         system_rms_m=chain.sigma_sys_m, chain=chain, baseline_rate_pe_per_s=float(b_rate),
                         baseline_pe=float(b_eff), dead_time_s=float(tau_d), coincidence_window_s=float(tau_c),
                         false_alarm_rate_hz=rate, noise=det.noise)


def _peak_and_sigma(model: ReceiverModel, *, signal_pe: float, echo_rms_m: float):
    """Expected filtered peak [pe-eq] of a Gaussian echo and the APD noise rms there [pe-eq]."""
    ch = model.chain
    s_pk = float(signal_pe) * ch.amplitude_per_pe() * ch.sigma_sys_m / echo_rms_m
    spread2 = max(echo_rms_m**2 - ch.sigma_sys_m**2, 0.0)
    shot_rms = np.sqrt(ch.sigma_shot_m**2 + spread2)
    shot = float(signal_pe) * ch.shot_amplitude_per_pe() * ch.sigma_shot_m / shot_rms
    sigma = float(np.sqrt(shot + ch.noise_var_pe2(signal_shot_rate=0.0,
                                                  baseline_rate_pe_per_s=model.baseline_rate_pe_per_s)))
    return s_pk, sigma


def first_return_jitter_m(model: ReceiverModel, *, signal_pe: float, echo_rms_m: float) -> float:
    """rms timing jitter of the leading-edge crossing from the receiver noise, in range [m].

    sigma_R = sigma_n / |dy/dR| at the crossing of a Gaussian echo of peak A and rms s:
    the crossing lies d = s sqrt(2 ln(A / V)) before the peak, where the slope is V d / s^2
    (Gardner 1992's threshold-detector jitter in its small-noise form). NaN if A <= V.

    Parameters
    ----------
    model : ReceiverModel
        APD receiver.
    signal_pe, echo_rms_m : float
        Echo photoelectrons [pe] and rms width [m].

    Returns
    -------
    float
        [m].

    References
    ----------
    Gardner (1992), doi:10.1109/36.175341
    """
    s_pk, _ = _peak_and_sigma(model, signal_pe=signal_pe, echo_rms_m=echo_rms_m)
    v = model.threshold_pe
    if not s_pk > v:
        return float("nan")
    d = echo_rms_m * np.sqrt(2.0 * np.log(s_pk / v))
    ch = model.chain
    spread2 = max(echo_rms_m**2 - ch.sigma_sys_m**2, 0.0)
    shot_rms = np.sqrt(ch.sigma_shot_m**2 + spread2)
    shot = (float(signal_pe) * ch.shot_amplitude_per_pe() * ch.sigma_shot_m / shot_rms
            * np.exp(-0.5 * (d / shot_rms) ** 2))
    sigma = np.sqrt(shot + ch.noise_var_pe2(signal_shot_rate=0.0, baseline_rate_pe_per_s=model.baseline_rate_pe_per_s))
    return float(sigma / (v * d / echo_rms_m**2))


def fov_energy_fraction(*, divergence_rad: float, fov_rad: float, profile: str = "gaussian") -> float:
    """Fraction of a beam's energy inside a receiver FOV centred on it.

    Gaussian (1/e^2 full angle ``d``): ``1 - exp(-2 (fov / d)^2)``; top-hat: ``min(1, (fov/d)^2)``.

    Parameters
    ----------
    divergence_rad, fov_rad : float
        Beam and receiver full angles [rad].
    profile : str
        ``"gaussian"`` | ``"tophat"``.

    Returns
    -------
    float
        [-] in [0, 1].

    References
    ----------
    Siegman, A. E. (1986). Lasers, University Science Books, ch. 17 (Gaussian beam power in
    an aperture).
    """
    if profile not in beam_mod.PROFILES:
        raise ValueError(f"profile={profile!r}; allowed {beam_mod.PROFILES}")
    if not (divergence_rad >= 0 and fov_rad >= 0):
        raise ValueError(f"divergence_rad={divergence_rad!r}, fov_rad={fov_rad!r}; allowed >= 0")
    if divergence_rad == 0:
        return 1.0 if fov_rad > 0 else 0.0
    x = fov_rad / divergence_rad
    return float(-np.expm1(-2.0 * x * x)) if profile == "gaussian" else float(min(1.0, x * x))


def echo_rms_m(*, range_m, system_rms_m: float, divergence_rad: float, incidence_rad, profile: str = "gaussian"):
    """rms width of a flat target's echo in range units, sqrt(sigma_sys^2 + (R tan(theta_T) tan i)^2).

    Parameters
    ----------
    range_m, incidence_rad : (...) float
        Range [m] and incidence [rad].
    system_rms_m : float
        Pulse (x) receiver rms [m].
    divergence_rad : float
        Full beam divergence [rad]; theta_T = sqrt(E[theta^2] / 2) per axis (d / 4 Gaussian).
    profile : str
        Beam profile.

    Returns
    -------
    (...) float64
        [m].

    References
    ----------
    Gardner (1992), doi:10.1109/36.175341
    """
    theta_t = np.sqrt(beam_mod.analytic_mean_theta2_rad2(divergence_rad=divergence_rad, profile=profile) / 2.0)
    spread = waveform.plane_rms_spread_m(range_m=range_m, rms_half_angle_rad=theta_t, incidence_rad=incidence_rad)
    return np.hypot(system_rms_m, spread)


def detection_probability(model: ReceiverModel, *, signal_pe: float, echo_rms_m: float,
                          pre_echo_gate_m: float) -> float:
    """First-return P_d of one echo: P_d of the echo x P(no false alarm before it).

    APD: the Gaussian P_d at the echo's expected peak and Rice's false-alarm rate. Photon
    counting: the coincidence model on the echo's profile (:func:`_photon_counting_pd`) and
    Naus' rate of background coincidences.

    Parameters
    ----------
    model : ReceiverModel
    signal_pe : float
        Expected photoelectrons of the echo [pe].
    echo_rms_m : float
        Echo rms width [m].
    pre_echo_gate_m : float
        Length of the range gate searched before the echo [m].

    Returns
    -------
    float
        P_d in [0, 1].

    References
    ----------
    Gardner (1992), doi:10.1109/36.175341; Degnan (2002), doi:10.1016/S0264-3707(02)00045-5
    """
    thr = model.threshold_pe
    if model.detector == "photon_counting":
        pd, s_pk, v_eff = _photon_counting_pd(model, signal_pe=float(signal_pe), echo_rms_m=float(echo_rms_m))
        if not model.noise:
            return pd
    else:
        s_pk, sigma = _peak_and_sigma(model, signal_pe=signal_pe, echo_rms_m=echo_rms_m)
        if not model.noise:
            return 1.0 if s_pk >= thr else 0.0
        pd = float(detection.apd_detection_probability(signal_pe=s_pk, threshold_pe=thr, noise_sigma_pe=sigma))
        v_eff = thr
    # the simulator's echo region starts where the expected signal reaches 1e-3 of the threshold
    eps = 1e-3 * (v_eff if v_eff > 0 else thr)
    lead = echo_rms_m * np.sqrt(2.0 * np.log(s_pk / eps)) if s_pk > eps else 0.0
    if model.detector == "photon_counting":
        lead = max(lead, photon_counting_window_half_sigmas() * echo_rms_m)
    gate = max(float(pre_echo_gate_m) - lead, 0.0)
    return pd * float(np.exp(-model.false_alarm_rate_hz * 2.0 * gate / _C))


#: Finest grid of :func:`_photon_counting_pd` in steps per echo rms (bounds its cost for very wide echoes).
_MAX_STEPS_PER_SIGMA = 4096.0


def photon_counting_window_half_sigmas() -> float:
    """The simulator's minimum window half-width about the echo [rms]."""
    return float(WINDOW_HALF_SIGMAS)


def _photon_counting_pd(model: ReceiverModel, *, signal_pe: float, echo_rms_m: float):
    """Photon-counting P_d of a Gaussian echo with the coincidence model, on the simulator's window.

    Profile lambda(t) = N phi(t; sigma_p) + r_b over the window the simulator uses (+/- h sigma_p,
    h = max(5, sqrt(2 ln(A / eps)))), :func:`sim.sensor.coincidence.photon_counting_detection_probability`
    on a grid of sigma_p / 16 (and <= tau / 8, but at least sigma_p / ``_MAX_STEPS_PER_SIGMA``: an
    echo wider than 512 tau, such as the root search's far bracket end, has its window content
    interpolated within a grid step, a relative error of psi below sigma_p / (8 x 4096^2 tau),
    instead of millions of nodes). Noise-free: 1 if the expected registered signal in
    the best window (k = 1: in all) reaches k. Returns (P_d, peak [counts per bin], region level).
    """
    ch = model.chain
    k = model.threshold_pe
    amp = ch.amplitude_per_pe()
    s_pk = signal_pe * amp * ch.sigma_sys_m / echo_rms_m
    v_eff = k * amp
    eps = photon_counting.ECHO_FRACTION * v_eff
    h = max(photon_counting_window_half_sigmas(), np.sqrt(2.0 * np.log(s_pk / eps)) if s_pk > eps else 0.0)
    sig_t = 2.0 * echo_rms_m / _C
    tau = model.coincidence_window_s
    dt = min(sig_t / 16.0, max(tau / 8.0, sig_t / _MAX_STEPS_PER_SIGMA))
    t = np.arange(-h * sig_t, h * sig_t + 0.5 * dt, dt)
    lam_s = signal_pe * np.exp(-0.5 * (t / sig_t) ** 2) / (np.sqrt(2.0 * np.pi) * sig_t)
    lam = lam_s + model.baseline_rate_pe_per_s
    td = model.dead_time_s
    if not model.noise:
        if td == 0.0:  # closed form: the centred window holds N (2 Phi(tau / 2 sigma_p) - 1)
            best = signal_pe if k == 1 else signal_pe * (2.0 * float(ndtr(0.5 * tau / sig_t)) - 1.0)
        else:
            r_b = model.baseline_rate_pe_per_s
            reg = (lam / (1.0 + lam * td) - r_b / (1.0 + r_b * td)) * dt
            best = float(np.max(coincidence.window_counts(reg, window_steps=t.size + 1.0 if k == 1 else tau / dt)))
        return (1.0 if best >= k else 0.0), s_pk, v_eff
    pd = float(coincidence.photon_counting_detection_probability(
        signal_rate_hz=lam_s, background_rate_hz=model.baseline_rate_pe_per_s, time_step_s=dt, threshold_counts=k,
        coincidence_window_s=tau, dead_time_s=td))
    return pd, s_pk, v_eff


def _reflectance(s: RunSetup, *, albedo: float, incidence_rad: float) -> float:
    return float(photometry.reflectance_factor(s.surface.photometry, incidence_rad=incidence_rad,
                                               emission_rad=incidence_rad, phase_rad=0.0, albedo=albedo,
                                               hapke_params=s.surface.hapke))


def _background_pe_per_s(s: RunSetup, albedo: float) -> float:
    if s.sun is None or s.sun.elevation_rad <= 0:
        return 0.0
    sensor = s.sensor
    i_sun = np.pi / 2.0 - s.sun.elevation_rad
    i_over_f = photometry.radiance_factor_i_over_f(s.surface.photometry, incidence_rad=i_sun, emission_rad=0.0,
                                                   phase_rad=i_sun, albedo=albedo, hapke_params=s.surface.hapke)
    return float(lb.background_rate_pe_per_s(
        radiance_factor=i_over_f, wavelength_nm=sensor.wavelength_nm, filter_bandwidth_nm=sensor.filter_bandwidth_nm,
        receiver_area_m2=sensor.receiver_area_m2, fov_rad=sensor.beam.fov_rad,
        optics_efficiency=sensor.receive_efficiency, quantum_efficiency=sensor.quantum_efficiency))


def max_range_for(setup, *, albedo: float, incidence_rad: float, p_detect: float = 0.99) -> float:
    """Link-budget maximum range of one beam of the sensor on a flat target.

    Solves P_d(R) = ``p_detect`` on [1 m, 1e6 km] with :func:`sim.sensor.linkbudget.max_range_m`.
    The range gate [``min_range_m``, ``max_range_m``] is *not* applied (it only sets the
    length searched for false alarms before the echo).

    Parameters
    ----------
    setup : sim.setup.RunSetup or sim.scene.Scene
    albedo : float
        Normal albedo [-], in (0, 1].
    incidence_rad : float
        Incidence = emission of the monostatic lidar [rad], in [0, pi/2).
    p_detect : float
        Target first-return detection probability, in (0, 1).

    Returns
    -------
    float
        R_max [m]; NaN if P_d < ``p_detect`` at every range (or reflectance 0).

    References
    ----------
    Gardner (1992), doi:10.1109/36.175341
    """
    if not 0.0 < albedo <= 1.0:
        raise ValueError(f"albedo={albedo!r}; allowed (0, 1]")
    if not 0.0 <= incidence_rad < np.pi / 2:
        raise ValueError(f"incidence_rad={incidence_rad!r}; allowed [0, pi/2)")
    if not 0.0 < p_detect < 1.0:
        raise ValueError(f"p_detect={p_detect!r}; allowed (0, 1)")
    s = _setup(setup)
    sensor, bs = s.sensor, s.sensor.beam
    div = bs.divergence_rad
    refl = _reflectance(s, albedo=albedo, incidence_rad=incidence_rad)
    refl *= fov_energy_fraction(divergence_rad=div, fov_rad=bs.fov_rad, profile=bs.profile)
    if refl <= 0:
        return float("nan")
    link = _link(sensor)
    model = receiver_model(s, background_pe_per_s=_background_pe_per_s(s, albedo))
    n_at_1m = float(lb.target_signal_pe(range_m=1.0, reflectance=refl, **link))

    def p_of_signal(signal_pe: float) -> float:
        r = np.sqrt(n_at_1m / signal_pe) if signal_pe > 0 else np.inf  # N_s(R) ~ 1/R^2 inverted
        if not np.isfinite(r):
            return 0.0
        rms = float(echo_rms_m(range_m=r, system_rms_m=model.system_rms_m, divergence_rad=div,
                               incidence_rad=incidence_rad, profile=bs.profile))
        return detection_probability(model, signal_pe=signal_pe, echo_rms_m=rms,
                                     pre_echo_gate_m=r - sensor.min_range_m)

    try:
        return lb.max_range_m(reflectance=refl, detection_probability=p_of_signal, p_detect_target=p_detect,
                              range_bracket_m=(1.0, 1.0e9), **link)
    except ValueError:
        return float("nan")


def _link(sensor) -> dict:
    """Range-equation inputs of one beam (the pulse energy is shared by the beams)."""
    return dict(pulse_energy_j=sensor.pulse_energy_j / sensor.beam.n_beams, optics_efficiency=sensor.optics_efficiency,
                quantum_efficiency=sensor.quantum_efficiency, receiver_area_m2=sensor.receiver_area_m2,
                wavelength_m=sensor.wavelength_m)


def crossover_range_m(*, pixel_size_m, divergence_rad, incidence_rad=0.0):
    """Range at which the footprint ``R d / cos(i)`` equals a pixel: ``p cos(i) / d``.

    Parameters
    ----------
    pixel_size_m, divergence_rad, incidence_rad : (...) float
        DEM pixel [m], full divergence [rad] (> 0), incidence [rad].

    Returns
    -------
    (...) float64
        [m] (inverse of :func:`sim.sensor.beam.footprint_diameter_m`).
    """
    d = np.asarray(divergence_rad, dtype=np.float64)
    if np.any(~(d > 0)):
        raise ValueError(f"divergence_rad={divergence_rad!r}; allowed > 0")
    return np.asarray(pixel_size_m, dtype=np.float64) * np.cos(np.asarray(incidence_rad, dtype=np.float64)) / d
