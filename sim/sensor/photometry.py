"""Slope-dependent (photometric) reflectance of the lunar surface.

Each model is a plain function of arrays returning the BRDF ``f_r`` [1/sr] for incidence
``i``, emission ``e`` and phase ``g`` [rad]; :func:`brdf` dispatches by name
(:data:`MODELS`, scene key ``surface.photometry``).

Normalisation (the dataset contract relies on it): ``albedo`` is the NORMAL ALBEDO, the
radiance factor ``I/F = pi f_r cos(i)`` at ``i = e = g = 0``; every model satisfies
``pi f_r(0, 0, 0) = albedo`` (Lambert ``A / pi``; Lommel-Seeliger ``(2A/pi) / (cos i +
cos e)``; lunar-Lambert ``(A/pi) [2L / (cos i + cos e) + 1 - L]``; Hapke with the
single-scattering albedo ``w`` solved from ``albedo`` by
:func:`hapke_w_from_normal_albedo`). Where ``cos i <= 0`` or ``cos e <= 0`` (to 1e-12)
every model returns 0.

Derived quantities: :func:`reflectance_factor` ``= pi f_r cos(e)`` (the dataset's
``reflectance`` column, 1.0 for a white Lambert surface at normal incidence, and the factor
in the link budget ``E_r ~ f_r cos(e) A_r / R^2``) and :func:`radiance_factor_i_over_f`
``= pi f_r cos(i)`` (solar background).

References
----------
Lambert, J. H. (1760). Photometria. Augsburg.
McEwen, A. S. (1996). A precise lunar photometric function. Lunar Planet. Sci. XXVII, 841.
Hapke, B. (1984). Bidirectional reflectance spectroscopy 3. Correction for macroscopic
roughness. Icarus 59, 41-59. doi:10.1016/0019-1035(84)90054-X
Hapke, B. (2002). Bidirectional reflectance spectroscopy 5. The coherent backscatter
opposition effect and anisotropic scattering. Icarus 157, 523-534.
doi:10.1006/icar.2002.6853
Hapke, B. (2008). Bidirectional reflectance spectroscopy 6. Effects of porosity. Icarus
195, 918-926. doi:10.1016/j.icarus.2008.01.003
Hapke, B. (2012). Theory of Reflectance and Emittance Spectroscopy, 2nd ed. Cambridge
University Press. doi:10.1017/CBO9781139025683
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache, partial

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.special import xlogy

__all__ = [
    "MODELS", "HapkeParams", "HAPKE_LUNAR", "lambert", "lommel_seeliger", "lunar_lambert",
    "lunar_lambert_l", "hapke", "hapke_brdf_from_w", "hapke_h_function", "hapke_phase_function",
    "hapke_roughness", "hapke_normal_albedo", "hapke_w_from_normal_albedo", "brdf",
    "reflectance_factor", "reflectance_from_brdf", "radiance_factor_i_over_f", "monostatic_angles", "bistatic_angles",
]

MODELS = ("lambert", "lommel_seeliger", "lunar_lambert", "hapke")
_COS_EPS = 1e-12  # cos(pi/2) = 6e-17: treat as the horizon
_f64 = partial(np.asarray, dtype=np.float64)


def _prepare(incidence_rad, emission_rad, phase_rad, albedo, *, name: str = "albedo"):
    i, e, g, a = np.broadcast_arrays(*map(_f64, (incidence_rad, emission_rad, phase_rad, albedo)))
    if np.any(~np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"{name} must be finite and >= 0, got {albedo!r}")
    mu0, mu = np.cos(i), np.cos(e)
    lit = (mu0 > _COS_EPS) & (mu > _COS_EPS)
    return i, e, g, a, mu0, mu, lit


def _out(x):  # 0-d arrays back to Python floats
    return x if x.ndim else float(x)


def lambert(*, incidence_rad, emission_rad, phase_rad, albedo):
    """Lambert BRDF ``f_r = A / pi``.

    Parameters
    ----------
    incidence_rad, emission_rad, phase_rad, albedo : (...) float
        Angles ``i, e, g`` [rad] and normal albedo ``A`` [-], broadcast together.

    Returns
    -------
    (...) float64
        BRDF [1/sr]; 0 where ``cos i <= 0`` or ``cos e <= 0``.

    References
    ----------
    Lambert (1760), Photometria.
    """
    _, _, _, a, _, _, lit = _prepare(incidence_rad, emission_rad, phase_rad, albedo)
    return _out(np.where(lit, a / np.pi, 0.0))


def lommel_seeliger(*, incidence_rad, emission_rad, phase_rad, albedo):
    """Lommel-Seeliger BRDF ``f_r = (2 A / pi) / (cos i + cos e)``.

    Equivalent to the single-scattering law ``(w / 4 pi) / (cos i + cos e)`` with normal
    albedo ``A = w / 8`` (isotropic scatterers, no opposition effect).

    Parameters
    ----------
    incidence_rad, emission_rad, phase_rad, albedo : (...) float
        Angles ``i, e, g`` [rad] and normal albedo ``A`` [-], broadcast together.

    Returns
    -------
    (...) float64
        BRDF [1/sr]; 0 where ``cos i <= 0`` or ``cos e <= 0``.

    References
    ----------
    Hapke (2012), ch. 8 (Lommel-Seeliger law), doi:10.1017/CBO9781139025683.
    """
    _, _, _, a, mu0, mu, lit = _prepare(incidence_rad, emission_rad, phase_rad, albedo)
    s = np.where(lit, mu0 + mu, 1.0)
    return _out(np.where(lit, (2.0 * a / np.pi) / s, 0.0))


def lunar_lambert_l(phase_rad):
    """McEwen (1996) weight ``L(g) = 1 - 0.019 g + 2.42e-4 g^2 - 1.46e-6 g^3`` (g in deg).

    ``phase_rad`` (...) float [rad] -> (...) float64 ``L`` [-], 1 at zero phase, clipped to
    [0, 1] (the cubic is negative beyond g ~ 104 deg, outside its fitted range).
    """
    gd = np.degrees(np.abs(np.asarray(phase_rad, dtype=np.float64)))
    return np.clip(1.0 - 0.019 * gd + 2.42e-4 * gd**2 - 1.46e-6 * gd**3, 0.0, 1.0)


def lunar_lambert(*, incidence_rad, emission_rad, phase_rad, albedo):
    """Lunar-Lambert BRDF ``f_r = (A / pi) [2 L(g) / (cos i + cos e) + 1 - L(g)]``.

    Gives ``I/F = A [2 L cos i / (cos i + cos e) + (1 - L) cos i]`` (McEwen 1996). At zero
    phase ``L = 1``: the monostatic reflectance factor ``pi f_r cos e`` is ``A`` whatever the
    slope (LOLA's flat zero-phase behaviour).

    Parameters
    ----------
    incidence_rad, emission_rad, phase_rad, albedo : (...) float
        Angles ``i, e, g`` [rad] and normal albedo ``A`` [-], broadcast together.

    Returns
    -------
    (...) float64
        BRDF [1/sr]; 0 where ``cos i <= 0`` or ``cos e <= 0``.

    References
    ----------
    McEwen (1996), Lunar Planet. Sci. XXVII, 841.
    """
    _, _, g, a, mu0, mu, lit = _prepare(incidence_rad, emission_rad, phase_rad, albedo)
    L, s = lunar_lambert_l(g), np.where(lit, mu0 + mu, 1.0)
    return _out(np.where(lit, (a / np.pi) * (2.0 * L / s + (1.0 - L)), 0.0))


@dataclass(frozen=True)
class HapkeParams:
    """Hapke model parameters except the single-scattering albedo (solved from the albedo).

    Defaults are representative lunar values, illustrative only: the cited papers give
    per-region values that vary with terrain and wavelength (check before a quantitative
    study). Porosity is off (``K = 1``, Hapke 2008).

    Attributes
    ----------
    b, c : float
        Two-term Henyey-Greenstein lobe width ``0 <= b < 1`` and partition ``-1 <= c <= 1``
        (``c > 0`` backscattering). Default ``b = 0.21`` (lunar b ~ 0.2-0.3, Sato et al.
        2014) and ``c = 0.62`` from Hapke's (2012b) hockey stick ``c = 3.29 exp(-17.4 b^2)
        - 0.908``.
    b_s0, h_s : float
        Shadow-hiding opposition amplitude ``>= 0`` and width ``> 0``; default 1.0 and 0.07
        (the usual lunar width).
    b_c0, h_c : float
        Coherent-backscatter amplitude ``>= 0`` and width ``> 0``; default 0.08 and 0.025:
        amplitude ~8 %, width ~1-2 deg from LROC WAC (Velikodsky et al. 2016).
    theta_bar_rad : float
        Macroscopic mean slope ``0 <= theta_bar < pi/2`` [rad]; default 23.657 deg, the
        value Sato et al. (2014) held fixed.
    porosity_k : float
        Porosity factor ``K >= 1``; default 1.

    References
    ----------
    Sato, H. et al. (2014). Resolved Hapke parameter maps of the Moon. J. Geophys. Res.
    Planets 119, 1775-1805. doi:10.1002/2013JE004580
    Hapke, B. (2012b). Bidirectional reflectance spectroscopy 7: The single particle phase
    function hockey stick relation. Icarus 221, 1079-1083.
    Velikodsky, Yu. I. et al. (2016). Opposition effect of the Moon from LROC WAC data.
    Icarus. doi:10.1016/j.icarus.2016.04.005
    """

    b: float = 0.21
    c: float = 0.62
    b_s0: float = 1.0
    h_s: float = 0.07
    b_c0: float = 0.08
    h_c: float = 0.025
    theta_bar_rad: float = float(np.radians(23.657))
    porosity_k: float = 1.0

    def __post_init__(self) -> None:
        checks = {
            "b": (0.0 <= self.b < 1.0, "0 <= b < 1"), "c": (-1.0 <= self.c <= 1.0, "-1 <= c <= 1"),
            "b_s0": (self.b_s0 >= 0.0, ">= 0"), "h_s": (self.h_s > 0.0, "> 0"),
            "b_c0": (self.b_c0 >= 0.0, ">= 0"), "h_c": (self.h_c > 0.0, "> 0"),
            "theta_bar_rad": (0.0 <= self.theta_bar_rad < 0.5 * np.pi, "0 <= theta_bar_rad < pi/2"),
            "porosity_k": (self.porosity_k >= 1.0, ">= 1"),
        }
        for name, (ok, allowed) in checks.items():
            value = getattr(self, name)
            if not (np.isfinite(value) and ok):
                raise ValueError(f"HapkeParams.{name} must be {allowed}, got {value!r}")


HAPKE_LUNAR = HapkeParams()


def hapke_h_function(x, w):
    """Ambartsumian-Chandrasekhar H-function, Hapke's (2002) approximation (< 1 % error).

    ``H(x) = 1 / (1 - w x [r0 + (1 - 2 r0 x) / 2 ln((1 + x) / x)])``,
    ``r0 = (1 - gamma) / (1 + gamma)``, ``gamma = sqrt(1 - w)``.

    Parameters
    ----------
    x, w : (...) float
        Direction cosine ``>= 0`` and single-scattering albedo ``0 <= w <= 1`` [-].

    Returns
    -------
    (...) float64

    References
    ----------
    Hapke (2002), doi:10.1006/icar.2002.6853.
    """
    x, w = np.asarray(x, dtype=np.float64), np.asarray(w, dtype=np.float64)
    gamma = np.sqrt(np.clip(1.0 - w, 0.0, 1.0))
    r0 = (1.0 - gamma) / (1.0 + gamma)
    x_ln = x * np.log1p(x) - xlogy(x, x)  # x ln((1 + x) / x), 0 at x = 0
    return 1.0 / (1.0 - w * (r0 * x + 0.5 * (1.0 - 2.0 * r0 * x) * x_ln))


def hapke_phase_function(phase_rad, *, b: float, c: float):
    """Two-term Henyey-Greenstein particle phase function (Hapke 2012 convention).

    ``p(g) = (1 + c)/2 (1 - b^2) / (1 - 2 b cos g + b^2)^1.5
    + (1 - c)/2 (1 - b^2) / (1 + 2 b cos g + b^2)^1.5``; ``c > 0`` favours backscatter,
    ``p = 1`` for ``b = 0`` (isotropic). Normalised: its mean over the sphere is 1.

    Parameters
    ----------
    phase_rad : (...) float
        Phase angle [rad].
    b, c : float
        Lobe width and back/forward partition [-].

    Returns
    -------
    (...) float64

    References
    ----------
    Hapke (2012), Theory of Reflectance and Emittance Spectroscopy, ch. 6.
    """
    cg, b2 = np.cos(np.asarray(phase_rad, dtype=np.float64)), b * b
    back, fwd = (1.0 - b2) / (1.0 - 2.0 * b * cg + b2) ** 1.5, (1.0 - b2) / (1.0 + 2.0 * b * cg + b2) ** 1.5
    return 0.5 * (1.0 + c) * back + 0.5 * (1.0 - c) * fwd


def _shoe(g, params: HapkeParams):
    return params.b_s0 / (1.0 + np.tan(0.5 * g) / params.h_s)


def _cboe(g, params: HapkeParams):
    x = np.tan(0.5 * np.abs(g)) / params.h_c
    safe = np.where(x > 0, x, 1.0)  # K(x) = 1 + (1 - exp(-x)) / x -> 2 at x = 0
    k = np.where(x > 0, 1.0 + (-np.expm1(-safe)) / safe, 2.0)
    return params.b_c0 * k / (2.0 * (1.0 + x) ** 2)


def hapke_roughness(*, incidence_rad, emission_rad, phase_rad, theta_bar_rad: float):
    """Hapke (1984) macroscopic-roughness shadowing factor and effective cosines.

    The relative azimuth ``psi`` follows from ``cos g = cos i cos e + sin i sin e cos psi``.
    With ``chi = 1 / sqrt(1 + pi tan^2 tb)``, ``E1(x) = exp(-(2/pi) cot tb cot x)``,
    ``E2(x) = exp(-(1/pi) cot^2 tb cot^2 x)`` and
    ``eta(x) = chi [cos x + sin x tan tb E2(x) / (2 - E1(x))]``, for ``i <= e``::

        D   = 2 - E1(e) - (psi/pi) E1(i)
        mu0e = chi [cos i + sin i tan tb (cos psi E2(e) + sin^2(psi/2) E2(i)) / D]
        mue  = chi [cos e + sin e tan tb (E2(e) - sin^2(psi/2) E2(i)) / D]
        S    = mue/eta(e) * cos i/eta(i) * chi / (1 - f + f chi cos i / eta(i))

    and the same with ``i`` and ``e`` swapped in the E-terms for ``e < i`` (the last
    denominator then uses ``cos e / eta(e)``); ``f(psi) = exp(-2 tan(psi / 2))``.
    ``theta_bar = 0`` gives ``S = 1``, ``mu0e = cos i``, ``mue = cos e``.

    Parameters
    ----------
    incidence_rad, emission_rad, phase_rad : (...) float
        Angles [rad]; meaningful where ``cos i > 0`` and ``cos e > 0``.
    theta_bar_rad : float
        Mean slope angle [rad], 0 <= theta_bar < pi/2.

    Returns
    -------
    s, mu0_eff, mu_eff : (...) float64
        Shadowing factor ``S`` [-] and the effective incidence / emission cosines.

    References
    ----------
    Hapke (1984), doi:10.1016/0019-1035(84)90054-X; Hapke (2012), ch. 12.
    """
    i, e, g = np.broadcast_arrays(*map(_f64, (incidence_rad, emission_rad, phase_rad)))
    i, e = np.abs(i), np.abs(e)
    ci, ce, si, se = np.cos(i), np.cos(e), np.sin(i), np.sin(e)
    if theta_bar_rad == 0.0:
        return np.ones_like(ci), ci, ce
    tan_tb = np.tan(float(theta_bar_rad))
    cot_tb, chi = 1.0 / tan_tb, 1.0 / np.sqrt(1.0 + np.pi * tan_tb**2)

    def e12(c, s):  # E1, E2 of x with cot x = c / s (both 0 at x = 0, where cot x -> inf)
        cot = c / np.where(s > 0, s, 1.0)
        ok = s > 0
        return (np.where(ok, np.exp(-(2.0 / np.pi) * cot_tb * cot), 0.0),
                np.where(ok, np.exp(-(1.0 / np.pi) * (cot_tb * cot) ** 2), 0.0))

    (e1i, e2i), (e1e, e2e) = e12(ci, si), e12(ce, se)
    sise = si * se
    cos_psi = np.clip(np.where(sise > 0, (np.cos(g) - ci * ce) / np.where(sise > 0, sise, 1), 1.0), -1, 1)
    psi, sin2_half = np.arccos(cos_psi), 0.5 * (1.0 - cos_psi)
    f = np.exp(-2.0 * np.tan(0.5 * np.minimum(psi, np.pi * (1 - 1e-15))))
    eta_i = chi * (ci + si * tan_tb * e2i / (2.0 - e1i))
    eta_e = chi * (ce + se * tan_tb * e2e / (2.0 - e1e))

    le = i <= e
    d1 = 2.0 - e1e - (psi / np.pi) * e1i  # i <= e
    mu0_1 = chi * (ci + si * tan_tb * (cos_psi * e2e + sin2_half * e2i) / d1)
    mu_1 = chi * (ce + se * tan_tb * (e2e - sin2_half * e2i) / d1)
    d2 = 2.0 - e1i - (psi / np.pi) * e1e  # e < i
    mu0_2 = chi * (ci + si * tan_tb * (e2i - sin2_half * e2e) / d2)
    mu_2 = chi * (ce + se * tan_tb * (cos_psi * e2i + sin2_half * e2e) / d2)
    mu0_eff, mu_eff = np.where(le, mu0_1, mu0_2), np.where(le, mu_1, mu_2)
    with np.errstate(divide="ignore", invalid="ignore"):
        tail = np.where(le, ci / eta_i, ce / eta_e)
        s = (mu_eff / eta_e) * (ci / eta_i) * chi / (1.0 - f + f * chi * tail)
    return s, mu0_eff, mu_eff


def _hapke_r(w, mu0e, mue, g, s, params: HapkeParams):
    """Hapke bidirectional reflectance r (= f_r cos i) [1/sr]."""
    k, p = params.porosity_k, hapke_phase_function(g, b=params.b, c=params.c)
    m = hapke_h_function(mu0e / k, w) * hapke_h_function(mue / k, w) - 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        geom = mu0e / (mu0e + mue)
    return k * (w / (4.0 * np.pi)) * geom * (p * (1.0 + _shoe(g, params)) + m) * (1.0 + _cboe(g, params)) * s


def hapke_brdf_from_w(*, incidence_rad, emission_rad, phase_rad, w, params: HapkeParams | None = None):
    """Hapke BRDF for a given single-scattering albedo ``w``.

    ``f_r = r / cos i`` with (Hapke 2012, ch. 12; IMSA multiple scattering)::

        r = K (w / 4 pi) mu0e / (mu0e + mue) [p(g) (1 + B_S(g)) + H(mu0e/K) H(mue/K) - 1]
            (1 + B_C(g)) S(i, e, g)

    ``B_S(g) = B_S0 / (1 + tan(g/2) / h_S)``; ``B_C(g) = B_C0 [1 + (1 - exp(-x)) / x] /
    (2 (1 + x)^2)``, ``x = tan(g/2) / h_C`` (Hapke 2002); ``S``, ``mu0e``, ``mue`` from
    :func:`hapke_roughness`; ``H`` from :func:`hapke_h_function`.

    Parameters
    ----------
    incidence_rad, emission_rad, phase_rad, w : (...) float
        Angles ``i, e, g`` [rad] and single-scattering albedo ``0 <= w <= 1`` [-].
    params : HapkeParams, optional
        Defaults to :data:`HAPKE_LUNAR`.

    Returns
    -------
    (...) float64
        BRDF [1/sr]; 0 where ``cos i <= 0`` or ``cos e <= 0``.

    References
    ----------
    Hapke (2002, 1984, 2008, 2012 ch. 9 and 12); see the module docstring.
    """
    params = HAPKE_LUNAR if params is None else params
    i, e, g, w, mu0, mu, lit = _prepare(incidence_rad, emission_rad, phase_rad, w, name="w")
    if np.any(w > 1):
        raise ValueError(f"w must be in [0, 1], got max {np.max(w)!r}")
    s, mu0e, mue = hapke_roughness(incidence_rad=np.where(lit, i, 0.0), emission_rad=np.where(lit, e, 0.0),
                                   phase_rad=g, theta_bar_rad=params.theta_bar_rad)
    r = _hapke_r(w, mu0e, mue, g, s, params)
    return _out(np.where(lit, r / np.where(lit, mu0, 1.0), 0.0))


def hapke_normal_albedo(w, params: HapkeParams | None = None):
    """Normal albedo ``pi f_r(0, 0, 0)`` of the Hapke model, closed form.

    At ``i = e = g = 0``: ``S = 1`` and ``mu0e = mue = chi(theta_bar)``, so
    ``A = K (w / 8) [p(0) (1 + B_S0) + H(chi/K)^2 - 1] (1 + B_C0)``, increasing in ``w``.

    Parameters
    ----------
    w : (...) float
        Single-scattering albedo [-].
    params : HapkeParams, optional

    Returns
    -------
    (...) float64
        Normal albedo [-].
    """
    params = HAPKE_LUNAR if params is None else params
    w, k = np.asarray(w, dtype=np.float64), params.porosity_k
    chi = 1.0 / np.sqrt(1.0 + np.pi * np.tan(params.theta_bar_rad) ** 2)
    p0, h = hapke_phase_function(0.0, b=params.b, c=params.c), hapke_h_function(chi / k, w)
    return k * (w / 8.0) * (p0 * (1.0 + params.b_s0) + h * h - 1.0) * (1.0 + params.b_c0)


@lru_cache(maxsize=64)
def _w_table(params: HapkeParams):
    gamma = np.linspace(0.0, 1.0, 4097)  # w = 1 - gamma^2: dense where H is steep
    a = hapke_normal_albedo(1.0 - gamma**2, params)
    order = np.argsort(a)
    return PchipInterpolator(a[order], gamma[order], extrapolate=False), float(a.max())


def hapke_w_from_normal_albedo(albedo, params: HapkeParams | None = None):
    """Single-scattering albedo ``w`` giving the normal albedo ``albedo`` (vectorised).

    Inverts :func:`hapke_normal_albedo` (monotone in ``w``): a cached 4097-point table in
    ``gamma = sqrt(1 - w)`` interpolated with a monotone PCHIP, then two Newton steps on the
    closed form, so ``hapke_normal_albedo(w) = albedo`` to ~1e-12.

    Parameters
    ----------
    albedo : (...) float
        Normal albedo, 0 <= albedo <= the model's value at ``w = 1`` [-].
    params : HapkeParams, optional

    Returns
    -------
    (...) float64
        ``w`` [-].
    """
    params = HAPKE_LUNAR if params is None else params
    a = np.asarray(albedo, dtype=np.float64)
    interp, a_max = _w_table(params)
    if np.any(~np.isfinite(a)) or np.any(a < 0) or np.any(a > a_max):
        raise ValueError(f"albedo must be in [0, {a_max:.4f}] for these Hapke parameters, got {albedo!r}")
    gamma = np.clip(interp(a), 0.0, 1.0)
    for _ in range(2):  # Newton polish in gamma, slope by central difference
        gp, gm = np.clip(gamma + 1e-7, 0.0, 1.0), np.clip(gamma - 1e-7, 0.0, 1.0)
        slope = (hapke_normal_albedo(1 - gp**2, params) - hapke_normal_albedo(1 - gm**2, params)) / (gp - gm)
        resid = hapke_normal_albedo(1 - gamma**2, params) - a
        gamma = np.clip(gamma - np.where(slope != 0, resid / np.where(slope != 0, slope, 1.0), 0.0), 0.0, 1.0)
    return _out(1.0 - gamma**2)


def hapke(*, incidence_rad, emission_rad, phase_rad, albedo, params: HapkeParams | None = None):
    """Hapke BRDF normalised to a given normal albedo.

    ``w = hapke_w_from_normal_albedo(albedo, params)``, then :func:`hapke_brdf_from_w`; so
    ``pi f_r(0, 0, 0) = albedo`` (the opposition surge is part of the normal albedo, as in
    LOLA's zero-phase albedo).

    Parameters
    ----------
    incidence_rad, emission_rad, phase_rad, albedo : (...) float
        Angles ``i, e, g`` [rad] and normal albedo [-], broadcast together.
    params : HapkeParams, optional
        Defaults to :data:`HAPKE_LUNAR`.

    Returns
    -------
    (...) float64
        BRDF [1/sr]; 0 where ``cos i <= 0`` or ``cos e <= 0``.

    References
    ----------
    Hapke (2002, 1984, 2012); see the module docstring.
    """
    params = HAPKE_LUNAR if params is None else params
    w = hapke_w_from_normal_albedo(albedo, params)
    return hapke_brdf_from_w(incidence_rad=incidence_rad, emission_rad=emission_rad, phase_rad=phase_rad, w=w,
                             params=params)


def brdf(model: str, *, incidence_rad, emission_rad, phase_rad, albedo, hapke_params=None):
    """BRDF [1/sr] of the photometric model named ``model``, one of :data:`MODELS`.

    Parameters
    ----------
    model : {"lambert", "lommel_seeliger", "lunar_lambert", "hapke"}
    incidence_rad, emission_rad, phase_rad, albedo : (...) float
        Angles ``i, e, g`` [rad] and normal albedo [-], broadcast together.
    hapke_params : HapkeParams, optional
        Used by ``"hapke"`` only (default :data:`HAPKE_LUNAR`).

    Returns
    -------
    (...) float64
        BRDF [1/sr]; 0 where ``cos i <= 0`` or ``cos e <= 0``.
    """
    kw = dict(incidence_rad=incidence_rad, emission_rad=emission_rad, phase_rad=phase_rad, albedo=albedo)
    if model == "hapke":
        return hapke(**kw, params=hapke_params)
    laws = {"lambert": lambert, "lommel_seeliger": lommel_seeliger, "lunar_lambert": lunar_lambert}
    if model not in laws:
        raise ValueError(f"photometry model must be one of {MODELS}, got {model!r}")
    return laws[model](**kw)


def _pi_f_cos(model, angle_rad, **kw):
    return reflectance_from_brdf(brdf(model, **kw), emission_rad=angle_rad)


def reflectance_from_brdf(brdf_sr, *, emission_rad):
    """``pi f_r cos(e)`` from an already evaluated BRDF: the same values, bit for bit, as
    :func:`reflectance_factor` with the arguments that gave ``brdf_sr`` (one model evaluation
    instead of two where both are needed).

    Parameters
    ----------
    brdf_sr : (...) float
        BRDF [1/sr] (:func:`brdf`).
    emission_rad : (...) float
        Emission angle [rad].

    Returns
    -------
    (...) float64
        Reflectance factor [-].
    """
    return _out(np.pi * np.asarray(brdf_sr) * np.maximum(np.cos(_f64(emission_rad)), 0.0))


def reflectance_factor(model: str, *, incidence_rad, emission_rad, phase_rad, albedo, hapke_params=None):
    """``pi f_r cos(e)``: the dataset ``reflectance`` (1.0 = white Lambert, normal incidence).

    It multiplies the link budget: ``E_r = E_t eta f_r cos(e) A_r / R^2`` (physics.md
    section 3) ``= E_t eta (reflectance / pi) A_r / R^2``. Arguments as :func:`brdf`.

    Returns
    -------
    (...) float64
        [-]; 0 where ``cos i <= 0`` or ``cos e <= 0``.
    """
    return _pi_f_cos(model, emission_rad, incidence_rad=incidence_rad, emission_rad=emission_rad,
                     phase_rad=phase_rad, albedo=albedo, hapke_params=hapke_params)


def radiance_factor_i_over_f(model, *, incidence_rad, emission_rad, phase_rad, albedo, hapke_params=None):
    """Radiance factor ``I/F = pi f_r cos(i)`` (solar background; ``= albedo`` at 0, 0, 0).

    Arguments as :func:`brdf`, with ``i`` measured from the Sun.

    Returns
    -------
    (...) float64
        [-]; 0 where ``cos i <= 0`` or ``cos e <= 0``.

    References
    ----------
    Hapke (2012), ch. 10 (radiance factor).
    """
    return _pi_f_cos(model, incidence_rad, incidence_rad=incidence_rad, emission_rad=emission_rad,
                     phase_rad=phase_rad, albedo=albedo, hapke_params=hapke_params)


def _angle_between(a, b):
    """Angle [rad] between vectors along the last axis, accurate near 0 and pi."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _vec3(x, name):
    v = np.asarray(x, dtype=np.float64)
    if v.shape[-1:] != (3,) or not np.all(np.isfinite(v)) or np.any(np.linalg.norm(v, axis=-1) == 0):
        raise ValueError(f"{name} must be finite non-zero vectors of shape (..., 3), got shape {v.shape}")
    return v


def monostatic_angles(*, ray_dir, normal):
    """Photometric angles for a monostatic lidar: ``i = e`` = angle(-ray, normal), ``g = 0``.

    Parameters
    ----------
    ray_dir : (..., 3) float
        Propagation direction of the ray (sensor to surface), any length.
    normal : (..., 3) float
        Surface normal (outward), any length; broadcast against ``ray_dir``.

    Returns
    -------
    incidence_rad, emission_rad, phase_rad : (...) float64
        [rad]; ``i > pi/2`` where the ray hits the back of a facet (BRDFs are then 0).
    """
    inc = _angle_between(-_vec3(ray_dir, "ray_dir"), _vec3(normal, "normal"))
    return inc, inc.copy(), np.zeros_like(inc)


def bistatic_angles(*, to_source, to_observer, normal):
    """Photometric angles for a source (Sun) and an observer.

    Parameters
    ----------
    to_source, to_observer, normal : (..., 3) float
        Directions from the surface point towards the source and the observer, and the
        outward surface normal; any length, broadcast together.

    Returns
    -------
    incidence_rad, emission_rad, phase_rad : (...) float64
        ``i`` = angle(source, normal), ``e`` = angle(observer, normal),
        ``g`` = angle(source, observer) [rad].
    """
    s, o, n = np.broadcast_arrays(_vec3(to_source, "to_source"), _vec3(to_observer, "to_observer"),
                                  _vec3(normal, "normal"))
    return _angle_between(s, n), _angle_between(o, n), _angle_between(s, o)
