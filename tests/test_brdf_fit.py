"""The fitted-BRDF baseline (srf.brdf_fit): model laws, fit recovery, kernel twins, caching, and
an integration test on the tiny doll store."""

import math

import numpy as np
import pytest

from srf import brdf_fit as bf
from srf._kernels import brdf_fit as kb
from srf.errors import InputError


def _rand_unit(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _hemi(rng, nrm):
    """Uniform random unit vectors in the hemisphere of each normal (n, 3)."""
    x = _rand_unit(rng, len(nrm))
    return x * np.sign(np.einsum("ij,ij->i", x, nrm))[:, None]


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def _synthetic(rng, N=300, per=150, n_diffuse=30):
    """Samples of known per-surfel parameters (alpha, f0 on the grids; ks <= f0, as physical)."""
    nrm = _rand_unit(rng, N)
    kd = rng.uniform(0.05, 0.8, (N, 3))
    f0 = bf.F0_GRID[rng.integers(0, len(bf.F0_GRID), N)]
    ks = rng.uniform(0.1, 1.0, (N, 3)) * f0[:, None]
    ks[:n_diffuse] = 0.0
    alpha = bf.ALPHA_GRID[rng.integers(0, len(bf.ALPHA_GRID), N)]
    s = np.repeat(np.arange(N), per)
    n = nrm[s]
    wi, wo = _hemi(rng, n), _hemi(rng, n)
    y = bf.brdf_cos(kd[s], ks[s], alpha[s], f0[s], n, wi, wo)
    truth = dict(kd=kd, ks=ks, alpha=alpha, f0=f0, normal=nrm)
    return truth, (s, n, wi, wo, y)


# ------------------------------------------------------------------------------------ model


def test_model_matches_the_light_stage_lambert_and_ggx():
    """The model's D, G, Schlick F and units agree with the virtual light stage's own BRDFs: its
    GGX metal with a grey F0 g is ks = f0 = g, its Lambert is kd."""
    from srf.capture.materials import LAMBERT, METAL, Material, MaterialTable, brdf_cos

    rng = np.random.default_rng(3)
    n = 4000
    nrm = _rand_unit(rng, n)
    wi, wo = _hemi(rng, nrm), _hemi(rng, nrm)
    tangent = np.cross(nrm, _rand_unit(rng, n))
    for alpha in (0.1, 0.35, 0.8):
        for g in (0.04, 0.5, 1.0):
            table = MaterialTable.from_materials([
                Material("m", "specular", METAL, albedo=(0.5, 0.5, 0.5), roughness=alpha, f0=(g, g, g))])
            ref = brdf_cos(table, np.zeros(n, np.int32), np.zeros((n, 3)), nrm, tangent, wi, wo)
            ours = bf.brdf_cos(np.zeros((n, 3)), np.full((n, 3), g), np.full(n, alpha), np.full(n, g),
                               nrm, wi, wo)
            np.testing.assert_allclose(ours, ref, rtol=2e-4, atol=1e-6)
    kd = rng.uniform(0, 1, (n, 3))
    table = MaterialTable.from_materials([Material("w", "wood", LAMBERT, albedo=(1.0, 1.0, 1.0))])
    ref = brdf_cos(table, np.zeros(n, np.int32), kd, nrm, tangent, wi, wo)
    ours = bf.brdf_cos(kd, np.zeros((n, 3)), np.full(n, 0.3), np.ones(n), nrm, wi, wo)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-7)


def test_shade_is_isotropic_under_joint_rotation():
    rng = np.random.default_rng(5)
    n = 500
    fit = bf.FittedBRDF(kd=rng.uniform(0, 1, (n, 3)), ks=rng.uniform(0, 0.5, (n, 3)),
                        alpha=rng.uniform(0.05, 0.8, n), f0=rng.uniform(0.02, 1, n),
                        rms=np.zeros(n), n_samples=np.ones(n, np.int32))
    nrm = _rand_unit(rng, n)
    wo = _hemi(rng, nrm)
    lights = [(_hemi(rng, nrm), rng.uniform(0, 3, (n, 3))) for _ in range(3)]
    idx = np.arange(n)
    base = fit.shade(idx, nrm, wo, lights)
    assert np.count_nonzero(base) > n  # not trivially zero
    for _ in range(3):
        Q = _random_rotation(rng)
        rot = fit.shade(idx, nrm @ Q.T, wo @ Q.T, [(d @ Q.T, c) for d, c in lights])
        np.testing.assert_allclose(rot, base, rtol=1e-4, atol=1e-6)
    # but it does depend on the normal (a deformed normal changes the shading)
    tilted = fit.shade(idx, nrm @ _random_rotation(rng).T, wo, lights)
    assert np.abs(tilted - base).max() > 1e-2


def test_shade_sums_lights_and_scales_with_intensity():
    rng = np.random.default_rng(6)
    n = 50
    fit = bf.FittedBRDF(kd=rng.uniform(0, 1, (n, 3)), ks=rng.uniform(0, 0.3, (n, 3)),
                        alpha=np.full(n, 0.3), f0=np.full(n, 0.3), rms=np.zeros(n),
                        n_samples=np.ones(n, np.int32))
    nrm = _rand_unit(rng, n)
    wo = _hemi(rng, nrm)
    l1, l2 = _hemi(rng, nrm), _hemi(rng, nrm)
    c1, c2 = rng.uniform(0, 2, (n, 3)), rng.uniform(0, 2, (n, 3))
    idx = np.arange(n)
    both = fit.shade(idx, nrm, wo, [(l1, c1), (l2, c2)])
    one = fit.brdf_cos(idx, nrm, l1, wo) * c1 + fit.brdf_cos(idx, nrm, l2, wo) * c2
    np.testing.assert_allclose(both, one, rtol=1e-5, atol=1e-7)
    # light below the horizon or viewer behind the surface: black
    assert np.all(fit.shade(idx, nrm, wo, [(-l1, c1)]) == 0)
    assert np.all(fit.shade(idx, nrm, -wo, [(l1, c1)]) == 0)
    with pytest.raises(InputError):
        fit.shade(idx, nrm, wo, [(l1, c1[:3])])
    with pytest.raises(InputError):
        fit.shade(np.array([n]), nrm[:1], wo[:1], [(l1[:1], c1[:1])])


# ------------------------------------------------------------------------------------ fitting


def test_fit_recovers_synthetic_parameters():
    rng = np.random.default_rng(1)
    truth, (s, n, wi, wo, y) = _synthetic(rng)
    sm = bf.Samples.from_directions(s, n, wi, wo, y, len(truth["kd"]))
    # plain least squares (no Occam margin, no peak bound): the estimator itself
    fit = bf.fit_samples(sm, margin=0.0, peak_slack=np.inf)
    np.testing.assert_allclose(fit.kd, truth["kd"], rtol=0.02, atol=2e-3)
    np.testing.assert_allclose(fit.ks, truth["ks"], rtol=0.02, atol=2e-3)
    spec = truth["ks"].max(axis=1) > 0
    assert np.mean(np.isclose(fit.alpha[spec], truth["alpha"][spec])) >= 0.98
    assert np.mean(np.isclose(fit.f0[spec], truth["f0"][spec])) >= 0.95
    assert np.all(fit.ks[~spec] < 1e-4)  # purely diffuse surfels: no lobe
    assert np.all(fit.n_samples == np.bincount(s, minlength=len(truth["kd"])))
    assert fit.rms.max() < 1e-3
    # the defaults (cross-validated lobe, peak bound) keep diffuse surfels diffuse
    fd = bf.fit_samples(sm)
    assert np.all(fd.ks[~spec] < 1e-6)
    np.testing.assert_allclose(fd.kd[~spec], truth["kd"][~spec], rtol=0.01, atol=1e-3)


def test_fit_is_non_negative_and_bounded_on_noisy_data():
    rng = np.random.default_rng(2)
    truth, (s, n, wi, wo, y) = _synthetic(rng, N=200, per=60)
    y = y + rng.normal(0, 0.2, y.shape)  # heavy noise, many negative values
    y[rng.random(len(y)) < 0.1] *= -5.0
    sm = bf.Samples.from_directions(s, n, wi, wo, y, len(truth["kd"]))
    for kw in ({}, {"margin": 0.0, "peak_slack": np.inf}, {"robust_passes": 2}):
        fit = bf.fit_samples(sm, **kw)
        assert np.all(fit.kd >= 0) and np.all(fit.kd <= bf.KD_MAX)
        assert np.all(fit.ks >= 0) and np.all(fit.ks <= fit.f0[:, None] + 1e-7)
        assert np.all(np.isfinite(fit.rms))


def test_box_lsq2_is_the_exact_box_minimum():
    rng = np.random.default_rng(4)
    m = 300
    M = rng.normal(size=(m, 2, 2))
    A = np.einsum("nij,nkj->nik", M, M) + 1e-3 * np.eye(2)
    r = rng.normal(size=(m, 2))
    yy = rng.uniform(0, 1, m)
    ub1, ub2 = 1.0, 0.5
    x1, x2, J = kb.box_lsq2_ref(A[:, 0, 0], A[:, 0, 1], A[:, 1, 1], r[:, 0], r[:, 1], yy, ub1, ub2)
    assert np.all((x1 >= 0) & (x1 <= ub1) & (x2 >= 0) & (x2 <= ub2))
    g1, g2 = np.meshgrid(np.linspace(0, ub1, 151), np.linspace(0, ub2, 151), indexing="ij")
    grid = (yy[:, None, None] - 2 * (r[:, 0, None, None] * g1 + r[:, 1, None, None] * g2)
            + A[:, 0, 0, None, None] * g1**2 + 2 * A[:, 0, 1, None, None] * g1 * g2
            + A[:, 1, 1, None, None] * g2**2)
    assert np.all(J <= grid.min(axis=(1, 2)) + 1e-9)
    # the interior solution when it is feasible
    xi = np.linalg.solve(A, r[:, :, None])[:, :, 0]
    inside = (xi[:, 0] > 0) & (xi[:, 0] < ub1) & (xi[:, 1] > 0) & (xi[:, 1] < ub2)
    assert inside.sum() > 10
    np.testing.assert_allclose(np.stack([x1, x2], 1)[inside], xi[inside], rtol=1e-6, atol=1e-9)


def _noisy_samples(rng):
    truth, (s, n, wi, wo, y) = _synthetic(rng, N=120, per=40)
    y = y * rng.uniform(0.6, 1.4, y.shape)
    keep = ~((s >= 100) & (s < 105))  # five surfels without samples
    fold = rng.integers(0, 2, len(s))
    fold[(s >= 105) & (s < 110)] = 1  # five surfels with one fold only (in-sample selection)
    return bf.Samples.from_directions(s[keep], n[keep], wi[keep], wo[keep], y[keep], 120,
                                      fold=fold[keep])


def test_fit_pass_kernel_matches_numpy_twin():
    rng = np.random.default_rng(7)
    sm = _noisy_samples(rng)
    w = rng.uniform(0, 1, len(sm)).astype(np.float32)
    w[rng.random(len(sm)) < 0.1] = 0
    for kw in ({}, {"margin": 0.0, "peak_slack": np.inf}, {"margin": 0.2, "peak_slack": 0.5}):
        a = bf.fit_pass(sm.starts, sm.nl, sm.nv, sm.nh, sm.lh, sm.y, w, sm.fold, bf.ALPHA_GRID,
                        bf.F0_GRID, **kw)
        b = bf.fit_pass_ref(sm.starts, sm.nl, sm.nv, sm.nh, sm.lh, sm.y, w, sm.fold, bf.ALPHA_GRID,
                            bf.F0_GRID, **kw)
        np.testing.assert_allclose(a[0], b[0], rtol=1e-9, atol=1e-12)  # kd
        np.testing.assert_allclose(a[1], b[1], rtol=1e-9, atol=1e-12)  # ks
        np.testing.assert_array_equal(a[2], b[2])  # alpha index
        np.testing.assert_array_equal(a[3], b[3])  # f0 index
        np.testing.assert_allclose(a[4], b[4], rtol=1e-9, atol=1e-12)  # score
    assert np.all(a[0][100:105] == 0) and np.all(a[4][100:105] == 0)


def test_residual_kernel_matches_numpy_twin():
    rng = np.random.default_rng(8)
    sm = _noisy_samples(rng)
    N = sm.n_surfels
    kd, ks = rng.uniform(0, 1, (N, 3)), rng.uniform(0, 0.3, (N, 3))
    alpha, f0 = rng.uniform(0.02, 0.8, N), rng.uniform(0.02, 1, N)
    wa, ra = bf.residuals(sm.starts, sm.nl, sm.nv, sm.nh, sm.lh, sm.y, kd, ks, alpha, f0, 0.01)
    wb, rb = bf.residuals_ref(sm.starts, sm.nl, sm.nv, sm.nh, sm.lh, sm.y, kd, ks, alpha, f0, 0.01)
    np.testing.assert_allclose(wa, wb, atol=1e-6)
    np.testing.assert_allclose(ra, rb, rtol=1e-9, atol=1e-12)
    assert 0 < np.mean(wa < 1) < 1  # some samples are down-weighted, not all


def test_shade_reproduces_stage_rendered_samples():
    """Samples rendered by the stage's own Lambert + grey GGX metal are fitted exactly, and
    shade() at the rest normal and the sample directions gives them back."""
    from srf.capture.materials import LAMBERT, METAL, Material, MaterialTable, brdf_cos

    rng = np.random.default_rng(9)
    N, per = 40, 120
    g = np.array([0.04, 0.25, 1.0])[rng.integers(0, 3, N)]
    alpha = bf.ALPHA_GRID[rng.integers(3, 10, N)]
    kd = rng.uniform(0.05, 0.7, (N, 3))
    mats = [Material(f"m{i}", "specular", METAL, albedo=(0.5, 0.5, 0.5), roughness=float(alpha[i]),
                     f0=(float(g[i]),) * 3) for i in range(N)]
    mats.append(Material("lam", "wood", LAMBERT, albedo=(1.0, 1.0, 1.0)))
    table = MaterialTable.from_materials(mats)
    s = np.repeat(np.arange(N), per)
    nrm = _rand_unit(rng, N)[s]
    wi, wo = _hemi(rng, nrm), _hemi(rng, nrm)
    tg = np.cross(nrm, _rand_unit(rng, len(s)))
    y = (brdf_cos(table, s.astype(np.int32), kd[s], nrm, tg, wi, wo)
         + brdf_cos(table, np.full(len(s), N, np.int32), kd[s], nrm, tg, wi, wo))
    sm = bf.Samples.from_directions(s, nrm, wi, wo, y, N)
    fit = bf.fit_samples(sm, margin=0.0, peak_slack=np.inf)
    np.testing.assert_allclose(fit.kd, kd, rtol=0.01, atol=1e-3)
    np.testing.assert_allclose(fit.ks, np.repeat(g[:, None], 3, 1), rtol=0.01, atol=1e-3)
    np.testing.assert_allclose(fit.alpha, alpha, rtol=1e-6)
    got = fit.shade(s, nrm, wo, [(wi, np.ones_like(wi))])
    np.testing.assert_allclose(got, y, rtol=2e-3, atol=1e-4)


# ------------------------------------------------------------------------------------ persistence


def _small_fit(n=20, key="k"):
    rng = np.random.default_rng(0)
    return bf.FittedBRDF(kd=rng.uniform(0, 1, (n, 3)), ks=rng.uniform(0, 1, (n, 3)),
                         alpha=rng.uniform(0.02, 0.8, n), f0=rng.uniform(0.02, 1, n),
                         rms=rng.uniform(0, 1, n), n_samples=rng.integers(0, 100, n), key=key,
                         meta={"samples": 5, "note": "x"})


def test_save_load_roundtrip(tmp_path):
    fit = _small_fit()
    p = tmp_path / "sub" / "fit.npz"
    fit.save(p)
    assert [q.name for q in p.parent.iterdir()] == ["fit.npz"]  # no temporary left behind
    back = bf.FittedBRDF.load(p)
    for name in ("kd", "ks", "alpha", "f0", "rms", "n_samples"):
        np.testing.assert_array_equal(getattr(back, name), getattr(fit, name))
        assert getattr(back, name).dtype == getattr(fit, name).dtype
    assert back.key == "k" and back.meta == fit.meta
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError):
        bf.FittedBRDF.load(tmp_path / "junk.npz")


class _FakeStore:
    def __init__(self, path, n):
        self.path = str(path)
        self.n_surfels = n


def test_fitted_for_uses_the_cache_only_when_the_key_matches(tmp_path, monkeypatch):
    store = _FakeStore(tmp_path / "obj.srf", 20)
    (tmp_path / "obj.srf").mkdir()
    key = {"v": "key-1"}
    calls = []

    def fake_fit(st, **kw):
        calls.append(kw)
        return _small_fit(key=key["v"])

    monkeypatch.setattr(bf, "store_key", lambda st, **kw: key["v"])
    monkeypatch.setattr(bf, "fit_store", fake_fit)
    first = bf.fitted_for(store)
    assert len(calls) == 1
    cache = tmp_path / "obj.srf.cache" / "brdf_fit.npz"
    assert cache.is_file() and not any((tmp_path / "obj.srf").iterdir())  # beside, not inside
    second = bf.fitted_for(store)
    assert len(calls) == 1  # loaded, not refitted
    np.testing.assert_array_equal(second.kd, first.kd)
    key["v"] = "key-2"  # the store's codes changed
    third = bf.fitted_for(store)
    assert len(calls) == 2 and third.key == "key-2"
    assert bf.FittedBRDF.load(cache).key == "key-2"
    cache.write_bytes(b"garbage")  # an unreadable cache is refitted, not an error
    bf.fitted_for(store)
    assert len(calls) == 3
    other = tmp_path / "elsewhere"
    bf.fitted_for(store, cache_dir=other)
    assert (other / "brdf_fit.npz").is_file() and len(calls) == 4


# ------------------------------------------------------------------------------------ on a store


@pytest.fixture(scope="module")
def tiny_fit(tiny_store):
    from srf.store import SrfStore

    store = SrfStore.open(tiny_store, require=("acquire", "codes", "impostor"))
    samples = bf.gather_samples(store)
    fit = bf.fit_samples(samples)
    return store, samples, fit


def test_store_key_tracks_the_codes(store_copy):
    from srf.store import SrfStore

    st = SrfStore.open(store_copy, mode="r+", require=("acquire", "codes", "impostor"))
    k1 = bf.store_key(st)
    assert bf.store_key(SrfStore.open(store_copy, require=())) == k1
    assert bf.store_key(st, max_cameras=4) != k1
    info = dict(st.stage("codes"))
    info["target_psnr_db"] = 30.0  # codes rebuilt with other settings
    st.set_stage("codes", info)
    assert bf.store_key(st) != k1


def test_gathered_samples_are_the_decoded_pixels(tiny_fit):
    from srf.codec import decode_view

    store, sm, _ = tiny_fit
    rig = store.rig
    sf = store.surfels()
    n0 = sf.n0.astype(np.float64)
    seg = np.repeat(np.arange(sm.n_surfels), np.diff(sm.starts))
    # at most max_cameras views per surfel, each with its visibility bit
    from srf.impostor.surfels import unpack_bits

    vis = unpack_bits(sf.vis, rig.n_views)
    pairs = np.unique(seg.astype(np.int64) * rig.n_views + sm.view)
    assert np.bincount(pairs // rig.n_views, minlength=sm.n_surfels).max() <= 8
    assert np.all(vis[pairs // rig.n_views, pairs % rig.n_views])
    # cosines from the view and light indices; values = the decoded pixel at p0's projection
    np.testing.assert_allclose(sm.nl, np.einsum("ij,ij->i", n0[seg], rig.light_dir[sm.view, sm.light]),
                               atol=1e-5)
    assert np.all(sm.nl > 0) and np.all(sm.nv >= bf.COS_V_MIN - 1e-6)
    rng = np.random.default_rng(0)
    for v in rng.choice(np.unique(sm.view), 3, replace=False):
        img = decode_view(store.code(int(v)))
        sel = np.flatnonzero(sm.view == v)
        xy, _ = rig.camera(int(v)).project(sf.p0[seg[sel]])
        r, c = np.floor(xy[:, 1]).astype(int), np.floor(xy[:, 0]).astype(int)
        np.testing.assert_allclose(sm.y[sel], img[sm.light[sel], r, c], rtol=1e-6, atol=1e-7)


def _diffuse_psnr(store, fit, classes=("wood", "fabric")):
    """PSNR of the fit's splatted re-renders of every captured (view, light) against the raw
    images, over fully covered pixels of the given material classes (peak: 99.5th percentile)."""
    from srf.render import splat

    names, cls = bf.surfel_material_classes(store)
    rig = store.rig
    sf = store.surfels()
    p0, n0 = sf.p0.astype(np.float64), sf.n0
    sel_s = np.isin(cls, [names.index(c) for c in classes]).astype(np.float32)
    idx = np.arange(len(p0))
    sse, cnt, vals = 0.0, 0, []
    for v in range(rig.n_views):
        cam = rig.camera(v)
        mask, img = store.mask(v), store.images(v)
        share = splat.splat(cam, sf.p0, sf.u0, sf.v0, np.repeat(sel_s[:, None], 3, 1), lowpass_px=0.3)
        sel = (mask >= 0.99) & (share.rgb[..., 0] > 0.99)
        wo = rig.centers[v] - p0
        wo /= np.linalg.norm(wo, axis=1, keepdims=True)
        for j in range(rig.n_lights):
            lights = [(np.broadcast_to(rig.light_dir[v, j], p0.shape),
                       np.broadcast_to(rig.light_rgb[v, j], p0.shape))]
            rad = fit.shade(idx, n0, wo, lights)
            out = splat.splat(cam, sf.p0, sf.u0, sf.v0, rad, lowpass_px=0.3).rgb
            d = (out - img[j])[sel]
            sse += float((d.astype(np.float64) ** 2).sum())
            cnt += d.size
            vals.append(img[j][sel].ravel())
    peak = float(np.percentile(np.concatenate(vals), 99.5))
    return 10 * math.log10(peak * peak / (sse / cnt))


def test_fit_reproduces_captured_diffuse_regions(tiny_fit):
    """Re-rendering the tiny doll's captured views with the fit (rest normal, acquisition
    directions): measured 20.5 dB over its wood and fabric pixels (the SRF renderer: 22.4 dB at
    this coarse preset; a constant-albedo Lambert model 17.3 dB, lights flipped 10 dB)."""
    store, sm, fit = tiny_fit
    assert fit.n_samples.sum() == len(sm)
    assert (fit.n_samples > 0).mean() > 0.8
    assert _diffuse_psnr(store, fit) >= 18.5
