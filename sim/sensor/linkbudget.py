"""Link budget of a pulsed laser altimeter on an extended diffuse target.

Pure, vectorised functions: received energy per sub-ray, photoelectrons, solar background,
maximum range. The detection statistics are in :mod:`sim.sensor.detection` (analog APD,
false-alarm rates, :class:`DetectorParams`) and :mod:`sim.sensor.coincidence` (photon
counting: k-coincidence, dead time, Naus' scan statistic).

Verified (physics.md sections 3 and 4; the tests pin each number):

- ``h nu`` at 1064 nm = 1.8670e-19 J.
- LOLA-like example (E_t 2.7 mJ, 14 cm, 30 km, rho 0.3, Lambert, normal incidence):
  E_t rho A_r / (pi R^2) = 4.41e-15 J = 2.36e4 photons *at the aperture* (no efficiency), and
  with a *total* efficiency (optics x quantum efficiency) of 0.15: 3.54e3 pe; at Bennu's albedo
  0.046: 543 pe. So physics.md's "total efficiency 0.15" is eta_optics * eta_q.
- Background example (I/F 0.3, 1 nm, 0.5 mrad full-angle FOV, 14 cm, F_sun 0.64 W m^-2 nm^-1):
  1.85e-10 W = 9.9e8 photons/s at the aperture, 1.48e8 pe/s with the same total efficiency
  0.15 (eta_r * eta_q), i.e. 2.97 pe per 20 ns: physics.md's ~1.5e8 pe/s and ~3 pe / 20 ns
  follow exactly with that assumption.
- R_max = sqrt(E_t eta eta_q rho A_r / (pi h nu N_req)) is N_s(R) = N_req solved for R.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.optimize import brentq

__all__ = [
    "PLANCK_J_S",
    "SPEED_OF_LIGHT_MPS",
    "SOLAR_CONSTANT_W_M2",
    "photon_energy_j",
    "receiver_area_m2",
    "received_energy_j",
    "signal_photoelectrons",
    "target_signal_pe",
    "solar_spectral_irradiance_w_m2_nm",
    "background_rate_pe_per_s",
    "lambert_max_range_m",
    "max_range_m",
]

PLANCK_J_S = 6.62607015e-34  # exact (SI 2019)
SPEED_OF_LIGHT_MPS = 299792458.0  # exact
BOLTZMANN_J_K = 1.380649e-23  # exact
STEFAN_BOLTZMANN_W_M2_K4 = 5.670374419e-8
SOLAR_CONSTANT_W_M2 = 1361.0  # Kopp & Lean (2011)
SUN_EFFECTIVE_TEMPERATURE_K = 5772.0  # IAU 2015 Resolution B3

# Extraterrestrial spectrum of Gueymard (2004) as tabulated in ASTM G173-03 ("etr" column,
# integral 1366.1 W/m^2), 1 nm steps, 1040-1090 nm (Nd:YAG lines and filters around them).
_G173_ETR_NM0 = 1040.0
_G173_ETR_TOTAL_W_M2 = 1366.1
_G173_ETR_W_M2_NM = np.array([
    0.6744, 0.6749, 0.67516, 0.6686, 0.67199, 0.66846, 0.65131, 0.66155, 0.66781, 0.66491,
    0.66117, 0.66182, 0.65848, 0.65698, 0.65474, 0.65753, 0.65629, 0.6554, 0.64937, 0.63046,
    0.64831, 0.63387, 0.64651, 0.63669, 0.64621, 0.64533, 0.63139, 0.63517, 0.63591, 0.60084,
    0.62165, 0.62821, 0.63131, 0.61796, 0.63063, 0.61768, 0.62468, 0.62426, 0.62531, 0.61203,
    0.6225, 0.60726, 0.60249, 0.609, 0.61392, 0.61181, 0.6157, 0.59145, 0.60728, 0.60908,
    0.60442,
])


def as_float_array(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def check_value(name: str, value, *, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False) -> np.ndarray:
    """Validate a scalar/array bound and return it as float64 (NaN is let through)."""
    v = as_float_array(value)
    finite = v[np.isfinite(v)]
    bad = np.zeros(finite.shape, dtype=bool)
    if lo is not None:
        bad |= (finite <= lo) if lo_open else (finite < lo)
    if hi is not None:
        bad |= finite > hi
    if bad.any():
        allowed = f"{'(' if lo_open else '['}{lo if lo is not None else '-inf'}, "
        allowed += f"{hi if hi is not None else 'inf'}]"
        raise ValueError(f"{name}={finite[bad].ravel()[0]!r} is out of range; allowed {allowed}")
    return v


def photon_energy_j(wavelength_m):
    """Photon energy h c / lambda.

    Parameters
    ----------
    wavelength_m : (...) float
        Wavelength [m].

    Returns
    -------
    (...) float64
        Photon energy [J] (1.867e-19 J at 1064 nm).

    References
    ----------
    CODATA 2018 exact constants (h, c). doi:10.1103/RevModPhys.93.025010
    """
    lam = check_value("wavelength_m", wavelength_m, lo=0.0, lo_open=True)
    return PLANCK_J_S * SPEED_OF_LIGHT_MPS / lam


def receiver_area_m2(diameter_m):
    """Collecting area pi D^2 / 4 of a circular receiver aperture.

    Parameters
    ----------
    diameter_m : (...) float
        Aperture diameter [m].

    Returns
    -------
    (...) float64
        Area [m^2].
    """
    d = check_value("diameter_m", diameter_m, lo=0.0)
    return np.pi * d * d / 4.0


def received_energy_j(*, pulse_energy_j, weight, brdf_sr, cos_emission, range_m,
                      receiver_area_m2, optics_efficiency, atmospheric_transmission=1.0):
    """Energy collected from one sub-ray of the beam on a diffuse surface.

    E_r = w E_t eta T^2 f_r(i, e, g) cos(e) A_r / R^2: the sub-ray carries w E_t onto the
    surface, which scatters f_r cos(e) per steradian towards the receiver, whose aperture
    subtends A_r / R^2. For Lambert (f_r = rho / pi), normal incidence and w = 1 this is
    E_t eta T^2 rho A_r / (pi R^2).

    Parameters
    ----------
    pulse_energy_j : (...) float
        Transmitted pulse energy E_t [J].
    weight : (...) float
        Energy fraction w of the sub-ray (the beam's weights sum to 1) [-].
    brdf_sr : (...) float
        BRDF f_r at the hit [1/sr].
    cos_emission : (...) float
        Cosine of the emission angle [-]; negative (back faces) gives zero.
    range_m : (...) float
        One-way range R [m]; NaN (ray missed) gives zero energy.
    receiver_area_m2, optics_efficiency, atmospheric_transmission : (...) float
        A_r [m^2]; eta = transmit x receive optics efficiency [-]; one-way T (applied
        squared, 1 on the Moon) [-].

    Returns
    -------
    (...) float64
        Received energy [J].

    References
    ----------
    Gardner, C. S. (1992). Ranging performance of satellite laser altimeters. IEEE TGRS
    30(5), 1061-1072. doi:10.1109/36.175341
    Degnan, J. J. (2002). Photon-counting multikilohertz microlaser altimeters for airborne and
    spaceborne topographic measurements. J. Geodyn. 34, 503-549.
    doi:10.1016/S0264-3707(02)00045-5
    """
    e_t = check_value("pulse_energy_j", pulse_energy_j, lo=0.0)
    w = check_value("weight", weight, lo=0.0, hi=1.0)
    f_r = check_value("brdf_sr", brdf_sr, lo=0.0)
    a_r = check_value("receiver_area_m2", receiver_area_m2, lo=0.0)
    eta = check_value("optics_efficiency", optics_efficiency, lo=0.0, hi=1.0)
    t_atm = check_value("atmospheric_transmission", atmospheric_transmission, lo=0.0, hi=1.0)
    r = check_value("range_m", range_m, lo=0.0, lo_open=True)
    cos_e = np.clip(as_float_array(cos_emission), 0.0, 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = w * e_t * eta * t_atm**2 * f_r * cos_e * a_r / (r * r)
    return np.where(np.isfinite(e), e, 0.0)


def signal_photoelectrons(*, energy_j, quantum_efficiency, wavelength_m):
    """Expected photoelectrons N = eta_q E / (h nu).

    Parameters
    ----------
    energy_j, quantum_efficiency, wavelength_m : (...) float
        Optical energy at the detector [J]; eta_q in [0, 1] [-]; wavelength [m].

    Returns
    -------
    (...) float64
        Expected photoelectrons [pe].

    References
    ----------
    Degnan (2002), doi:10.1016/S0264-3707(02)00045-5.
    """
    eta_q = check_value("quantum_efficiency", quantum_efficiency, lo=0.0, hi=1.0)
    e = check_value("energy_j", energy_j, lo=0.0)
    return eta_q * e / photon_energy_j(wavelength_m)


def target_signal_pe(*, range_m, reflectance, pulse_energy_j, optics_efficiency,
                     quantum_efficiency, receiver_area_m2, wavelength_m,
                     atmospheric_transmission=1.0):
    """Photoelectrons from a flat target filling the beam, given its reflectance factor.

    N_s = E_t eta eta_q T^2 r A_r / (pi h nu R^2), with the reflectance factor
    r = pi f_r cos(e) (r = rho for Lambert at normal incidence, rho cos(i) at incidence i;
    the dataset's ``reflectance`` column).

    Parameters
    ----------
    range_m, reflectance : (...) float
        Range [m]; reflectance factor pi f_r cos(e) [-].
    pulse_energy_j, optics_efficiency, quantum_efficiency, receiver_area_m2, wavelength_m : float
        As in :func:`received_energy_j` and :func:`signal_photoelectrons`.
    atmospheric_transmission : float
        One-way T [-].

    Returns
    -------
    (...) float64
        Expected signal [pe].

    References
    ----------
    Gardner (1992), doi:10.1109/36.175341
    """
    refl = check_value("reflectance", reflectance, lo=0.0)
    e = received_energy_j(pulse_energy_j=pulse_energy_j, weight=1.0, brdf_sr=refl / np.pi,
                          cos_emission=1.0, range_m=range_m, receiver_area_m2=receiver_area_m2,
                          optics_efficiency=optics_efficiency,
                          atmospheric_transmission=atmospheric_transmission)
    return signal_photoelectrons(energy_j=e, quantum_efficiency=quantum_efficiency,
                                 wavelength_m=wavelength_m)


def _blackbody_irradiance_w_m2_nm(lam_nm: np.ndarray) -> np.ndarray:
    lam = lam_nm * 1e-9
    x = PLANCK_J_S * SPEED_OF_LIGHT_MPS / (lam * BOLTZMANN_J_K * SUN_EFFECTIVE_TEMPERATURE_K)
    b_lam = 2.0 * PLANCK_J_S * SPEED_OF_LIGHT_MPS**2 / lam**5 / np.expm1(x)  # W m^-3 sr^-1
    scale = SOLAR_CONSTANT_W_M2 / (STEFAN_BOLTZMANN_W_M2_K4 * SUN_EFFECTIVE_TEMPERATURE_K**4)
    return scale * np.pi * b_lam * 1e-9


def solar_spectral_irradiance_w_m2_nm(wavelength_nm, distance_au=1.0, *, model="auto"):
    """Solar spectral irradiance outside any atmosphere.

    Models:

    - ``"blackbody"``: a 5772 K Planck spectrum scaled so that its integral is the solar
      constant 1361 W/m^2 (0.631 W m^-2 nm^-1 at 1064 nm); valid at any wavelength to ~10 %
      in the near infrared (no Fraunhofer lines).
    - ``"gueymard2004"``: the tabulated extraterrestrial spectrum of Gueymard (2004) (the
      ``etr`` column of ASTM G173-03), 1 nm steps, 1040-1090 nm only, linearly interpolated
      and rescaled from its 1366.1 W/m^2 to 1361 W/m^2 (0.644 W m^-2 nm^-1 at 1064 nm).
    - ``"auto"`` (default): ``gueymard2004`` inside its table, ``blackbody`` elsewhere.

    Parameters
    ----------
    wavelength_nm, distance_au : (...) float
        Wavelength [nm]; Sun distance [AU] (irradiance ~ 1/d^2).
    model : str
        ``"auto"`` | ``"gueymard2004"`` | ``"blackbody"``.

    Returns
    -------
    (...) float64
        Spectral irradiance [W m^-2 nm^-1].

    References
    ----------
    Gueymard, C. A. (2004). The sun's total and spectral irradiance for solar energy
    applications and solar radiation models. Solar Energy 76, 423-453.
    doi:10.1016/j.solener.2003.08.039
    ASTM G173-03, Standard Tables for Reference Solar Spectral Irradiances.
    Kopp, G., Lean, J. L. (2011). A new, lower value of total solar irradiance. Geophys. Res.
    Lett. 38, L01706. doi:10.1029/2010GL045777
    """
    lam = check_value("wavelength_nm", wavelength_nm, lo=0.0, lo_open=True)
    d = check_value("distance_au", distance_au, lo=0.0, lo_open=True)
    nm = _G173_ETR_NM0 + np.arange(_G173_ETR_W_M2_NM.size)
    inside = (lam >= nm[0]) & (lam <= nm[-1])
    table = np.interp(lam, nm, _G173_ETR_W_M2_NM) * (SOLAR_CONSTANT_W_M2 / _G173_ETR_TOTAL_W_M2)
    if model == "blackbody":
        f = _blackbody_irradiance_w_m2_nm(lam)
    elif model == "gueymard2004":
        if not np.all(inside):
            raise ValueError(f"wavelength_nm={lam[~inside].ravel()[0]!r} is outside the "
                             f"gueymard2004 table [{nm[0]}, {nm[-1]}] nm; use model='blackbody'")
        f = table
    elif model == "auto":
        f = np.where(inside, table, _blackbody_irradiance_w_m2_nm(lam))
    else:
        raise ValueError(f"model={model!r}; allowed 'auto', 'gueymard2004', 'blackbody'")
    return f / (d * d)


def background_rate_pe_per_s(*, radiance_factor, wavelength_nm, filter_bandwidth_nm,
                             receiver_area_m2, fov_rad, optics_efficiency, quantum_efficiency,
                             solar_distance_au=1.0):
    """Solar background photoelectron rate from a sunlit surface filling the receiver FOV.

    P_b = (I/F) F_sun(lambda) / pi * d_lambda * A_r * Omega_FOV * eta_r [W],
    Omega_FOV = pi theta_FOV^2 / 4 (theta_FOV the full angle), and the rate is
    eta_q P_b / (h nu). I/F = pi L / F_sun is the radiance factor of the surface seen by the
    receiver (e.g. rho cos(i_sun) for Lambert); zero or NaN (shadow, night) gives zero.

    Parameters
    ----------
    radiance_factor : (...) float
        I/F of the scene in the FOV [-].
    wavelength_nm, filter_bandwidth_nm : float
        Filter centre and bandwidth d_lambda [nm].
    receiver_area_m2, fov_rad : float
        A_r [m^2]; receiver field of view, full angle [rad].
    optics_efficiency, quantum_efficiency : float
        Receive-side optics transmission eta_r (passing transmit x receive underestimates
        the background by the transmit factor) and eta_q [-].
    solar_distance_au : float
        Sun distance [AU].

    Returns
    -------
    (...) float64
        Background rate [pe/s] (1.5e8 pe/s for I/F 0.3, 1 nm, 0.5 mrad, 14 cm, eta 0.15).

    References
    ----------
    Degnan (2002), doi:10.1016/S0264-3707(02)00045-5 (solar background of an altimeter).
    Hapke, B. (2012). Theory of Reflectance and Emittance Spectroscopy, 2nd ed., Cambridge
    University Press (radiance factor I/F). doi:10.1017/CBO9781139025683
    """
    r = as_float_array(radiance_factor)
    r = np.where(np.isfinite(r) & (r > 0.0), r, 0.0)
    dl = check_value("filter_bandwidth_nm", filter_bandwidth_nm, lo=0.0)
    a_r = check_value("receiver_area_m2", receiver_area_m2, lo=0.0)
    fov = check_value("fov_rad", fov_rad, lo=0.0)
    eta = check_value("optics_efficiency", optics_efficiency, lo=0.0, hi=1.0)
    eta_q = check_value("quantum_efficiency", quantum_efficiency, lo=0.0, hi=1.0)
    f_sun = solar_spectral_irradiance_w_m2_nm(wavelength_nm, solar_distance_au)
    omega = np.pi * fov * fov / 4.0
    p_b = r * f_sun / np.pi * dl * a_r * omega * eta
    return eta_q * p_b / photon_energy_j(as_float_array(wavelength_nm) * 1e-9)


def lambert_max_range_m(*, pulse_energy_j, optics_efficiency, quantum_efficiency, albedo,
                        receiver_area_m2, wavelength_m, required_pe):
    """Closed-form maximum range, Lambert target at normal incidence.

    R_max = sqrt(E_t eta eta_q rho A_r / (pi h nu N_req)).

    Parameters
    ----------
    pulse_energy_j, optics_efficiency, quantum_efficiency, receiver_area_m2, wavelength_m : float
        E_t [J], eta (transmit x receive) [-], eta_q [-], A_r [m^2], wavelength [m].
    albedo, required_pe : (...) float
        Normal albedo rho [-]; N_req, the signal meeting the detection target [pe].

    Returns
    -------
    (...) float64
        R_max [m].

    References
    ----------
    Gardner (1992), doi:10.1109/36.175341
    """
    n_req = check_value("required_pe", required_pe, lo=0.0, lo_open=True)
    n_at_1m = target_signal_pe(range_m=1.0, reflectance=albedo, pulse_energy_j=pulse_energy_j,
                               optics_efficiency=optics_efficiency,
                               quantum_efficiency=quantum_efficiency,
                               receiver_area_m2=receiver_area_m2, wavelength_m=wavelength_m)
    return np.sqrt(n_at_1m / n_req)


def max_range_m(*, pulse_energy_j, optics_efficiency, quantum_efficiency, reflectance,
                receiver_area_m2, wavelength_m,
                detection_probability: Callable[[float], float], p_detect_target=0.9,
                range_bracket_m=(1.0, 1.0e8), atmospheric_transmission=1.0) -> float:
    """Range at which the detection probability of a flat target falls to a target value.

    Solves P_d(N_s(R)) = target with Brent's method on log R, where N_s(R) is
    :func:`target_signal_pe` (any reflectance factor, i.e. any photometric function and
    incidence) and ``detection_probability`` any detector model mapping the expected total
    signal [pe] to P_d (it must be non-decreasing in the signal).

    Parameters
    ----------
    pulse_energy_j, optics_efficiency, quantum_efficiency, receiver_area_m2, wavelength_m : float
        Link budget (see :func:`target_signal_pe`); also ``atmospheric_transmission``.
    reflectance : float
        Reflectance factor pi f_r cos(e) of the target [-].
    detection_probability : callable
        ``p = detection_probability(signal_pe)``.
    p_detect_target : float
        Target P_d in (0, 1).
    range_bracket_m : (float, float)
        Search interval [m]; ValueError if the target is not crossed inside it.

    Returns
    -------
    float
        R_max [m].

    References
    ----------
    Brent, R. P. (1973). Algorithms for Minimization without Derivatives, Prentice-Hall, ch. 4.
    Gardner (1992), doi:10.1109/36.175341
    """
    target = float(check_value("p_detect_target", p_detect_target, lo=0.0, hi=1.0, lo_open=True))
    lo, hi = (float(v) for v in range_bracket_m)
    if not 0.0 < lo < hi:
        raise ValueError(f"range_bracket_m={range_bracket_m!r}; allowed 0 < lo < hi")

    def f(log_r: float) -> float:
        n = target_signal_pe(range_m=np.exp(log_r), reflectance=reflectance,
                             pulse_energy_j=pulse_energy_j, optics_efficiency=optics_efficiency,
                             quantum_efficiency=quantum_efficiency,
                             receiver_area_m2=receiver_area_m2, wavelength_m=wavelength_m,
                             atmospheric_transmission=atmospheric_transmission)
        return float(detection_probability(float(n))) - target

    f_lo, f_hi = f(np.log(lo)), f(np.log(hi))
    if not (f_lo > 0.0 > f_hi):
        raise ValueError(f"p_detect_target={target!r} is not crossed in range_bracket_m="
                         f"{range_bracket_m!r} (P_d - target = {f_lo:.3g} .. {f_hi:.3g})")
    return float(np.exp(brentq(f, np.log(lo), np.log(hi), xtol=1e-14, rtol=1e-15)))
