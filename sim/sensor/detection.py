"""Detection statistics of a pulsed laser altimeter's analog APD receiver, and the detector settings.

Pure, vectorised functions: APD excess noise and noise sigma, detection probabilities,
false-alarm rates (Rice's formula and the exact rate of sampled, filtered noise) and the
thresholds that give a false-alarm rate; and the frozen :class:`DetectorParams` gathering the
receiver's electronics. The signal and background they take in photoelectrons come from
:mod:`sim.sensor.linkbudget`; :mod:`sim.sensor.waveform` applies them to synthesised waveforms.
The photon-counting (k-coincidence) statistics are in :mod:`sim.sensor.coincidence`.

Verified (physics.md section 4; the tests pin each number):

- Rice's up-crossing rate of zero-mean Gaussian noise with an ideal low-pass spectrum of
  bandwidth B: (1/2pi) sqrt(-R''(0)/R(0)) = B/sqrt(3), hence nu = B/sqrt(3) exp(-u^2/2 sigma^2).
- Sampled noise: P(x_{k-1} < u <= x_k) = 2 T(u/sigma, sqrt((1-rho)/(1+rho))) (Owen's T), which
  tends to Rice's rate x dt for rho -> 1 and to Phi(1 - Phi) for white samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import erfc, owens_t

from sim.sensor.coincidence import _check_counts
from sim.sensor.linkbudget import as_float_array, check_value
from sim.sensor.receiver import receiver_rms_s

__all__ = [
    "apd_excess_noise_factor",
    "apd_noise_sigma_pe",
    "apd_detection_probability",
    "rice_false_alarm_rate_hz",
    "threshold_for_false_alarm_rate",
    "sampled_upcrossing_rate_hz",
    "DetectorParams",
    "detector_params_from_lidar",
]


def apd_excess_noise_factor(*, gain, k_eff):
    """McIntyre excess noise factor F = k M + (1 - k)(2 - 1/M).

    Parameters
    ----------
    gain, k_eff : (...) float
        Mean avalanche gain M >= 1; ionisation ratio k in [0, 1] (~0.02 Si reach-through) [-].

    Returns
    -------
    (...) float64
        F [-] (1 at M = 1; 2 for k = 0, M -> inf).

    References
    ----------
    McIntyre, R. J. (1966). Multiplication noise in uniform avalanche diodes. IEEE Trans.
    Electron Devices ED-13(1), 164-168. doi:10.1109/T-ED.1966.15651
    """
    m = check_value("gain", gain, lo=1.0)
    k = check_value("k_eff", k_eff, lo=0.0, hi=1.0)
    return k * m + (1.0 - k) * (2.0 - 1.0 / m)


def apd_noise_sigma_pe(*, signal_pe_per_sample, background_pe_per_sample, dark_pe_per_sample,
                       gain, k_eff, amplifier_noise_pe):
    """Input-referred rms noise of an analog APD sample, in photoelectrons.

    sigma^2 = F (N_s + N_b + N_d) + sigma_amp^2: multiplied shot noise of signal, background
    and (bulk) dark current, counted in primary photoelectrons per sample (the gain divides
    out when referred to the input), plus amplifier noise already referred to the input.
    For a receiver filter with unit-area impulse response h, pass N * sum(h^2) (the
    noise-equivalent counts) instead of N.

    Parameters
    ----------
    signal_pe_per_sample, background_pe_per_sample, dark_pe_per_sample : (...) float
        Expected primary photoelectrons in the sample [pe].
    gain, k_eff : float
        APD gain and ionisation ratio (see :func:`apd_excess_noise_factor`).
    amplifier_noise_pe : float or (...) float
        Input-referred amplifier rms noise per sample [pe].

    Returns
    -------
    (...) float64
        Noise rms [pe].

    References
    ----------
    McIntyre (1966), doi:10.1109/T-ED.1966.15651
    Gardner (1992), doi:10.1109/36.175341
    """
    f = apd_excess_noise_factor(gain=gain, k_eff=k_eff)
    n = sum(check_value(name, v, lo=0.0) for name, v in (
        ("signal_pe_per_sample", signal_pe_per_sample),
        ("background_pe_per_sample", background_pe_per_sample),
        ("dark_pe_per_sample", dark_pe_per_sample)))
    a = check_value("amplifier_noise_pe", amplifier_noise_pe, lo=0.0)
    return np.sqrt(f * n + a * a)


def apd_detection_probability(*, signal_pe, threshold_pe, noise_sigma_pe):
    """Gaussian-approximation detection probability P_d = 0.5 erfc((V_th - V_s)/(sqrt2 sigma)).

    sigma = 0 gives a step (1 above the threshold, 0 below, 0.5 at it).

    Parameters
    ----------
    signal_pe, threshold_pe, noise_sigma_pe : (...) float
        Expected signal V_s and threshold V_th above the baseline, noise rms at the signal
        [pe per sample].

    Returns
    -------
    (...) float64
        P_d in [0, 1].

    References
    ----------
    Gardner (1992), doi:10.1109/36.175341
    """
    s, v = as_float_array(signal_pe), as_float_array(threshold_pe)
    sig = check_value("noise_sigma_pe", noise_sigma_pe, lo=0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = 0.5 * erfc((v - s) / (np.sqrt(2.0) * sig))
    step = np.where(s > v, 1.0, np.where(s < v, 0.0, 0.5))
    return np.where(sig > 0.0, p, step)


def rice_false_alarm_rate_hz(*, threshold_pe, noise_sigma_pe, bandwidth_hz):
    """Rice rate of noise up-crossings of a threshold, nu = B/sqrt(3) exp(-V^2/(2 sigma^2)).

    For zero-mean stationary Gaussian noise with an ideal low-pass spectrum of bandwidth B
    (Rice's mean up-crossing rate (1/2pi) sqrt(-R''(0)/R(0)) exp(-u^2/2) with
    -R''(0)/R(0) = (2 pi B)^2 / 3). False alarms per shot = nu * T_gate.

    Parameters
    ----------
    threshold_pe, noise_sigma_pe : (...) float
        Threshold above the mean (baseline) and noise rms (> 0) [pe per sample].
    bandwidth_hz : (...) float
        Noise bandwidth B [Hz].

    Returns
    -------
    (...) float64
        False-alarm rate [1/s].

    References
    ----------
    Rice, S. O. (1944). Mathematical analysis of random noise. Bell Syst. Tech. J. 23(3),
    282-332. doi:10.1002/j.1538-7305.1944.tb00874.x
    """
    b = check_value("bandwidth_hz", bandwidth_hz, lo=0.0)
    sig = check_value("noise_sigma_pe", noise_sigma_pe, lo=0.0, lo_open=True)
    v = as_float_array(threshold_pe)
    return b / np.sqrt(3.0) * np.exp(-v * v / (2.0 * sig * sig))


def threshold_for_false_alarm_rate(*, false_alarm_rate_hz, noise_sigma_pe, bandwidth_hz):
    """Inverse of :func:`rice_false_alarm_rate_hz`: V = sigma sqrt(2 ln(B / (sqrt3 nu))).

    Returns 0 where the requested rate exceeds B/sqrt(3) (any threshold would do).

    Parameters
    ----------
    false_alarm_rate_hz, noise_sigma_pe, bandwidth_hz : (...) float
        Allowed rate nu > 0 [1/s]; noise rms [pe per sample]; bandwidth B [Hz].

    Returns
    -------
    (...) float64
        Threshold above the baseline [pe per sample].

    References
    ----------
    Rice (1944), doi:10.1002/j.1538-7305.1944.tb00874.x
    """
    nu = check_value("false_alarm_rate_hz", false_alarm_rate_hz, lo=0.0, lo_open=True)
    b = check_value("bandwidth_hz", bandwidth_hz, lo=0.0, lo_open=True)
    sig = check_value("noise_sigma_pe", noise_sigma_pe, lo=0.0)
    arg = np.log(b / (np.sqrt(3.0) * nu))
    return sig * np.sqrt(2.0 * np.maximum(arg, 0.0))


def sampled_upcrossing_rate_hz(*, threshold_pe, noise_sigma_pe, sample_period_s,
                               lag1_correlation):
    """Exact up-crossing rate of a sampled stationary Gaussian noise sequence.

    P(x_{k-1} < u <= x_k) = Phi(u) - Phi2(u, u; rho) = 2 T(u/sigma, sqrt((1-rho)/(1+rho)))
    with Owen's T function and rho the lag-1 correlation of the samples; rate = P / dt.
    For white samples (rho = 0) this is Phi(1 - Phi); for rho -> 1 it tends to Rice's
    continuous-time rate. This is the false-alarm model consistent with the noise that
    :mod:`sim.sensor.waveform` actually synthesises.

    Parameters
    ----------
    threshold_pe, noise_sigma_pe : (...) float
        Threshold above the mean and noise rms (> 0) [pe per sample].
    sample_period_s, lag1_correlation : float
        Sample period [s]; correlation rho of adjacent samples, in (-1, 1).

    Returns
    -------
    (...) float64
        Up-crossing rate [1/s].

    References
    ----------
    Owen, D. B. (1956). Tables for computing bivariate normal probabilities. Ann. Math.
    Statist. 27(4), 1075-1090. doi:10.1214/aoms/1177728074
    Rice (1944), doi:10.1002/j.1538-7305.1944.tb00874.x
    """
    rho = float(check_value("lag1_correlation", lag1_correlation, lo=-1.0, hi=1.0, lo_open=True))
    if rho >= 1.0:
        raise ValueError(f"lag1_correlation={rho!r}; allowed (-1, 1)")
    dt = float(check_value("sample_period_s", sample_period_s, lo=0.0, lo_open=True))
    sig = check_value("noise_sigma_pe", noise_sigma_pe, lo=0.0, lo_open=True)
    u = as_float_array(threshold_pe) / sig
    return 2.0 * owens_t(u, np.sqrt((1.0 - rho) / (1.0 + rho))) / dt


_DETECTORS = ("apd", "photon_counting")


@dataclass(frozen=True)
class DetectorParams:
    """Receiver electronics in physical units (``[lidar]`` scene keys; defaults in brackets).

    See :mod:`sim.sensor.receiver` for the analogue chain and the pe-eq unit.

    Attributes
    ----------
    detector : str
        ``"apd"`` (linear-mode APD, Gaussian filter, leading-edge threshold on the filtered
        analogue signal) or ``"photon_counting"`` (individual Poisson photo-events, dead time,
        detection at the k-th of k events within ``coincidence_window_ns``) ["apd"].
    threshold_pe : float or None
        APD: threshold on the filtered analogue signal above the baseline, in pe-eq (an
        N-pe unspread echo through the matched filter peaks at N pe-eq; a fixed photocurrent,
        changed by no digitiser or bandwidth setting); photon counting: the integer number k of
        registered photo-events that must fall within one coincidence window (no bin enters).
        Exactly one of ``threshold_pe`` / ``false_alarm_rate_hz``; 20 if neither.
    false_alarm_rate_hz : float or None
        Instead of a fixed threshold: per shot, the threshold giving this analogue noise
        false-alarm rate (APD: Rice, sigma sqrt(2 ln(nu_0 / nu)) with nu_0 = 1 / (2 pi sqrt(2)
        sigma_h); photon counting: smallest k whose background coincidence rate, Naus' scan
        statistic, is <= rate: :func:`sim.sensor.coincidence.photon_counting_false_alarm_rate_hz`) [1/s].
    apd_gain : float
        Mean avalanche gain M [100], >= 1.
    apd_k_eff : float
        Ionisation ratio k [0.02] (Si reach-through APD), in [0, 1].
    dark_current_a : float
        APD bulk (multiplied) dark current referred to the primary, i.e. before the gain [A]
        [1.6e-13 = 1e6 e/s]; it adds shot noise with excess noise F, like the background.
    dark_count_rate_hz : float
        Photon counting: dark count rate [1/s] [1e6].
    amplifier_noise_a_per_rthz : float
        Input-referred current noise density of the transimpedance amplifier (at the APD
        output, after the gain) [A/sqrt(Hz)] [0.5e-12]; its rms at the filter output grows
        with sqrt(bandwidth).
    bandwidth_hz : float or None
        -3 dB bandwidth of the Gaussian receiver filter (APD). None: matched to the pulse,
        receiver rms = transmitted rms, B = sqrt(ln 2) / (2 pi sigma_f) = 0.312 / FWHM
        (52 MHz for 6 ns) [None].
    saturation_pe : float or None
        APD: level of the filtered analogue signal (above the baseline) at which the chain
        clips [pe-eq] [None = linear].
    tof_resolution_ns : float
        Time-of-flight counter resolution (first return and false alarms are quantised to
        it) [ns] [0 = continuous].
    pulse_energy_jitter : float
        rms fractional shot-to-shot fluctuation of the transmitted energy [0].
    speckle_modes : float or None
        Number M of speckle modes the receiver integrates; the echo energy of each shot is
        then Gamma(M, 1/M) distributed (variance 1/M) [None = no speckle].
    dead_time_ns : float
        Photon counting: non-paralysable (non-extending) dead time of the detector channel:
        after each registered photo-event, events within this time are lost and do not extend
        it; a stationary rate r registers r / (1 + r tau_d) [0 = none].
    coincidence_window_ns : float or None
        Photon counting: the first return fires at the k-th registered photo-event when the k
        most recent ones lie within this window (a physical coincidence circuit, independent of
        the digitiser) [None = the transmitted pulse FWHM; irrelevant for k = 1].
    avg_min_snr : float
        Average-return detector: minimum echo-energy S/N to report a range [3].
    noise : bool
        False switches waveform noise and false alarms off (analytic checks) [True].
    """

    detector: str = "apd"
    threshold_pe: float | None = None
    false_alarm_rate_hz: float | None = None
    apd_gain: float = 100.0
    apd_k_eff: float = 0.02
    dark_current_a: float = 1.602176634e-13
    dark_count_rate_hz: float = 1.0e6
    amplifier_noise_a_per_rthz: float = 0.5e-12
    bandwidth_hz: float | None = None
    saturation_pe: float | None = None
    tof_resolution_ns: float = 0.0
    pulse_energy_jitter: float = 0.0
    speckle_modes: float | None = None
    dead_time_ns: float = 0.0
    coincidence_window_ns: float | None = None
    avg_min_snr: float = 3.0
    noise: bool = True

    def __post_init__(self):
        if self.detector not in _DETECTORS:
            raise ValueError(f"detector={self.detector!r}; allowed {_DETECTORS}")
        if self.threshold_pe is not None and self.false_alarm_rate_hz is not None:
            raise ValueError("threshold_pe and false_alarm_rate_hz are both set; give one")
        if self.threshold_pe is None and self.false_alarm_rate_hz is None:
            object.__setattr__(self, "threshold_pe", 20.0)
        if self.threshold_pe is not None:
            check_value("threshold_pe", self.threshold_pe, lo=0.0, lo_open=True)
            if self.detector == "photon_counting":
                _check_counts("threshold_pe", self.threshold_pe)
        if self.false_alarm_rate_hz is not None:
            check_value("false_alarm_rate_hz", self.false_alarm_rate_hz, lo=0.0, lo_open=True)
        check_value("apd_gain", self.apd_gain, lo=1.0)
        check_value("apd_k_eff", self.apd_k_eff, lo=0.0, hi=1.0)
        check_value("dark_current_a", self.dark_current_a, lo=0.0)
        check_value("dark_count_rate_hz", self.dark_count_rate_hz, lo=0.0)
        check_value("amplifier_noise_a_per_rthz", self.amplifier_noise_a_per_rthz, lo=0.0)
        if self.bandwidth_hz is not None:
            check_value("bandwidth_hz", self.bandwidth_hz, lo=0.0, lo_open=True)
        if self.saturation_pe is not None:
            check_value("saturation_pe", self.saturation_pe, lo=0.0, lo_open=True)
        check_value("tof_resolution_ns", self.tof_resolution_ns, lo=0.0)
        check_value("pulse_energy_jitter", self.pulse_energy_jitter, lo=0.0, hi=1.0)
        if self.speckle_modes is not None:
            check_value("speckle_modes", self.speckle_modes, lo=1.0)
        check_value("dead_time_ns", self.dead_time_ns, lo=0.0)
        if self.coincidence_window_ns is not None:
            check_value("coincidence_window_ns", self.coincidence_window_ns, lo=0.0, lo_open=True)
        check_value("avg_min_snr", self.avg_min_snr, lo=0.0)

    @property
    def excess_noise_factor(self) -> float:
        """McIntyre F of the APD (1 for photon counting)."""
        if self.detector != "apd":
            return 1.0
        return float(apd_excess_noise_factor(gain=self.apd_gain, k_eff=self.apd_k_eff))

    @property
    def dark_rate_pe_per_s(self) -> float:
        """Primary dark electron rate I_d / q (APD) or the dark count rate (photon counting) [1/s]."""
        if self.detector != "apd":
            return float(self.dark_count_rate_hz)
        return float(self.dark_current_a / 1.602176634e-19)

    def coincidence_window_s(self, pulse_width_ns: float) -> float:
        """Photon-counting coincidence window tau [s]: ``coincidence_window_ns`` or the pulse FWHM."""
        tau_ns = pulse_width_ns if self.coincidence_window_ns is None else self.coincidence_window_ns
        return float(tau_ns) * 1e-9

    def receiver_rms_s(self, pulse_width_ns: float) -> float:
        """rms width of the Gaussian receiver impulse response [s] (0 for photon counting).

        sigma_h = sqrt(ln 2) / (2 pi B) for |H(f)|^2 = exp(-(2 pi sigma_h f)^2) = 1/2 at B.
        """
        if self.detector != "apd":
            return 0.0
        return receiver_rms_s(pulse_width_ns=pulse_width_ns, bandwidth_hz=self.bandwidth_hz)


def detector_params_from_lidar(lid):
    """:class:`DetectorParams` of a scene's ``[lidar]`` section (units converted here once).

    Speckle modes (``lidar.speckle``): M = 1 + A_r / A_c with the coherence area of the echo at
    the receiver A_c = lambda^2 R^2 / A_spot and A_spot = pi (R theta / 2)^2, i.e.
    M = 1 + A_r pi theta^2 / (4 lambda^2), independent of range (Goodman 1965, doi:10.1109/PROC.1965.4341).
    """
    modes = None
    if lid.speckle:
        area = math.pi * lid.receiver_diameter_m**2 / 4.0
        theta = lid.divergence_mrad * 1e-3
        modes = 1.0 + area * math.pi * theta**2 / (4.0 * (lid.wavelength_nm * 1e-9) ** 2)
    return DetectorParams(
        detector=lid.detector, threshold_pe=None if lid.false_alarm_rate_hz is not None else lid.threshold_pe,
        false_alarm_rate_hz=lid.false_alarm_rate_hz, apd_gain=lid.apd_gain, apd_k_eff=lid.apd_k_eff,
        dark_current_a=lid.dark_current_a, dark_count_rate_hz=lid.dark_count_rate_hz,
        amplifier_noise_a_per_rthz=lid.amplifier_noise_a_per_rthz, bandwidth_hz=lid.bandwidth_hz,
        saturation_pe=lid.saturation_pe, tof_resolution_ns=lid.tof_resolution_ns,
        pulse_energy_jitter=lid.pulse_energy_jitter, speckle_modes=modes, dead_time_ns=lid.dead_time_ns,
        coincidence_window_ns=lid.coincidence_window_ns,
        avg_min_snr=lid.avg_min_snr, noise=lid.waveform_noise)
