"""The renderer's fused per-frame kernels (srf._kernels.frame): each kernel against its NumPy
twin on random inputs and edge cases, and the fused Renderer stages against the reference
formulations they replace (a NumPy cull, srf.render.ulr.dense_light_weights_ref, the NumPy
look-up)."""

import numpy as np
import pytest

from srf.render import lookup, ulr
from srf._kernels import frame as K
from srf._kernels.ulr import cube_cells
from srf.render.envmap import EnvironmentMap
from srf.render.lights import DirectionalLight, PointLight
from srf.render import Renderer, RenderOptions
from srf.rig import PRESETS, Camera
from srf.store import SrfStore


def unit(a):
    a = np.asarray(a, np.float64)
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def rotations(rng, n):
    """n random rotation matrices (n, 3, 3)."""
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q *= np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


# --------------------------------------------------------------------------------------------
# culling, gathering, look-up, view directions
# --------------------------------------------------------------------------------------------


def _cull_inputs(rng, N, cam):
    p = rng.uniform(-1.2, 1.2, (N, 3)).astype(np.float32)
    u = (rng.normal(size=(N, 3)) * 0.02).astype(np.float32)
    v = (rng.normal(size=(N, 3)) * 0.02).astype(np.float32)
    u[:20] = 0.0  # degenerate: no normal, never front facing
    v[20:40] = 2.0 * u[20:40]  # parallel axes
    p[40:60] = cam.center + 0.5 * cam.R[2] * np.arange(-10, 10)[:, None] * 0.1  # behind / at the eye
    p[60:80] = cam.center - 2.0 * cam.R[2]  # behind the camera
    return p, u, v


def test_cull_kernel_matches_numpy_twin():
    rng = np.random.default_rng(0)
    cam = Camera.orbit(30.0, 20.0, 3.2, 32.0, 64, 48)
    p, u, v = _cull_inputs(rng, 20000, cam)
    for keep in (np.ones(len(p), bool), rng.random(len(p)) < 0.7):
        args = (p, u, v, cam.center, cam.R, cam.t, cam.K, float(cam.width), float(cam.height), keep)
        got = K.cull_flags(*args)
        ref = K.cull_flags_ref(*args)
        np.testing.assert_array_equal(got, ref)
        # the test is not trivial: both outcomes, and the margin matters (some surfels whose
        # center projects outside the image are kept)
        assert 0.05 < got.mean() < 0.95
        assert not got[:40].any() and not got[60:80].any()


def _active_numpy(camera, p, u, v):
    """The renderer's cull in plain NumPy through Camera.project: surfels facing the camera
    whose projection lies within the splat-radius margin of its image."""
    n = np.cross(u, v)
    to_eye = camera.center[None, :] - p
    front = np.einsum("ij,ij->i", n, to_eye) > 0
    xy, z = camera.project(p)
    r = np.maximum(np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1))
    margin = 2.0 + camera.K[0, 0] * r / np.maximum(z, 1e-9)
    inside = ((z > 1e-6) & (xy[:, 0] > -margin) & (xy[:, 0] < camera.width + margin)
              & (xy[:, 1] > -margin) & (xy[:, 1] < camera.height + margin))
    return np.flatnonzero(front & inside)


def test_renderer_active_equals_reference_formulation():
    rng = np.random.default_rng(1)
    cam = Camera.orbit(200.0, -10.0, 2.5, 40.0, 80, 80)
    p, u, v = _cull_inputs(rng, 5000, cam)
    r = Renderer.__new__(Renderer)  # _active uses no store state but the keep-mask cache
    r._keep_all = None
    np.testing.assert_array_equal(r._active(cam, p, u, v), _active_numpy(cam, p, u, v))
    keep = rng.random(len(p)) < 0.5
    a = _active_numpy(cam, p, u, v)
    np.testing.assert_array_equal(r._active(cam, p, u, v, keep), a[keep[a]])


def test_gather_kernel_matches_numpy_twin():
    rng = np.random.default_rng(2)
    p, u, v = (rng.normal(size=(100, 3)).astype(np.float32) for _ in range(3))
    a = np.array([5, 0, 99, 5, 17], np.int64)
    for x, y in zip(K.gather_rows(p, u, v, a), K.gather_rows_ref(p, u, v, a)):
        np.testing.assert_array_equal(x, y)
    assert all(len(x) == 0 for x in K.gather_rows(p, u, v, np.zeros(0, np.int64)))


def test_gather_query_kernel_matches_numpy_twin():
    rng = np.random.default_rng(5)
    p0 = rng.normal(size=(200, 3)).astype(np.float32)
    vis = rng.integers(0, 256, (200, 7)).astype(np.uint8)
    a = np.array([3, 199, 0, 3, 50], np.int64)
    got, ref = K.gather_query(p0, vis, a), K.gather_query_ref(p0, vis, a)
    assert got[0].dtype == np.float64 and got[1].dtype == np.uint8
    for x, y in zip(got, ref):
        np.testing.assert_array_equal(x, y)


def test_rotation_view_kernel_matches_numpy_twin_and_lookup():
    rng = np.random.default_rng(3)
    N, n = 500, 300
    u0 = (rng.normal(size=(N, 3)) * 0.01).astype(np.float32)
    v0 = (rng.normal(size=(N, 3)) * 0.01).astype(np.float32)
    a = rng.choice(N, n, replace=False).astype(np.int64)
    u = (rng.normal(size=(n, 3)) * 0.01).astype(np.float32)
    v = (rng.normal(size=(n, 3)) * 0.01).astype(np.float32)
    p = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    C = np.array([0.3, -2.5, 1.7])
    got = K.rotation_view(u0, v0, a, u, v, p, C)
    ref = K.rotation_view_ref(u0, v0, a, u, v, p, C)
    for x, y in zip(got, ref):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-13)
    L, v_obj, v_acq = got
    np.testing.assert_allclose(L, lookup.lookup_rotation(u0[a], v0[a], u, v), atol=1e-13)
    # L is a rotation; v_obj and v_acq are unit; v_obj points at the eye
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", L, L), np.broadcast_to(np.eye(3), L.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(v_acq, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(v_obj, unit(C - p.astype(np.float64)), atol=1e-15)
    # undeformed axes: the identity look-up
    L1, vo1, va1 = K.rotation_view(u0, v0, a, u0[a], v0[a], p, C)
    np.testing.assert_allclose(L1, np.broadcast_to(np.eye(3), L1.shape), atol=1e-12)
    np.testing.assert_allclose(va1, vo1, atol=1e-12)


def test_view_dirs_kernel_matches_numpy_twin():
    rng = np.random.default_rng(4)
    n = 400
    p = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    C = np.array([2.0, 1.0, -3.0])
    Lm = rng.normal(size=(n, 3, 3)) + 2 * np.eye(3)  # not a rotation: renormalized
    for L, has in ((Lm, True), (np.zeros((1, 3, 3)), False)):
        got = K.view_dirs(p, C, L, has)
        ref = K.view_dirs_ref(p, C, L, has)
        for x, y in zip(got, ref):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.linalg.norm(got[1], axis=1), 1.0, atol=1e-14)
    assert np.shares_memory(got[0], got[1])  # no map: the same directions


# --------------------------------------------------------------------------------------------
# light weights
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def light_rig():
    return PRESETS["tiny"].rig()  # 12 shared lights on a regular grid (ties)


def _light_args(rig, k, cells=8):
    """D and the light candidates (n_face, cand, count, cand_dir): the tables of the rig's
    DirectionIndex for k, with their directions."""
    idx = ulr.DirectionIndex(rig, light_cells=cells)
    cand, count = idx.light_tables(k)
    D = np.ascontiguousarray(rig.light_dir[0].T, np.float64)
    n_face, c, m, cd = cells, *K.light_candidates(D, cells, k)
    np.testing.assert_array_equal(m, count[0])
    # the index's candidates of each cell, reordered by angle from the cell's center
    np.testing.assert_array_equal(np.sort(np.where(c < 0, 10**6, c), axis=1),
                                  np.where(cand[0] < 0, 10**6, cand[0])[:, : c.shape[1]])
    centers, _ = cube_cells(cells)
    for g in range(len(c)):
        np.testing.assert_array_equal(cd[g][:, : m[g]], D[:, c[g, : m[g]]])
        assert np.all(np.diff(centers[g] @ cd[g][:, : m[g]]) <= 0)
    return D, n_face, c, m, cd


def light_dense(p, L, has, kind, vec, rgb, att, base, D, k, *tab, n0=None, prior=False):
    """K.light_dense into a NaN-filled array (every entry must be written): (dense, bad)."""
    out = np.full((len(p), D.shape[1], 3), np.nan, np.float32)
    n0 = np.zeros((1, 3)) if n0 is None else n0
    bad = K.light_dense(p, L, has, kind, vec, rgb, att, base, D, k, *tab, out, n0, prior)
    assert not np.isnan(out).any()
    return out, bad


def _sources(rng, D):
    """Point and directional lights: attenuation variants, a light at a surfel, directions
    exactly on acquisition lights and halfway between two (key ties)."""
    kind, vec, rgb, att = [], [], [], []
    for a in ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.5, 0.3, 0.2), (0.0, 2.0, 0.0)):
        kind.append(K.POINT)
        vec.append(rng.uniform(-3, 3, 3))
        rgb.append(rng.uniform(0, 5, 3))
        att.append(a)
    kind.append(K.POINT)  # at surfel 0 (set by the caller): no direction, no light
    vec.append(np.array([0.25, -0.5, 0.125]))
    rgb.append(np.array([1.0, 2.0, 3.0]))
    att.append((0.0, 0.0, 1.0))
    dirs = [D[:, 0], D[:, 3], unit(D[:, 0] + D[:, 1]), unit(rng.normal(size=3))]
    for d in dirs:
        kind.append(K.DIRECTIONAL)
        vec.append(np.asarray(d, np.float32).astype(np.float64))
        rgb.append(rng.uniform(0, 2, 3).astype(np.float32).astype(np.float64))
        att.append((0.0, 0.0, 0.0))
    return (np.asarray(kind, np.int32), np.asarray(vec, np.float64), np.asarray(rgb, np.float64),
            np.asarray(att, np.float64))


def _light_case(light_rig, k, seed, n):
    """A light_dense case: (rng, D, the index tables, Lr, n random surfel positions, sources)."""
    rng = np.random.default_rng(seed)
    D, *tab = _light_args(light_rig, k)
    p = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    return rng, D, tab, D.shape[1], p, _sources(rng, D)


@pytest.mark.parametrize("k", [1, 3, 4, 11, 12, 20])  # 11 = L - 1 (all kept), 12 = L, 20 > L
def test_light_dense_kernel_matches_numpy_twin(light_rig, k):
    n = 600
    rng, D, tab, Lr, p, (kind, vec, rgb, att) = _light_case(light_rig, k, 10 + k, n)
    p[0] = vec[4]  # exactly at the fifth (point) light
    base = rng.uniform(0, 1, (Lr, 3)) * (rng.random((Lr, 1)) < 0.3)
    Lrot = rotations(rng, n)
    Lrot[:50] = np.eye(3)  # identity maps: directions stay on the acquisition lights
    Lgen = rng.normal(size=(n, 3, 3)) + 3 * np.eye(3)  # inverse-Jacobian-like: renormalized
    for L, has in ((np.zeros((1, 3, 3)), False), (Lrot, True), (Lgen, True)):
        got, bad = light_dense(p, L, has, kind, vec, rgb, att, base, D, k, *tab)
        ref, rbad = K.light_dense_ref(p, L, has, kind, vec, rgb, att, base, D, k)
        assert got.dtype == np.float32 and got.shape == (n, Lr, 3)
        assert not bad.any() and not rbad.any()
        # the same lights get weight (the selection is exact), the same weights to f32 rounding
        np.testing.assert_array_equal(got != 0, ref != 0)
        np.testing.assert_allclose(got, ref, rtol=2e-6, atol=1e-7)
    # the light at surfel 0 contributes nothing there, and only there
    keep = np.arange(len(kind)) != 4
    args = (base, D, k, *tab)
    full, _ = light_dense(p, Lrot, True, kind, vec, rgb, att, *args)
    sub, _ = light_dense(p, Lrot, True, kind[keep], vec[keep], rgb[keep], att[keep], *args)
    buf = np.full_like(full, 7.0)
    K.light_dense(p, Lrot, True, kind, vec, rgb, att, *args, buf, np.zeros((1, 3)), False)  # into a used buffer
    np.testing.assert_array_equal(buf, full)
    np.testing.assert_array_equal(sub[0], full[0])
    assert np.all(np.any(sub[1:] != full[1:], axis=(1, 2)))


def test_light_dense_weights_sum_to_the_intensity(light_rig):
    """Per new light, the weights over the acquisition lights sum to A(d) * I (point) or I
    (directional); a direction on an acquisition light gives it all the weight."""
    rng = np.random.default_rng(20)
    D, *tab = _light_args(light_rig, 4)
    Lr = D.shape[1]
    n = 300
    p = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    L = rotations(rng, n)
    zero = np.zeros((Lr, 3))
    pos, I, att = np.array([1.5, -2.0, 2.5]), np.array([3.0, 2.0, 1.0]), np.array([0.2, 0.1, 0.7])
    dense, _ = light_dense(p, L, True, np.array([K.POINT], np.int32), pos[None], I[None],
                             att[None], zero, D, 4, *tab)
    d = np.linalg.norm(pos[None] - p.astype(np.float64), axis=1)
    want = (1.0 / (att[0] + att[1] * d + att[2] * d * d))[:, None] * I[None]
    np.testing.assert_allclose(dense.sum(axis=1), want, rtol=1e-5)
    assert np.all(np.count_nonzero(dense[..., 0], axis=1) <= 4)
    # directional, on acquisition light 5, identity map: weight 1 on light 5
    d5 = D[:, 5].astype(np.float32).astype(np.float64)
    dense, _ = light_dense(p, np.zeros((1, 3, 3)), False, np.array([K.DIRECTIONAL], np.int32),
                             d5[None], I[None], np.zeros((1, 3)), zero, D, 4, *tab)
    np.testing.assert_allclose(dense[:, 5], np.broadcast_to(I, (n, 3)), rtol=1e-6)
    np.testing.assert_allclose(np.delete(dense, 5, axis=1), 0.0, atol=1e-6 * I.max())


def test_light_dense_flags_non_finite_directions(light_rig):
    D, *tab = _light_args(light_rig, 4)
    p = np.zeros((4, 3), np.float32)
    L = np.broadcast_to(np.eye(3), (4, 3, 3)).copy()
    L[2, 0, 0] = np.nan
    args = (p, L, True, np.array([K.DIRECTIONAL], np.int32), np.array([[0.0, 0.0, 1.0]]),
            np.ones((1, 3)), np.zeros((1, 3)), np.zeros((D.shape[1], 3)), D, 4)
    _, bad = light_dense(*args, *tab)
    _, rbad = K.light_dense_ref(*args)
    np.testing.assert_array_equal(bad, [False, False, True, False])
    np.testing.assert_array_equal(rbad, bad)


# --------------------------------------------------------------------------------------------
# camera blend statistics
# --------------------------------------------------------------------------------------------


def test_extrapolation_kernel_matches_numpy_twin():
    rng = np.random.default_rng(30)
    V, N, n = 40, 1000, 700
    C = rng.normal(size=(V, 3)) * 4
    p0 = rng.uniform(-1, 1, (N, 3)).astype(np.float32)
    a = rng.choice(N, n, replace=False).astype(np.int64)
    cam0 = rng.integers(-1, V, n).astype(np.int32)
    v = unit(rng.normal(size=(n, 3))) * rng.uniform(0.5, 2, (n, 1))
    v[:3] = C[cam0[:3].clip(0)] - p0[a[:3]]  # exactly toward the camera: 0 degrees
    got = K.extrapolation(C, p0, a, cam0, v, 20.0)
    ref = K.extrapolation_ref(C, p0, a, cam0, v, 20.0)
    assert got[0] == ref[0] and got[1] == ref[1] and abs(got[2] - ref[2]) < 1e-9
    assert 0 < got[1] < got[0] < n
    assert K.extrapolation(C, p0, a, np.full(n, -1, np.int32), v, 20.0) == (0, 0, 0.0)
    assert K.extrapolation_ref(C, p0, a, np.full(n, -1, np.int32), v, 20.0) == (0, 0, 0.0)


# --------------------------------------------------------------------------------------------
# the fused renderer stages against the reference formulations, on a real store
# --------------------------------------------------------------------------------------------


class ReferenceRenderer(Renderer):
    """The renderer with the NumPy formulations of the fused stages."""

    def _active(self, camera, p, u, v, keep=None):
        a = _active_numpy(camera, p, u, v)
        return a if keep is None else a[keep[a]]

    def _lookup_view(self, camera, a, pa, ua, va, J, deformed):
        L = self._lookup(a, ua, va, J, deformed)
        v_obj = camera.center[None, :] - pa
        v_obj /= np.linalg.norm(v_obj, axis=1, keepdims=True)
        return L, v_obj, lookup.map_directions(L, v_obj)

    def _light_dense(self, a, p, L, lights, env_dirs, env_rgb, stats):
        return ulr.dense_light_weights_ref(p, L, lights, env_dirs, env_rgb, self.rig,
                                           self.options.k_lights, self._prior_normals(a))


@pytest.fixture(scope="module")
def tiny(tiny_store):
    return SrfStore.open(tiny_store, require=("acquire", "codes", "impostor"))


LIGHTS = [PointLight(position=(1.6, -1.2, 1.4), rgb=(9.0, 7.0, 5.0)),
          PointLight(position=(-1.4, 1.6, 0.8), rgb=(2.0, 3.0, 7.0), attenuation=(0.5, 0.2, 0.6)),
          DirectionalLight(direction=(0.3, -0.4, 0.8), rgb=(0.5, 0.4, 0.3))]


@pytest.mark.parametrize("prior", ["cosine", "none"])
@pytest.mark.parametrize("lookup_method", ["rotation", "inverse-jacobian"])
def test_light_dense_equals_reference_on_a_store(tiny, lookup_method, prior, monkeypatch):
    from srf import warps
    from srf.render import renderer as rmod

    # the environment's weights per surfel (their clusters are tested in test_envmap)
    monkeypatch.setattr(rmod, "ENV_MAP_LEVELS", 0)
    r = Renderer(tiny, RenderOptions(lookup=lookup_method, light_prior=prior))
    cam = Camera.orbit(40, 20, 3.6, 32, 64, 64)
    env_d, env_c = EnvironmentMap.builtin("studio").to_directional(64)
    d = r.deform(warps.parse_warp("sinusoid:speed=0.5"), 0.3)
    for deformed in (None, d):
        p, u, v, J, keep = r._geometry(deformed)
        a = r._active(cam, p, u, v, keep)
        pa, ua, va = p[a], u[a], v[a]
        L, _, _ = r._lookup_view(cam, a, pa, ua, va, J, deformed is not None)
        assert (L is None) == (deformed is None)
        for env in ((None, None), (env_d, env_c)):
            got = r._light_dense(a, pa, L, LIGHTS, *env, {})
            ref = ulr.dense_light_weights_ref(pa, L, LIGHTS, *env, r.rig, r.options.k_lights, r._prior_normals(a))
            assert got.dtype == np.float32 and got.shape == ref.shape
            np.testing.assert_array_equal(got != 0, ref != 0)
            np.testing.assert_allclose(got, ref, rtol=2e-6, atol=1e-7 * ref.max())


def test_fused_frame_equals_reference_frame(tiny, monkeypatch):
    from srf import warps
    from srf.render import renderer as rmod

    monkeypatch.setattr(rmod, "ENV_MAP_LEVELS", 0)  # the reference weights every surfel

    cam = Camera.orbit(70, 25, 3.6, 32, 64, 64)
    env = EnvironmentMap.builtin("studio")
    for opt in (RenderOptions(), RenderOptions(lookup="inverse-jacobian", env_samples=32)):
        r, rr = Renderer(tiny, opt), ReferenceRenderer(tiny, opt)
        assert r.rig.shared_lights  # the fused light path, not its fallback
        d = r.deform(warps.parse_warp("sinusoid:speed=0.5"), 0.2)
        for deformed, e in ((None, None), (d, None), (d, env)):
            f = r.render(cam, LIGHTS, env=e, deformed=deformed)
            g = rr.render(cam, LIGHTS, env=e, deformed=deformed)
            for key in ("surfels_active", "surfels_extrapolated", "surfels_fallback", "shading_ops"):
                assert f.stats[key] == g.stats[key], key
            assert abs(f.stats["extrapolation_max_deg"] - g.stats["extrapolation_max_deg"]) < 1e-9
            # the silhouette's captured coverage is weighted by the operations' light weights,
            # which the two formulations round apart
            np.testing.assert_array_equal(f.alpha > 0, g.alpha > 0)
            np.testing.assert_allclose(f.alpha, g.alpha, rtol=0, atol=1e-5)
            np.testing.assert_allclose(f.rgb, g.rgb, rtol=1e-5, atol=1e-6 * g.rgb.max())


@pytest.mark.parametrize("k", [3, 4])
def test_light_dense_cosine_prior(light_rig, k):
    """The cosine prior (kernel and twin agree): a Lambertian surfel's blend of its acquisition
    lights' cosines equals its cosine at the new light (gain within its clamp), a light on an
    acquisition light keeps its weights, and a light below the horizon adds nothing."""
    n = 400
    rng, D, tab, Lr, p, (kind, vec, rgb, att) = _light_case(light_rig, k, 3 + k, n)
    n0 = np.asarray([unit(x) for x in rng.normal(size=(n, 3))])
    Lrot = rotations(rng, n)
    base = np.zeros((Lr, 3))
    for L, has in ((np.zeros((1, 3, 3)), False), (Lrot, True)):
        got, _ = light_dense(p, L, has, kind, vec, rgb, att, base, D, k, *tab, n0=n0, prior=True)
        ref, _ = K.light_dense_ref(p, L, has, kind, vec, rgb, att, base, D, k, n0=n0, prior=True)
        np.testing.assert_allclose(got, ref, rtol=2e-6, atol=1e-7)
    # one directional light at a time, undeformed: sum_j dense_j max(0, n0.d_j) = e max(0, n0.l)
    cosD = np.maximum(n0 @ D, 0.0)  # (n, Lr)
    n_below = 0
    for q in range(5, len(kind)):
        sl = slice(q, q + 1)
        got, _ = light_dense(p, np.zeros((1, 3, 3)), False, kind[sl], vec[sl], rgb[sl], att[sl], base, D, k,
                             *tab, n0=n0, prior=True)
        plain, _ = light_dense(p, np.zeros((1, 3, 3)), False, kind[sl], vec[sl], rgb[sl], att[sl], base, D, k,
                               *tab)
        blend = np.einsum("nj,njc->nc", cosD, got.astype(np.float64))
        want = np.maximum(n0 @ vec[q], 0.0)[:, None] * rgb[q][None, :]
        cb = np.einsum("nj,njc->nc", cosD, plain.astype(np.float64))[:, 0] / rgb[q][0]
        ok = (cb >= K.PRIOR_MIN_COS) & (np.maximum(n0 @ vec[q], 0.0) < K.PRIOR_MAX_GAIN * cb * 0.999)
        assert ok.mean() > 0.3
        np.testing.assert_allclose(blend[ok], want[ok], rtol=1e-4, atol=1e-6)
        below = (n0 @ vec[q] <= 0) & (cb >= K.PRIOR_MIN_COS)
        n_below += below.sum()
        assert np.all(got[below] == 0)
        if q == 5:  # exactly on acquisition light 0: the weights stay (gain 1 where it is lit)
            lit = n0 @ D[:, 0] > 1e-3
            np.testing.assert_allclose(got[lit], plain[lit], rtol=1e-5, atol=1e-7)
    assert n_below > 0
