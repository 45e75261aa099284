"""Laws of the virtual light stage's BRDFs and textures (srf.capture.materials)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from srf.capture import materials as M
from srf.errors import InputError

WHITE = (1.0, 1.0, 1.0)


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _table(*mats):
    return M.MaterialTable.from_materials(list(mats))


def _test_materials():
    """One material per kind, with albedo / F0 = 1 where it matters (the worst case for energy)."""
    return [
        M.Material("lambert", "wood", M.LAMBERT, albedo=WHITE),
        M.Material("plastic", "plastic", M.PLASTIC, albedo=WHITE, roughness=0.25),
        M.Material("plastic_smooth", "plastic", M.PLASTIC, albedo=WHITE, roughness=0.05),
        M.Material("plastic_rough", "plastic", M.PLASTIC, albedo=WHITE, roughness=1.0),
        M.Material("metal", "specular", M.METAL, albedo=WHITE, roughness=0.2, f0=WHITE),
        M.Material("metal_rough", "specular", M.METAL, albedo=WHITE, roughness=1.0, f0=WHITE),
        M.Material("aniso", "anisotropic", M.ANISO_METAL, albedo=WHITE, roughness_u=0.08,
                   roughness_v=0.4, f0=WHITE),
    ]


def _random_config(rng, n_samples, upper=True):
    """Random unit n, tangent (not unit, not orthogonal), wi, wo; upper: both above n."""
    n = _unit(rng.normal(size=(n_samples, 3)))
    tg = rng.normal(size=(n_samples, 3)).astype(np.float32)
    wi = _unit(rng.normal(size=(n_samples, 3)))
    wo = _unit(rng.normal(size=(n_samples, 3)))
    if upper:
        wi = np.where((np.sum(wi * n, 1) < 0)[:, None], -wi, wi)
        wo = np.where((np.sum(wo * n, 1) < 0)[:, None], -wo, wo)
    return n, tg, wi, wo


def _local(n_samples, vec):
    return np.tile(np.asarray(vec, np.float32), (n_samples, 1))


# ------------------------------------------------------------------------------------------------
# Directional albedo by Monte Carlo: a stratified, equal-count mixture of cosine sampling and GGX
# normal sampling (balance heuristic), in the local frame n = z, t = x. The GGX part keeps the
# estimator's variance low for narrow lobes at grazing angles, where cosine sampling fails.


def _stratified(m, rng):
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    return (i.ravel() + rng.random(m * m)) / m, (j.ravel() + rng.random(m * m)) / m


def _ggx_d(h, au, av):
    e = (h[:, 0] / au) ** 2 + (h[:, 1] / av) ** 2 + h[:, 2] ** 2
    return 1.0 / (np.pi * au * av * e * e)


def _directional_albedo(table, k, wo_vec, rng, m=256):
    """(estimate (3,), standard error (3,)) of int f_r(wi, wo) cos_i dwi for material k, with
    the material's own (untextured) albedo."""
    mat = table.materials[k]
    if mat.kind == M.ANISO_METAL:
        au, av = mat.roughness_u, mat.roughness_v
    else:
        au = av = mat.roughness
    wo1 = np.asarray(wo_vec, np.float64)
    # cosine-weighted directions
    u1, u2 = _stratified(m, rng)
    r, ph = np.sqrt(u1), 2 * np.pi * u2
    wi_c = np.stack([r * np.cos(ph), r * np.sin(ph), np.sqrt(1 - u1)], 1)
    # GGX normals (pdf D(h) h.n: the alpha = 1 distribution stretched by the alphas), reflected
    u1, u2 = _stratified(m, rng)
    tan_t = np.sqrt(u1 / (1 - u1))
    ph = 2 * np.pi * u2
    h = np.stack([au * tan_t * np.cos(ph), av * tan_t * np.sin(ph), np.ones_like(u1)], 1)
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    wi_s = 2 * (h @ wo1)[:, None] * h - wo1
    wi = np.concatenate([wi_c, wi_s])
    N = len(wi)
    f_cos = M.brdf_cos(table, np.full(N, k, np.int32), _local(N, mat.albedo),
                       _local(N, [0, 0, 1]), _local(N, [1, 0, 0]), wi.astype(np.float32),
                       _local(N, wo1)).astype(np.float64)
    hh = wi + wo1
    hh /= np.maximum(np.linalg.norm(hh, axis=1, keepdims=True), 1e-300)
    p_cos = np.maximum(wi[:, 2], 0) / np.pi
    p_spec = _ggx_d(hh, au, av) * hh[:, 2] / (4 * np.abs(hh @ wo1))
    est = f_cos / (0.5 * p_cos + 0.5 * p_spec)[:, None]
    return est.mean(0), est.std(0) / math.sqrt(N)


_WO_ANGLES = [(0, 0), (40, 20), (70, 0), (80, 45), (88, 90), (89.5, 30)]


def _wo(theta_deg, phi_deg):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return [math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]


def test_energy_conservation_every_kind():
    mats = _test_materials()
    table = _table(*mats)
    rng = np.random.default_rng(11)
    for k, mat in enumerate(mats):
        for th, ph in _WO_ANGLES:
            e, se = _directional_albedo(table, k, _wo(th, ph), rng)
            assert np.all(e >= 0)
            assert np.all(e <= 1.0 + 3e-3 + 4 * se), (mat.name, th, ph, e, se)


def test_directional_albedo_estimator_is_accurate():
    # Lambert with colored albedo: exactly the albedo, at every view angle.
    alb = (0.2, 0.5, 0.9)
    table = _table(M.Material("l", "wood", M.LAMBERT, albedo=alb),
                   M.Material("m1", "specular", M.METAL, albedo=WHITE, roughness=1.0, f0=WHITE),
                   M.Material("a", "anisotropic", M.ANISO_METAL, albedo=WHITE, roughness_u=0.02,
                              roughness_v=0.05, f0=WHITE))
    rng = np.random.default_rng(5)
    for th, ph in _WO_ANGLES:
        e, _ = _directional_albedo(table, 0, _wo(th, ph), rng)
        np.testing.assert_allclose(e, alb, atol=2e-3)
    # GGX alpha = 1, F = 1, view along n: D = 1/pi, G = 2 c / (1 + c)  =>  E = 1 - ln 2.
    e, se = _directional_albedo(table, 1, [0, 0, 1], rng)
    np.testing.assert_allclose(e, 1 - math.log(2), atol=2e-3 + 4 * se.max())
    # A nearly smooth mirror with F = 1 reflects (almost) everything at normal incidence:
    # checks the anisotropic D's normalization and that the lobe is not lost.
    e, se = _directional_albedo(table, 2, [0, 0, 1], rng)
    assert np.all(e > 0.995) and np.all(e < 1.0 + 3e-3 + 4 * se), e


# ------------------------------------------------------------------------------------------------
# Reciprocity, positivity, horizon


def test_reciprocity_every_kind_seeded():
    mats = _test_materials() + list(M.builtin_materials().values())
    table = _table(*mats)
    rng = np.random.default_rng(1)
    N = 20000
    n, tg, wi, wo = _random_config(rng, N)
    mid = rng.integers(0, len(mats), N).astype(np.int32)
    alb = rng.uniform(0, 1, (N, 3)).astype(np.float32)
    f1 = M.brdf(table, mid, alb, n, tg, wi, wo)
    f2 = M.brdf(table, mid, alb, n, tg, wo, wi)
    assert np.all(np.isfinite(f1)) and f1.max() > 1.0  # the specular lobes were hit
    np.testing.assert_allclose(f1, f2, rtol=2e-5, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from([M.LAMBERT, M.PLASTIC, M.METAL, M.ANISO_METAL]),
    a=st.floats(0.01, 1.0), au=st.floats(0.01, 1.0), av=st.floats(0.01, 1.0),
    f0=st.floats(0.0, 1.0), seed=st.integers(0, 2**32 - 1),
)
def test_reciprocity_random_parameters(kind, a, au, av, f0, seed):
    table = _table(M.Material("x", "plastic", kind, albedo=(0.7, 0.4, 0.1), roughness=a,
                              roughness_u=au, roughness_v=av, f0=(f0, 0.5 * f0, 1.0)))
    rng = np.random.default_rng(seed)
    N = 64
    n, tg, wi, wo = _random_config(rng, N)
    mid = np.zeros(N, np.int32)
    alb = np.tile(np.float32([0.7, 0.4, 0.1]), (N, 1))
    f1 = M.brdf(table, mid, alb, n, tg, wi, wo)
    f2 = M.brdf(table, mid, alb, n, tg, wo, wi)
    np.testing.assert_allclose(f1, f2, rtol=2e-5, atol=1e-6)
    assert np.all(f1 >= 0)


def test_non_negative_and_zero_below_horizon():
    mats = _test_materials()
    table = _table(*mats)
    rng = np.random.default_rng(2)
    N = 30000
    n, tg, wi, wo = _random_config(rng, N, upper=False)
    mid = rng.integers(0, len(mats), N).astype(np.int32)
    alb = np.ones((N, 3), np.float32)
    fc = M.brdf_cos(table, mid, alb, n, tg, wi, wo)
    f = M.brdf(table, mid, alb, n, tg, wi, wo)
    assert np.all(np.isfinite(fc)) and np.all(fc >= 0) and np.all(f >= 0)
    below = (np.sum(n * wi, 1) <= 0) | (np.sum(n * wo, 1) <= 0)
    assert 0.5 < below.mean() < 0.9  # both cases well represented
    assert np.all(fc[below] == 0) and np.all(f[below] == 0)
    assert np.all(fc[~below].max(1) > 0)
    # brdf_cos is brdf times n.wi
    cos_i = np.sum(n * wi, 1)[:, None]
    np.testing.assert_allclose(fc[~below], (f * cos_i)[~below], rtol=1e-5, atol=1e-7)


def test_lambert_is_albedo_over_pi():
    table = _table(M.Material("l", "wood", M.LAMBERT, albedo=(0.5, 0.5, 0.5)))
    rng = np.random.default_rng(3)
    N = 1000
    n, tg, wi, wo = _random_config(rng, N)
    alb = rng.uniform(0, 1, (N, 3)).astype(np.float32)  # the per-sample albedo wins
    f = M.brdf(table, np.zeros(N, np.int32), alb, n, tg, wi, wo)
    np.testing.assert_allclose(f, alb / np.pi, rtol=1e-6)


# ------------------------------------------------------------------------------------------------
# Anisotropy


def test_anisotropic_with_equal_alphas_is_isotropic_metal():
    f0 = (0.9, 0.6, 0.3)
    table = _table(
        M.Material("iso", "specular", M.METAL, albedo=WHITE, roughness=0.23, f0=f0),
        M.Material("ani", "anisotropic", M.ANISO_METAL, albedo=WHITE, roughness_u=0.23,
                   roughness_v=0.23, f0=f0),
    )
    rng = np.random.default_rng(4)
    N = 5000
    n, tg, wi, wo = _random_config(rng, N)
    alb = np.ones((N, 3), np.float32)
    f_iso = M.brdf_cos(table, np.zeros(N, np.int32), alb, n, tg, wi, wo)
    f_ani = M.brdf_cos(table, np.ones(N, np.int32), alb, n, tg, wi, wo)
    np.testing.assert_allclose(f_ani, f_iso, rtol=1e-5, atol=1e-7)
    # ... and the isotropic kinds ignore the tangent entirely.
    tg2 = _unit(rng.normal(size=(N, 3)))
    f_iso2 = M.brdf_cos(table, np.zeros(N, np.int32), alb, n, tg2, wi, wo)
    np.testing.assert_allclose(f_iso2, f_iso, rtol=1e-5, atol=1e-7)


def test_rotating_tangent_swaps_alphas():
    table = _table(
        M.Material("uv", "anisotropic", M.ANISO_METAL, albedo=WHITE, roughness_u=0.1,
                   roughness_v=0.4, f0=(0.9, 0.9, 0.9)),
        M.Material("vu", "anisotropic", M.ANISO_METAL, albedo=WHITE, roughness_u=0.4,
                   roughness_v=0.1, f0=(0.9, 0.9, 0.9)),
    )
    rng = np.random.default_rng(6)
    N = 5000
    n, tg, wi, wo = _random_config(rng, N)
    t = _unit(tg - np.sum(tg * n, 1, keepdims=True) * n)
    b = np.cross(n, t).astype(np.float32)  # t rotated by +90 degrees about n
    alb = np.ones((N, 3), np.float32)
    z, o = np.zeros(N, np.int32), np.ones(N, np.int32)
    f_uv_b = M.brdf_cos(table, z, alb, n, b, wi, wo)
    f_vu_t = M.brdf_cos(table, o, alb, n, t, wi, wo)
    np.testing.assert_allclose(f_uv_b, f_vu_t, rtol=1e-4, atol=1e-6)
    # ... and -90 degrees is the same (the distribution is symmetric), while the unrotated
    # tangent gives a genuinely different BRDF.
    f_uv_mb = M.brdf_cos(table, z, alb, n, -b, wi, wo)
    np.testing.assert_allclose(f_uv_mb, f_vu_t, rtol=1e-4, atol=1e-6)
    f_uv_t = M.brdf_cos(table, z, alb, n, t, wi, wo)
    assert np.mean(np.abs(f_uv_t - f_uv_b)) > 0.1 * np.mean(f_uv_b)


def test_brushed_highlight_is_stretched_along_bitangent():
    # View along n; tilt the light by the same angle along t or along b. The lobe is wider in the
    # direction of the larger alpha, so the highlight of "brushed" is stretched along b.
    mat = M.builtin_materials()["brushed"]
    assert mat.roughness_v > 2 * mat.roughness_u
    table = _table(mat)
    ang = np.radians(np.arange(5, 40, 5, dtype=np.float64))
    N = len(ang)
    along_t = np.stack([np.sin(ang), 0 * ang, np.cos(ang)], 1).astype(np.float32)
    along_b = np.stack([0 * ang, np.sin(ang), np.cos(ang)], 1).astype(np.float32)
    args = (table, np.zeros(N, np.int32), np.ones((N, 3), np.float32), _local(N, [0, 0, 1]),
            _local(N, [1, 0, 0]))
    ft = M.brdf_cos(*args, along_t, _local(N, [0, 0, 1]))[:, 0]
    fb = M.brdf_cos(*args, along_b, _local(N, [0, 0, 1]))[:, 0]
    assert np.all(fb > ft)
    assert fb[3] > 20 * ft[3]  # at 20 degrees: a clearly stretched highlight


def test_degenerate_tangent_falls_back():
    table = _table(M.builtin_materials()["brushed"])
    rng = np.random.default_rng(7)
    N = 100
    n, _, wi, wo = _random_config(rng, N)
    alb = np.ones((N, 3), np.float32)
    for tg in (n.copy(), np.zeros_like(n), -n):
        f = M.brdf_cos(table, np.zeros(N, np.int32), alb, n, tg, wi, wo)
        fr = M.brdf_cos_ref(table, np.zeros(N, np.int32), alb, n, tg, wi, wo)
        assert np.all(np.isfinite(f)) and np.all(f >= 0)
        np.testing.assert_allclose(f, fr, rtol=1e-4, atol=1e-7)


# ------------------------------------------------------------------------------------------------
# Kernels against their NumPy twins


def test_brdf_kernel_matches_reference():
    mats = _test_materials() + list(M.builtin_materials().values())
    table = _table(*mats)
    rng = np.random.default_rng(8)
    N = 20000
    n, tg, wi, wo = _random_config(rng, N, upper=False)
    # include exact mirror and exact normal configurations
    wi[:100] = n[:100]
    wo[:100] = n[:100]
    mid = rng.integers(0, len(mats), N).astype(np.int32)
    alb = rng.uniform(0, 1, (N, 3)).astype(np.float32)
    np.testing.assert_allclose(M.brdf_cos(table, mid, alb, n, tg, wi, wo),
                               M.brdf_cos_ref(table, mid, alb, n, tg, wi, wo), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(M.brdf(table, mid, alb, n, tg, wi, wo),
                               M.brdf_ref(table, mid, alb, n, tg, wi, wo), rtol=1e-4, atol=1e-7)


def test_albedo_kernel_matches_reference():
    mats = list(M.builtin_materials().values())
    table = _table(*mats)
    rng = np.random.default_rng(9)
    N = 20000
    p = rng.uniform(-1.2, 1.2, (N, 3)).astype(np.float32)
    mid = rng.integers(0, len(mats), N).astype(np.int32)
    np.testing.assert_allclose(M.albedo_at(table, mid, p), M.albedo_at_ref(table, mid, p),
                               rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# Textures


def _mix_weight(alb, mat):
    c1, c2 = np.asarray(mat.albedo), np.asarray(mat.albedo2)
    return (alb - c1) @ (c2 - c1) / ((c2 - c1) @ (c2 - c1))


@pytest.mark.parametrize("name", ["wood", "fabric"])
def test_textures_deterministic_bounded_two_colors(name):
    bm = M.builtin_materials()
    mat = bm[name]
    table = _table(bm["gold"], mat)  # texture material at id 1, not 0
    rng = np.random.default_rng(10)
    N = 50000
    p = rng.uniform(-1, 1, (N, 3)).astype(np.float32)
    mid = np.ones(N, np.int32)
    a = M.albedo_at(table, mid, p)
    np.testing.assert_array_equal(a, M.albedo_at(table, mid, p))
    np.testing.assert_array_equal(a, M.albedo_at(_table(mat), np.zeros(N, np.int32), p))
    assert a.dtype == np.float32 and a.shape == (N, 3)
    assert np.all(a >= 0) and np.all(a <= 1)
    m = _mix_weight(a.astype(np.float64), mat)
    assert (m < 0.25).mean() > 0.15, "color 1 missing"
    assert (m > 0.6).mean() > 0.1, "color 2 missing"
    # Band limit: the albedo changes little over half a 128 px pixel of a unit-sphere object.
    d = _unit(rng.normal(size=(N, 3)))
    b = M.albedo_at(table, mid, p + 0.005 * d)
    assert np.abs(a - b).max() < 0.3
    # A different seed gives a different pattern (wood) ; same seed, same pattern.
    if name == "wood":
        other = dataclasses.replace(mat, texture_seed=mat.texture_seed + 1)
        c = M.albedo_at(_table(other), np.zeros(N, np.int32), p)
        assert np.mean(np.abs(c - a)) > 0.01


def test_untextured_albedo_is_constant():
    mat = M.builtin_materials()["skin"]
    table = _table(mat)
    p = np.random.default_rng(12).uniform(-1, 1, (100, 3)).astype(np.float32)
    a = M.albedo_at(table, np.zeros(100, np.int32), p)
    np.testing.assert_array_equal(a, np.tile(np.float32(mat.albedo), (100, 1)))


# ------------------------------------------------------------------------------------------------
# The public boundary


def test_builtin_materials_cover_the_classes():
    bm = M.builtin_materials()
    for name in ("wood", "fabric", "gold", "brushed", "skin", "plastic"):
        assert name in bm and bm[name].name == name
    assert {m.material_class for m in bm.values()} == set(M.MATERIAL_CLASSES)
    assert bm["brushed"].kind == M.ANISO_METAL and bm["gold"].kind == M.METAL
    assert bm["wood"].texture == M.TEX_WOOD and bm["fabric"].texture == M.TEX_FABRIC
    table = M.MaterialTable.from_materials(list(bm.values()))
    assert table.kind.dtype == np.int32 and table.params.dtype == np.float32
    assert table.params.shape[0] == len(bm) and table.index("gold") == table.names.index("gold")


def test_input_errors():
    with pytest.raises(InputError, match="material class"):
        M.Material("x", "velvet", M.LAMBERT, albedo=WHITE)
    with pytest.raises(InputError, match="albedo"):
        M.Material("x", "wood", M.LAMBERT, albedo=(1.5, 0, 0))
    with pytest.raises(InputError, match="roughness"):
        M.Material("x", "specular", M.METAL, albedo=WHITE, roughness=0.0)
    with pytest.raises(InputError, match="kind"):
        M.Material("x", "wood", 7, albedo=WHITE)
    with pytest.raises(InputError):
        M.MaterialTable.from_materials([])
    table = _table(M.builtin_materials()["gold"])
    with pytest.raises(InputError, match="no material named"):
        table.index("silver")
    v = np.zeros((4, 3), np.float32)
    v[:, 2] = 1
    with pytest.raises(InputError, match="out of range"):
        M.brdf_cos(table, np.array([0, 1, 0, 0]), v, v, v, v, v)
    with pytest.raises(InputError, match="integer"):
        M.brdf_cos(table, np.zeros(4), v, v, v, v, v)
    with pytest.raises(InputError, match="wo must have shape"):
        M.brdf_cos(table, np.zeros(4, np.int32), v, v, v, v, v[:3])
    with pytest.raises(InputError, match="p_rest"):
        M.albedo_at(table, np.zeros(4, np.int32), v[:, :2])
    assert M.brdf_cos(table, np.zeros(0, np.int32), *([np.zeros((0, 3))] * 5)).shape == (0, 3)
