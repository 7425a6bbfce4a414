"""Tests for sim.sensor.photometry: BRDF models, normalisation, slope dependence, Hapke physics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sim.sensor.photometry import (
    HAPKE_LUNAR,
    MODELS,
    HapkeParams,
    bistatic_angles,
    brdf,
    hapke,
    hapke_brdf_from_w,
    hapke_h_function,
    hapke_normal_albedo,
    hapke_roughness,
    hapke_w_from_normal_albedo,
    lambert,
    lommel_seeliger,
    lunar_lambert,
    lunar_lambert_l,
    monostatic_angles,
    radiance_factor_i_over_f,
    reflectance_factor,
)

D = math.radians
# (i, e, g) in degrees, each physically possible: |i - e| <= g <= i + e
TRIPLES = [(0.0, 0.0, 0.0), (30.0, 45.0, 20.0), (60.0, 10.0, 65.0), (20.0, 70.0, 85.0)]


def _call(fun, i, e, g, **kw):
    return fun(incidence_rad=D(i), emission_rad=D(e), phase_rad=D(g), **kw)


# ----------------------------------------------------------------------------- hand values


@pytest.mark.parametrize("i, e, g", TRIPLES)
def test_lambert_by_hand(i, e, g):
    assert _call(lambert, i, e, g, albedo=0.3) == pytest.approx(0.3 / math.pi, rel=1e-14)


def test_lommel_seeliger_by_hand():
    A = 0.25
    # (30, 45, 20): (2A/pi) / (cos30 + cos45) = 0.159155 / (0.866025 + 0.707107)
    expected = 0.5 / math.pi / (0.8660254 + 0.7071068)
    assert _call(lommel_seeliger, 30, 45, 20, albedo=A) == pytest.approx(expected, rel=1e-6)
    # (60, 10, 65): 0.1591549 / (0.5 + 0.9848078) = 0.1071889
    assert _call(lommel_seeliger, 60, 10, 65, albedo=A) == pytest.approx(0.1071889, rel=1e-6)
    # (20, 70, 85): 0.1591549 / (0.9396926 + 0.3420201) = 0.1241736
    assert _call(lommel_seeliger, 20, 70, 85, albedo=A) == pytest.approx(0.1241736, rel=1e-6)


def test_lunar_lambert_by_hand():
    A = 0.2
    # L(20) = 1 - 0.38 + 0.0968 - 0.01168 = 0.70512
    assert lunar_lambert_l(D(20)) == pytest.approx(0.70512, rel=1e-12)
    L = 0.70512
    expected = (A / math.pi) * (2 * L / (math.cos(D(30)) + math.cos(D(45))) + 1 - L)
    assert _call(lunar_lambert, 30, 45, 20, albedo=A) == pytest.approx(expected, rel=1e-12)
    # L(65) = 1 - 1.235 + 1.02245 - 0.40095 = 0.386500 (1.46e-6 * 274625 = 0.4009525)
    L = 1 - 0.019 * 65 + 2.42e-4 * 65**2 - 1.46e-6 * 65**3
    assert L == pytest.approx(0.3864975, abs=1e-7)
    expected = (A / math.pi) * (2 * L / (0.5 + math.cos(D(10))) + 1 - L)
    assert _call(lunar_lambert, 60, 10, 65, albedo=A) == pytest.approx(expected, rel=1e-12)
    # L(85) = 1 - 1.615 + 1.74845 - 0.8966225 = 0.2368275
    L = 0.2368275
    expected = (A / math.pi) * (2 * L / (math.cos(D(20)) + math.cos(D(70))) + 1 - L)
    assert _call(lunar_lambert, 20, 70, 85, albedo=A) == pytest.approx(expected, rel=1e-6)
    # the cubic goes negative beyond ~104 deg: clipped, the law becomes Lambert
    assert lunar_lambert_l(D(130)) == 0.0
    assert _call(lunar_lambert, 60, 75, 130, albedo=A) == pytest.approx(A / math.pi)


def _h_by_hand(x, w):
    g = math.sqrt(1 - w)
    r0 = (1 - g) / (1 + g)
    if x == 0:
        return 1.0
    return 1.0 / (1 - w * x * (r0 + (1 - 2 * r0 * x) / 2 * math.log((1 + x) / x)))


def _hapke_by_hand(i, e, g, w, P: HapkeParams):
    """Scalar Hapke (2012) BRDF written straight from the formulas (angles in degrees)."""
    i, e, g = D(i), D(e), D(g)
    mu0, mu = math.cos(i), math.cos(e)
    tb = P.theta_bar_rad
    if tb == 0:
        mu0e, mue, S = mu0, mu, 1.0
    else:
        chi = 1 / math.sqrt(1 + math.pi * math.tan(tb) ** 2)
        cot_tb = 1 / math.tan(tb)

        def E1(x):
            return 0.0 if x == 0 else math.exp(-2 / math.pi * cot_tb / math.tan(x))

        def E2(x):
            return 0.0 if x == 0 else math.exp(-1 / math.pi * cot_tb**2 / math.tan(x) ** 2)

        def eta(x):
            return chi * (math.cos(x) + math.sin(x) * math.tan(tb) * E2(x) / (2 - E1(x)))

        cpsi = 1.0 if i == 0 or e == 0 else (math.cos(g) - mu0 * mu) / (math.sin(i) * math.sin(e))
        cpsi = max(-1.0, min(1.0, cpsi))
        psi = math.acos(cpsi)
        s2 = math.sin(psi / 2) ** 2
        f = math.exp(-2 * math.tan(psi / 2))
        if i <= e:
            den = 2 - E1(e) - psi / math.pi * E1(i)
            mu0e = chi * (mu0 + math.sin(i) * math.tan(tb) * (cpsi * E2(e) + s2 * E2(i)) / den)
            mue = chi * (mu + math.sin(e) * math.tan(tb) * (E2(e) - s2 * E2(i)) / den)
            S = mue / eta(e) * mu0 / eta(i) * chi / (1 - f + f * chi * mu0 / eta(i))
        else:
            den = 2 - E1(i) - psi / math.pi * E1(e)
            mu0e = chi * (mu0 + math.sin(i) * math.tan(tb) * (E2(i) - s2 * E2(e)) / den)
            mue = chi * (mu + math.sin(e) * math.tan(tb) * (cpsi * E2(i) + s2 * E2(e)) / den)
            S = mue / eta(e) * mu0 / eta(i) * chi / (1 - f + f * chi * mu / eta(e))
    b, c = P.b, P.c
    p = (1 + c) / 2 * (1 - b * b) / (1 - 2 * b * math.cos(g) + b * b) ** 1.5 + (1 - c) / 2 * (1 - b * b) / (
        1 + 2 * b * math.cos(g) + b * b
    ) ** 1.5
    t = math.tan(g / 2)
    Bs = P.b_s0 / (1 + t / P.h_s)
    x = t / P.h_c
    Bc = P.b_c0 * (2.0 if x == 0 else 1 + (1 - math.exp(-x)) / x) / (2 * (1 + x) ** 2)
    K = P.porosity_k
    M = _h_by_hand(mu0e / K, w) * _h_by_hand(mue / K, w) - 1
    r = K * w / (4 * math.pi) * mu0e / (mu0e + mue) * (p * (1 + Bs) + M) * (1 + Bc) * S
    return r / mu0


@pytest.mark.parametrize("i, e, g", TRIPLES + [(40.0, 20.0, 50.0), (30.0, 60.0, 30.0)])
@pytest.mark.parametrize("rough", [False, True])
def test_hapke_by_hand(i, e, g, rough):
    P = HAPKE_LUNAR if rough else replace(HAPKE_LUNAR, theta_bar_rad=0.0)
    w = 0.55
    expected = _hapke_by_hand(i, e, g, w, P)
    assert _call(hapke_brdf_from_w, i, e, g, w=w, params=P) == pytest.approx(expected, rel=1e-12)


def test_hapke_smooth_isotropic_reduces_to_chandrasekhar_form():
    # b = 0, no opposition, no roughness: f_r = (w / 4 pi) H(mu0) H(mu) / (mu0 + mu).
    P = HapkeParams(b=0.0, c=0.0, b_s0=0.0, b_c0=0.0, theta_bar_rad=0.0)
    w, mu0, mu = 0.4, math.cos(D(30)), math.cos(D(45))
    expected = w / (4 * math.pi) * _h_by_hand(mu0, w) * _h_by_hand(mu, w) / (mu0 + mu)
    assert _call(hapke_brdf_from_w, 30, 45, 20, w=w, params=P) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(
    "w, mu, h_exact",
    [(1.0, 1.0, 2.9078), (1.0, 0.05, 1.1368), (0.9, 0.5, 1.556), (0.7, 0.3, 1.23643), (0.5, 1.0, 1.25128)],
)
def test_h_function_within_one_percent_of_chandrasekhar_table(w, mu, h_exact):
    # Exact H values: Chandrasekhar (1960), Radiative Transfer, Table XI (isotropic scattering).
    assert hapke_h_function(mu, w) == pytest.approx(h_exact, rel=0.01)
    assert hapke_h_function(0.0, w) == 1.0


# ----------------------------------------------------------------------------- normalisation


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("albedo", [0.0, 0.05, 0.15, 0.3, 0.45])
def test_normal_albedo_normalisation(model, albedo):
    f = brdf(model, incidence_rad=0.0, emission_rad=0.0, phase_rad=0.0, albedo=albedo)
    assert math.pi * f == pytest.approx(albedo, abs=1e-6)
    zero = dict(incidence_rad=0.0, emission_rad=0.0, phase_rad=0.0)
    assert radiance_factor_i_over_f(model, **zero, albedo=albedo) == pytest.approx(albedo, abs=1e-6)


@pytest.mark.parametrize(
    "params",
    [
        HAPKE_LUNAR,
        HapkeParams(theta_bar_rad=0.0),
        HapkeParams(porosity_k=1.3, b_c0=0.5, h_c=0.01),
        HapkeParams(b=0.5, c=-0.3, b_s0=2.0),
    ],
)
def test_hapke_w_solution_reproduces_albedo(params):
    a = np.array([0.0, 0.02, 0.1, 0.2, 0.3, 0.4, 0.6])
    w = hapke_w_from_normal_albedo(a, params)
    assert np.all(np.diff(w) > 0) and np.all((0 <= w) & (w <= 1))
    np.testing.assert_allclose(hapke_normal_albedo(w, params), a, atol=1e-9)
    f0 = hapke(incidence_rad=np.zeros_like(a), emission_rad=0.0, phase_rad=0.0, albedo=a, params=params)
    np.testing.assert_allclose(np.pi * f0, a, atol=1e-6)
    # closed form for the normal albedo at zero angles (S = 1, mu0e = mue = chi)
    chi = 1 / math.sqrt(1 + math.pi * math.tan(params.theta_bar_rad) ** 2)
    b, c, K = params.b, params.c, params.porosity_k
    p0 = (1 + c) / 2 * (1 + b) / (1 - b) ** 2 + (1 - c) / 2 * (1 - b) / (1 + b) ** 2
    ww = 0.5
    by_hand = K * ww / 8 * (p0 * (1 + params.b_s0) + _h_by_hand(chi / K, ww) ** 2 - 1) * (1 + params.b_c0)
    assert hapke_normal_albedo(ww, params) == pytest.approx(by_hand, rel=1e-12)


def test_hapke_albedo_out_of_range_raises():
    with pytest.raises(ValueError, match="albedo"):
        hapke_w_from_normal_albedo(5.0)
    with pytest.raises(ValueError, match="albedo"):
        hapke(incidence_rad=0.0, emission_rad=0.0, phase_rad=0.0, albedo=-0.1)


# ----------------------------------------------------------------------------- slope dependence


def test_monostatic_lambert_falls_as_cos_and_lunar_lambert_is_flat():
    th = np.radians([0.0, 30.0, 60.0])
    g = np.zeros(3)
    lam = reflectance_factor("lambert", incidence_rad=th, emission_rad=th, phase_rad=g, albedo=0.3)
    np.testing.assert_allclose(lam, 0.3 * np.cos(th), rtol=1e-14)
    assert lam[1] / lam[0] - 1 == pytest.approx(-0.134, abs=1e-3)  # -13 % at 30 deg
    assert lam[2] / lam[0] - 1 == pytest.approx(-0.5, abs=1e-12)  # -50 % at 60 deg
    ll = reflectance_factor("lunar_lambert", incidence_rad=th, emission_rad=th, phase_rad=g, albedo=0.3)
    np.testing.assert_allclose(ll, 0.3, rtol=1e-14)
    ls = reflectance_factor("lommel_seeliger", incidence_rad=th, emission_rad=th, phase_rad=g, albedo=0.3)
    np.testing.assert_allclose(ls, 0.3, rtol=1e-14)


def test_reflectance_and_radiance_factor_definitions():
    for model in MODELS:
        for i, e, g in TRIPLES[1:]:
            f = _call(lambda **kw: brdf(model, **kw), i, e, g, albedo=0.2)
            assert _call(lambda **kw: reflectance_factor(model, **kw), i, e, g, albedo=0.2) == pytest.approx(
                math.pi * f * math.cos(D(e)), rel=1e-12
            )
            assert _call(lambda **kw: radiance_factor_i_over_f(model, **kw), i, e, g, albedo=0.2) == pytest.approx(
                math.pi * f * math.cos(D(i)), rel=1e-12
            )


@pytest.mark.parametrize("model", MODELS)
def test_zero_below_horizon(model):
    i = np.radians([95.0, 30.0, 120.0, 90.0])
    e = np.radians([30.0, 91.0, 100.0, 0.0])
    g = np.radians([60.0, 70.0, 40.0, 90.0])
    f = brdf(model, incidence_rad=i, emission_rad=e, phase_rad=g, albedo=0.3)
    np.testing.assert_array_equal(f, 0.0)


def test_dispatch_and_unknown_model():
    kw = dict(incidence_rad=D(30), emission_rad=D(45), phase_rad=D(20), albedo=0.3)
    assert brdf("lambert", **kw) == lambert(**kw)
    assert brdf("lommel_seeliger", **kw) == lommel_seeliger(**kw)
    assert brdf("lunar_lambert", **kw) == lunar_lambert(**kw)
    assert brdf("hapke", **kw) == hapke(**kw)
    assert set(MODELS) == {"lambert", "lommel_seeliger", "lunar_lambert", "hapke"}
    with pytest.raises(ValueError) as err:
        brdf("minnaert", **kw)
    for name in MODELS:
        assert name in str(err.value)
    assert "minnaert" in str(err.value)


def test_broadcasting_and_shapes():
    i = np.radians(np.linspace(0, 80, 12)).reshape(3, 4)
    for model in MODELS:
        f = brdf(model, incidence_rad=i, emission_rad=i, phase_rad=0.0, albedo=np.full((3, 4), 0.2))
        assert f.shape == (3, 4) and f.dtype == np.float64
    assert isinstance(brdf("hapke", incidence_rad=0.1, emission_rad=0.1, phase_rad=0.0, albedo=0.2), float)


# ----------------------------------------------------------------------------- Hapke physics


def test_hapke_reciprocity_without_roughness():
    P = replace(HAPKE_LUNAR, theta_bar_rad=0.0)
    rng = np.random.default_rng(0)
    i = rng.uniform(0, D(85), 200)
    e = rng.uniform(0, D(85), 200)
    g = rng.uniform(np.abs(i - e), i + e)
    f1 = hapke(incidence_rad=i, emission_rad=e, phase_rad=g, albedo=0.25, params=P)
    f2 = hapke(incidence_rad=e, emission_rad=i, phase_rad=g, albedo=0.25, params=P)
    np.testing.assert_allclose(f1, f2, rtol=1e-12)


def test_hapke_opposition_surge():
    kw = dict(incidence_rad=D(30), emission_rad=D(30), albedo=0.3)
    f0 = hapke(phase_rad=0.0, **kw)
    f5 = hapke(phase_rad=D(5), **kw)
    assert f0 > 1.1 * f5
    # without the opposition terms the same step in g changes f_r by < 3 % (phase function only)
    P = replace(HAPKE_LUNAR, b_s0=0.0, b_c0=0.0)
    g0 = hapke(phase_rad=0.0, params=P, **kw)
    g5 = hapke(phase_rad=D(5), params=P, **kw)
    assert abs(g0 / g5 - 1) < 0.03


def test_hapke_monostatic_nearly_flat_with_slope():
    # At g = 0 with i = e, roughness does not shadow (S = 1) and I/F stays near the albedo:
    # LOLA's flat zero-phase behaviour, unlike Lambert's cos(i).
    th = np.radians([0.0, 30.0, 60.0])
    r = reflectance_factor("hapke", incidence_rad=th, emission_rad=th, phase_rad=0.0, albedo=0.3)
    assert r[0] == pytest.approx(0.3, abs=1e-6)
    assert np.all(np.abs(r / 0.3 - 1) < 0.05)


def test_roughness_special_cases():
    tb = HAPKE_LUNAR.theta_bar_rad
    chi = 1 / math.sqrt(1 + math.pi * math.tan(tb) ** 2)
    th = np.radians([10.0, 40.0, 70.0])
    s, mu0e, mue = hapke_roughness(incidence_rad=th, emission_rad=th, phase_rad=0.0, theta_bar_rad=tb)
    np.testing.assert_allclose(s, 1.0, rtol=1e-12)  # no visible shadows at opposition
    np.testing.assert_allclose(mu0e, mue, rtol=1e-12)
    s, mu0e, mue = hapke_roughness(incidence_rad=0.0, emission_rad=0.0, phase_rad=0.0, theta_bar_rad=tb)
    assert s == pytest.approx(1.0) and mu0e == pytest.approx(chi) and mue == pytest.approx(chi)
    g = np.radians([60, 40, 60])
    s, mu0e, mue = hapke_roughness(incidence_rad=th, emission_rad=th[::-1], phase_rad=g, theta_bar_rad=0.0)
    np.testing.assert_array_equal(s, 1.0)
    np.testing.assert_allclose(mu0e, np.cos(th))
    # roughness darkens oblique bistatic geometry
    s, _, _ = hapke_roughness(incidence_rad=D(70), emission_rad=D(10), phase_rad=D(75), theta_bar_rad=tb)
    assert s < 1.0


def _rho_dh(fun, inc, nmu=96, nphi=192):
    """Directional-hemispherical reflectance: integral of f_r cos(e) over the hemisphere."""
    x, wx = np.polynomial.legendre.leggauss(nmu)
    mu = 0.5 * (x + 1)
    wmu = 0.5 * wx
    phi = (np.arange(nphi) + 0.5) * 2 * np.pi / nphi
    MU, PHI = np.meshgrid(mu, phi, indexing="ij")
    e = np.arccos(MU)
    cg = math.cos(inc) * MU + math.sin(inc) * np.sin(e) * np.cos(PHI)
    g = np.arccos(np.clip(cg, -1, 1))
    f = fun(np.full_like(e, inc), e, g)
    return float(np.sum(f * MU * wmu[:, None]) * 2 * np.pi / nphi)


def test_integrator_on_lommel_seeliger_closed_form():
    # integral of (2A/pi)/(mu0 + mu) mu dOmega = 4A [1 - mu0 ln((1 + mu0)/mu0)]
    A = 0.3
    for inc in np.radians([0.0, 30.0, 60.0, 80.0]):
        mu0 = math.cos(inc)
        got = _rho_dh(lambda i, e, g: lommel_seeliger(incidence_rad=i, emission_rad=e, phase_rad=g, albedo=A), inc)
        assert got == pytest.approx(4 * A * (1 - mu0 * math.log((1 + mu0) / mu0)), rel=1e-6)
    got = _rho_dh(lambda i, e, g: lambert(incidence_rad=i, emission_rad=e, phase_rad=g, albedo=A), D(40))
    assert got == pytest.approx(A, rel=1e-9)


@pytest.mark.parametrize("w", [0.3, 0.9, 0.99])
def test_hapke_energy_conservation(w):
    for inc in np.radians([0.0, 45.0, 80.0]):
        r = _rho_dh(lambda i, e, g: hapke_brdf_from_w(incidence_rad=i, emission_rad=e, phase_rad=g, w=w), inc)
        assert 0.0 < r < 1.0


@pytest.mark.parametrize("w", [0.5, 0.9, 0.99])
def test_hapke_isotropic_albedo_matches_chandrasekhar(w):
    # Isotropic scatterers, no opposition/roughness: r_h(mu0) = 1 - sqrt(1 - w) H(mu0)
    # (exact H); the 2002 H approximation keeps it within ~2 %.
    P = HapkeParams(b=0.0, c=0.0, b_s0=0.0, b_c0=0.0, theta_bar_rad=0.0)
    for inc in np.radians([0.0, 60.0]):
        r = _rho_dh(lambda i, e, g: hapke_brdf_from_w(incidence_rad=i, emission_rad=e, phase_rad=g, w=w, params=P), inc)
        expected = 1 - math.sqrt(1 - w) * _h_by_hand(math.cos(inc), w)
        assert r == pytest.approx(expected, abs=0.02)


def test_hapke_params_validation():
    for kw, name in [(dict(b=1.0), "b"), (dict(c=1.5), "c"), (dict(h_s=0.0), "h_s"), (dict(b_c0=-1.0), "b_c0"),
                     (dict(theta_bar_rad=2.0), "theta_bar_rad"), (dict(porosity_k=0.5), "porosity_k")]:
        with pytest.raises(ValueError, match=name):
            HapkeParams(**kw)


# ----------------------------------------------------------------------------- angles


def test_monostatic_angles():
    s = D(25)
    normal = np.array([[0.0, 0.0, 1.0], [math.sin(s), 0.0, math.cos(s)], [0.0, 0.0, 2.0]])
    ray = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -3.0], [math.sin(D(40)), 0.0, -math.cos(D(40))]])
    i, e, g = monostatic_angles(ray_dir=ray, normal=normal)
    np.testing.assert_allclose(i, [0.0, s, D(40)], atol=1e-15)
    np.testing.assert_array_equal(i, e)
    np.testing.assert_array_equal(g, 0.0)
    # broadcast one normal against many rays; ray hitting the back of a facet: i > 90 deg
    i, _, _ = monostatic_angles(ray_dir=[[0, 0, 1.0], [0, 0, -1.0]], normal=[0, 0, 1.0])
    np.testing.assert_allclose(i, [math.pi, 0.0])


def test_bistatic_angles():
    # Sun at zenith, observer 30 deg off towards +x: i = 0, e = 30, g = 30 deg.
    obs = [math.sin(D(30)), 0, math.cos(D(30))]
    i, e, g = bistatic_angles(to_source=[0, 0, 5.0], to_observer=obs, normal=[0, 0, 1.0])
    assert (float(i), float(e), float(g)) == pytest.approx((0.0, D(30), D(30)), abs=1e-15)
    # Sun 60 deg from zenith towards +x, observer 40 deg towards +y: cos g = cos60 cos40
    sun = [math.sin(D(60)), 0, math.cos(D(60))]
    obs = [0, math.sin(D(40)), math.cos(D(40))]
    i, e, g = bistatic_angles(to_source=np.array([sun, sun]), to_observer=np.array([obs, obs]), normal=[0, 0, 1.0])
    np.testing.assert_allclose(i, D(60))
    np.testing.assert_allclose(e, D(40))
    np.testing.assert_allclose(g, math.acos(0.5 * math.cos(D(40))))
    with pytest.raises(ValueError, match="normal"):
        bistatic_angles(to_source=sun, to_observer=obs, normal=[0, 0, 0.0])


@pytest.mark.parametrize("model", MODELS)
def test_reflectance_from_brdf_is_reflectance_factor_bit_for_bit(model):
    from sim.sensor import photometry

    """The radiometry evaluates the BRDF once and derives the dataset reflectance from it."""
    rng = np.random.default_rng(7)
    i, e = rng.uniform(0, np.pi / 2 + 0.2, (2, 5000))  # beyond the horizon too
    g = rng.uniform(0, np.pi, 5000)
    alb = rng.uniform(0.05, 0.4, 5000)
    kw = dict(incidence_rad=i, emission_rad=e, phase_rad=g, albedo=alb)
    f_r = photometry.brdf(model, **kw)
    a = photometry.reflectance_from_brdf(f_r, emission_rad=e)
    b = photometry.reflectance_factor(model, **kw)
    assert np.array_equal(a, b)
    assert np.any(a > 0) and np.any(a == 0)
