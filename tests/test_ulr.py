"""ULR blending weights (DESIGN 10): partition of unity, the k-best rule against an independent
brute force, epipole consistency (a captured view or light gets weight 1), continuity as the
selected set changes, visibility and fallback, per-view light sets, the Numba kernels against
their NumPy twins, and an end-to-end check on the tiny virtual light stage."""

from __future__ import annotations

import numpy as np
import pytest

from srf._kernels.ulr import (
    THR_MARGIN,
    blend_weights,
    blend_weights_ref,
    camera_select,
    camera_select_ref,
    light_select,
    light_select_ref,
)
from srf.errors import InputError
from srf.impostor.surfels import pack_bits, unpack_bits
from srf.rig import PRESETS, Camera, Rig, TurntableSpec
from srf.ulr import (
    IMAGE_MARGIN_PX,
    CameraBlend,
    LightBlend,
    camera_weights,
    light_weights,
    projection_matrices,
)

TINY = PRESETS["tiny"]


@pytest.fixture(scope="module")
def rig() -> Rig:
    return TINY.rig()  # 24 views (a multiple of 8), 12 shared lights


@pytest.fixture(scope="module")
def odd_rig() -> Rig:
    """13 views (packed bits with padding), two elevations of lights (10 lights)."""
    return Rig.turntable(TurntableSpec(name="odd", camera_elevations_deg=(10.0,), steps=13,
                                       light_elevations_deg=(0.0, 45.0), light_rotations=5))


def unit(a):
    a = np.asarray(a, np.float64)
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def random_queries(rig, n, seed, density=0.5, radius=0.5):
    """Points in a ball, random unit view directions, random visibility bits (N, V) bool."""
    rng = np.random.default_rng(seed)
    p = unit(rng.normal(size=(n, 3))) * radius * rng.random((n, 1)) ** (1 / 3)
    v = unit(rng.normal(size=(n, 3)))
    bits = rng.random((n, rig.n_views)) < density
    return p.astype(np.float32), v.astype(np.float32), bits


def border_queries(rig, n, seed):
    """Points on rays of random cameras through image coordinates near the border (inside and
    outside the margin, and just outside the image), at the object's depth, viewed along that
    ray: the top-ranked camera's projection decides whether it is a candidate."""
    rng = np.random.default_rng(seed)
    c = rng.integers(0, rig.n_views, n)
    edge = rng.uniform(-0.3, 1.2, n)  # distance inside the border, pixels
    along = rng.uniform(0.5, rig.width - 0.5, n)
    side = rng.integers(0, 4, n)
    x = np.select([side == 0, side == 1, side == 2], [edge, rig.width - edge, along], along)
    y = np.select([side == 0, side == 1, side == 2], [along, along, edge], rig.height - edge)
    p, v = np.empty((n, 3)), np.empty((n, 3))
    for i in range(n):
        o, d = rig.camera(int(c[i])).rays_through(np.array([x[i]]), np.array([y[i]]))
        p[i] = o[0] + 3.8 * d[0]
        v[i] = -d[0]
    return p.astype(np.float32), v.astype(np.float32)


def rotated_light_rig(rig: Rig, deg_per_view: float = 7.0) -> Rig:
    """The rig with view c's light set turned about +Z by c * deg_per_view (lights fixed to a
    turntable camera, as in DiLiGenT-MV): per-view light sets."""
    a = np.radians(deg_per_view) * np.arange(rig.n_views)
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    d = rig.light_dir
    ld = np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)
    return Rig(K=rig.K, R=rig.R, t=rig.t, size=rig.size, light_dir=ld, light_rgb=rig.light_rgb)


# --------------------------------------------------------------------------------------------
# An independent brute force of DESIGN 10 (arccos penalties, Camera.project, per-query loops)
# --------------------------------------------------------------------------------------------


def ulr_rule(pen, k):
    """Weights of the k best of the sorted penalties pen (M,), by the written rule."""
    m = len(pen)
    thr = pen[k] if m > k else THR_MARGIN * pen[:m].max()
    p = pen[:k]
    wt = np.clip(1 - p / thr, 0, None) / np.maximum(p, 1e-12)
    return wt / wt.sum()


def brute_cameras(p, v, rig, bits, k, eye=None, rw=0.0):
    """Per query: (cams, weights, xy, fallback) by the rules, plain NumPy and float64."""
    p = np.asarray(p, np.float64)
    v = unit(v)
    N, V = len(p), rig.n_views
    xy = np.empty((V, N, 2))
    inimg = np.empty((N, V), bool)
    m = IMAGE_MARGIN_PX
    for c in range(V):
        xy[c], z = rig.camera(c).project(p)
        x, y = xy[c, :, 0], xy[c, :, 1]
        inimg[:, c] = (z > 0) & (x >= m) & (x <= rig.width - m) & (y >= m) & (y <= rig.height - m)
    out = []
    for n in range(N):
        d = rig.centers - p[n]
        dist = np.linalg.norm(d, axis=1)
        pen = np.arccos(np.clip(d @ v[n] / dist, -1, 1))
        if rw > 0:
            pen = pen + rw * np.maximum(0, dist - eye[n])
        cand = np.flatnonzero(bits[n] & inimg[n])
        fb = cand.size == 0
        if fb:
            cand = np.flatnonzero(inimg[n])
        if cand.size == 0:
            out.append((np.zeros(0, int), np.zeros(0), np.zeros((0, 2)), True))
            continue
        cand = cand[np.argsort(pen[cand], kind="stable")][: k + 1]
        w = ulr_rule(pen[cand], k)
        sel = cand[:k]
        out.append((sel, w, xy[sel, n], fb))
    return out


# --------------------------------------------------------------------------------------------
# Laws of the camera weights
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2, 4, 6])
def test_camera_weights_are_a_partition_of_unity(rig, k):
    p, v, bits = random_queries(rig, 400, seed=k)
    bits[:20] = False  # some fallback rows
    b = camera_weights(p, v, rig, pack_bits(bits), k=k)
    assert b.cam.shape == (400, k) and b.cam.dtype == np.int32
    assert b.w.shape == (400, k) and b.w.dtype == np.float32
    assert b.xy.shape == (400, k, 2) and b.xy.dtype == np.float32
    valid = b.cam >= 0
    assert np.all(b.w >= 0)
    assert np.all(b.w[~valid] == 0) and np.all(b.xy[~valid] == 0)
    np.testing.assert_allclose(b.w.sum(axis=1), 1.0, atol=1e-6)
    # valid entries come first, cameras are distinct, penalties never decrease along a row
    assert np.all(np.diff(valid.astype(int), axis=1) <= 0)
    for n in range(400):
        c = b.cam[n][valid[n]]
        assert len(set(c.tolist())) == len(c)
        d = unit(rig.centers[c] - p[n])
        ang = np.arccos(np.clip(d @ unit(v[n]), -1, 1))
        assert np.all(np.diff(ang) >= -1e-6)


@pytest.mark.parametrize("rw", [0.0, 0.4])
def test_camera_selection_follows_the_rule(odd_rig, rw):
    """The k best candidates by penalty, the (k+1)-th as threshold (1.1 x the largest when
    fewer), w ~ (1 - pen/thr)/pen: against a brute force, with sparse and empty vis rows."""
    rig = odd_rig
    k = 4
    p, v, bits = random_queries(rig, 300, seed=7)
    rng = np.random.default_rng(8)
    for n in range(60):  # rows with 0..5 visible cameras: fewer than k + 1 candidates
        bits[n] = False
        bits[n, rng.choice(rig.n_views, n % 6, replace=False)] = True
    p[200:], v[200:] = border_queries(rig, 100, seed=9)
    eye = rng.uniform(2.0, 5.0, 300)
    b = camera_weights(p, v, rig, pack_bits(bits), k=k, eye_dist=eye if rw else None,
                       resolution_weight=rw)
    ref = brute_cameras(p, v, rig, bits, k, eye, rw)
    for n, (cam, w, xy, fb) in enumerate(ref):
        got = b.cam[n][b.cam[n] >= 0]
        np.testing.assert_array_equal(got, cam, err_msg=f"query {n}")
        np.testing.assert_allclose(b.w[n, : len(cam)], w, atol=2e-6, err_msg=f"query {n}")
        np.testing.assert_allclose(b.xy[n, : len(cam)], xy, atol=1e-3)
        assert b.fallback[n] == fb
    assert b.fallback[:60].sum() == 10  # the rows with no visible camera (n % 6 == 0)


def test_resolution_term_vanishes_when_the_eye_is_farther(rig):
    p, v, bits = random_queries(rig, 200, seed=3)
    vis = pack_bits(bits)
    far = np.linalg.norm(rig.centers, axis=1).max() + 1.0  # |C - p| - eye < 0 for all cameras
    a = camera_weights(p, v, rig, vis)
    b = camera_weights(p, v, rig, vis, eye_dist=far, resolution_weight=5.0)
    np.testing.assert_array_equal(a.cam, b.cam)
    np.testing.assert_allclose(a.w, b.w, atol=2e-6)


def test_resolution_term_prefers_near_cameras():
    """Two cameras in one direction at distances 3 and 6: the angles tie, so with a resolution
    term and the eye at distance 3 the near camera wins."""
    cams = [Camera.look_at(d * unit([1.0, 0.2 * s, 0.1]), width=64, height=64)
            for d, s in [(6.0, 0.0), (3.0, 0.0), (4.0, 1.0), (4.0, -1.0)]]
    r = Rig(K=[c.K for c in cams], R=[c.R for c in cams], t=[c.t for c in cams],
            size=[[64, 64]] * 4, light_dir=np.tile([[[0.0, 0.0, 1.0]]], (4, 1, 1)),
            light_rgb=np.ones((4, 1, 3)))
    p = np.zeros((1, 3), np.float32)
    v = unit([[1.0, 0.0, 0.1]]).astype(np.float32)
    vis = pack_bits(np.ones((1, 4), bool))
    near = camera_weights(p, v, r, vis, k=1, eye_dist=3.0, resolution_weight=1.0)
    assert near.cam[0, 0] == 1
    plain = camera_weights(p, v, r, vis, k=2)
    assert set(plain.cam[0].tolist()) == {0, 1}  # the angle alone cannot tell them apart
    np.testing.assert_allclose(plain.w[0], 0.5, atol=1e-4)


@pytest.mark.parametrize("k", [1, 4, 6])
def test_view_along_a_camera_ray_gets_weight_one(rig, k):
    """Epipole consistency: v exactly toward camera c's center gives w = 1 on c, whatever the
    other cameras do, so a captured view is reproduced."""
    rng = np.random.default_rng(11)
    N = 240
    p = (unit(rng.normal(size=(N, 3))) * 0.4 * rng.random((N, 1))).astype(np.float32)
    c = rng.integers(0, rig.n_views, N)
    v = unit(rig.centers[c] - p.astype(np.float64)).astype(np.float32)
    bits = rng.random((N, rig.n_views)) < 0.6
    bits[np.arange(N), c] = True
    b = camera_weights(p, v, rig, pack_bits(bits), k=k)
    np.testing.assert_array_equal(b.cam[:, 0], c)
    assert b.w[:, 0].min() > 1 - 1e-5
    assert not b.fallback.any()


def test_invisible_cameras_never_get_weight_unless_fallback(rig):
    p, v, bits = random_queries(rig, 500, seed=5, density=0.3)
    bits[::7] = False
    b = camera_weights(p, v, rig, pack_bits(bits))
    valid = b.cam >= 0
    rows = np.nonzero(valid)[0]
    seen = bits[rows, b.cam[valid]]
    fb_entry = b.fallback[rows]
    assert np.all(seen[~fb_entry])  # selected and not fallback => visible
    assert np.all(~seen[fb_entry])  # fallback rows have no visible candidate at all
    expect_fb = ~bits.any(axis=1)
    np.testing.assert_array_equal(b.fallback, expect_fb)
    assert b.n_fallback == int(expect_fb.sum()) and b.n_fallback >= 500 // 7
    # fallback = nearest in-image cameras by penalty, ignoring visibility
    allvis = camera_weights(p, v, rig, pack_bits(np.ones_like(bits)))
    np.testing.assert_array_equal(b.cam[b.fallback], allvis.cam[b.fallback])
    np.testing.assert_array_equal(b.w[b.fallback], allvis.w[b.fallback])


def test_points_outside_every_image_get_no_camera(rig):
    p = np.array([[0.0, 0.0, 50.0], [0.0, 0.0, 0.0]], np.float32)  # far above / at the center
    v = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], np.float32)
    b = camera_weights(p, v, rig, pack_bits(np.ones((2, rig.n_views), bool)))
    assert np.all(b.cam[0] == -1) and np.all(b.w[0] == 0) and b.fallback[0]
    assert b.cam[1, 0] >= 0 and not b.fallback[1]
    assert b.n_empty == 1 and b.n_fallback == 1


def _dense(cam, w, V):
    """(N, V) weights from per-entry (N, k) camera ids and weights."""
    out = np.zeros((cam.shape[0], V))
    rows = np.broadcast_to(np.arange(cam.shape[0])[:, None], cam.shape)
    ok = cam >= 0
    np.add.at(out, (rows[ok], cam[ok]), w[ok])
    return out


def _great_circle(n, axis, start, turns=1.0):
    """n unit directions along the great circle through start about axis (float64)."""
    axis, start = unit(axis), unit(start)
    start = unit(start - axis * (start @ axis))
    other = np.cross(axis, start)
    t = np.linspace(0.0, 2 * np.pi * turns, n, endpoint=False)
    return np.cos(t)[:, None] * start + np.sin(t)[:, None] * other


def _max_jump(weights_fn, n, V):
    """Largest L1 change of the dense weights between consecutive directions of each of the
    circles (weights_fn(n) stacks circles of n directions)."""
    W = _dense(*weights_fn(n), V).reshape(-1, n, V)
    return np.abs(np.diff(W, axis=1)).sum(axis=2).max()


@pytest.mark.parametrize("sparse", [False, True])
def test_camera_weights_are_continuous_in_the_view_direction(rig, sparse):
    """Sweep v around great circles: the selected set changes many times, yet the weights move
    in steps proportional to the angular step (a jump would not shrink when the step does).
    sparse: only 3 visible cameras, fewer than k + 1 candidates (threshold 1.1 x the largest)."""
    p0 = np.array([[0.05, -0.1, 0.1]], np.float32)
    bits = np.ones((1, rig.n_views), bool)
    if sparse:
        bits[:] = False
        bits[0, [2, 3, 5]] = True
    vis = pack_bits(bits)

    def weights(n):
        v = np.concatenate([_great_circle(n, [0.3, -0.2, 1.0], [1, 0, 0]),
                            _great_circle(n, [1.0, 0.4, 0.3], [0, 0, 1])]).astype(np.float32)
        b = camera_weights(np.repeat(p0, len(v), 0), v, rig, np.repeat(vis, len(v), 0))
        return b.cam, b.w

    cam, _ = weights(4000)
    # the selected set changes (all candidates: their order, which sets the threshold)
    key = cam if sparse else np.sort(cam, axis=1)
    changes = np.count_nonzero(np.any(np.diff(key, axis=0) != 0, axis=1))
    assert changes >= (6 if sparse else 20)
    coarse = _max_jump(weights, 4000, rig.n_views)  # step 2 pi / 4000 = 1.6e-3 rad
    fine = _max_jump(weights, 16000, rig.n_views)
    assert coarse < 0.1
    assert fine < 0.4 * coarse  # ~0.25 for a Lipschitz field


def test_light_weights_are_continuous_in_the_light_direction(rig):
    def weights(n):
        l = np.concatenate([_great_circle(n, [0.1, 0.2, 1.0], [1, 0, 0.3]),
                            _great_circle(n, [1.0, -0.3, 0.2], [0, 0.2, 1])]).astype(np.float32)
        lb = light_weights(l, rig)
        return lb.light, lb.w

    light, _ = weights(4000)
    changes = np.count_nonzero(np.any(np.diff(np.sort(light, axis=1), axis=0) != 0, axis=1))
    assert changes >= 12
    coarse = _max_jump(weights, 4000, rig.n_lights)
    fine = _max_jump(weights, 16000, rig.n_lights)
    assert coarse < 0.1
    assert fine < 0.4 * coarse


# --------------------------------------------------------------------------------------------
# Lights
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 3, 5])
def test_light_weights_partition_and_epipole(rig, k):
    rng = np.random.default_rng(21)
    l = unit(rng.normal(size=(300, 3))).astype(np.float32)
    lb = light_weights(l, rig, k=k)
    assert isinstance(lb, LightBlend) and not lb.per_camera
    assert lb.light.shape == (300, k) and lb.w.shape == (300, k)
    assert np.all(lb.w >= 0) and np.all(lb.light >= 0)
    np.testing.assert_allclose(lb.w.sum(axis=1), 1.0, atol=1e-6)
    # the rule, against arccos penalties over the shared set
    D = rig.light_dir[0]
    for n in range(300):
        pen = np.arccos(np.clip(D @ unit(l[n]), -1, 1))
        order = np.argsort(pen, kind="stable")[: k + 1]
        np.testing.assert_array_equal(lb.light[n], order[:k])
        np.testing.assert_allclose(lb.w[n], ulr_rule(pen[order], k), atol=2e-6)
    # l exactly along acquisition light j: weight 1 on j
    exact = light_weights(D.astype(np.float32), rig, k=k)
    np.testing.assert_array_equal(exact.light[:, 0], np.arange(rig.n_lights))
    assert exact.w[:, 0].min() > 1 - 1e-5


def test_per_view_light_sets_depend_on_the_camera(rig):
    pv = rotated_light_rig(rig)
    assert not pv.shared_lights
    j, c0, c1 = 4, 3, 10
    l = pv.light_dir[c0, j][None].astype(np.float32)
    cams = np.array([[c0, c1, -1]], np.int32)
    lb = light_weights(l, pv, cams, k=3)
    assert lb.per_camera and lb.light.shape == (1, 3, 3)
    assert lb.light[0, 0, 0] == j and lb.w[0, 0, 0] > 1 - 1e-5  # camera c0's own light j
    assert lb.w[0, 1, 0] < 0.999  # c1's set is turned by 49 degrees: a blend, not light j alone
    assert np.all(lb.light[0, 2] == -1) and np.all(lb.w[0, 2] == 0)
    # per slot, the rule over that view's set
    for i, c in enumerate(cams[0, :2]):
        pen = np.arccos(np.clip(pv.light_dir[c] @ unit(l[0]), -1, 1))
        order = np.argsort(pen, kind="stable")[:4]
        np.testing.assert_array_equal(lb.light[0, i], order[:3])
        np.testing.assert_allclose(lb.w[0, i], ulr_rule(pen[order], 3), atol=2e-6)
    with pytest.raises(InputError, match="differ per view"):
        light_weights(l, pv)


def test_shared_lights_equal_the_per_camera_computation(rig):
    """Shared sets are computed once per query: the same as evaluating every camera's set."""
    rng = np.random.default_rng(2)
    l = unit(rng.normal(size=(200, 3)))
    cams = rng.integers(-1, rig.n_views, (200, 4)).astype(np.int32)
    l = l.astype(np.float32).astype(np.float64)
    shared = light_weights(l, rig, cams)
    D = np.ascontiguousarray(np.swapaxes(rig.light_dir, 1, 2))
    light, w = light_select(l, D, cams, 3)
    bl, bw = shared.for_cameras(4)
    ok = cams >= 0
    np.testing.assert_array_equal(light[ok], bl[ok])
    np.testing.assert_array_equal(w[ok], bw[ok])
    assert np.all(light[~ok] == -1) and np.all(w[~ok] == 0)


# --------------------------------------------------------------------------------------------
# Kernels against their NumPy twins
# --------------------------------------------------------------------------------------------


def _kernel_args(rig, p, v, bits, k, eye=None, rw=0.0):
    N = len(p)
    return (np.ascontiguousarray(p, np.float64), np.ascontiguousarray(v, np.float64),
            np.ascontiguousarray(rig.centers.T), projection_matrices(rig), float(rig.width),
            float(rig.height), IMAGE_MARGIN_PX, pack_bits(bits), k,
            np.zeros(N) if eye is None else np.asarray(eye, np.float64), float(rw))


@pytest.mark.parametrize("which", ["tiny", "odd"])
@pytest.mark.parametrize("k,rw", [(4, 0.0), (1, 0.0), (3, 0.3), (30, 0.0)])
def test_camera_kernel_matches_numpy_twin(rig, odd_rig, which, k, rw):
    r = rig if which == "tiny" else odd_rig
    p, v, bits = random_queries(r, 700, seed=k + 100 * int(rw > 0), radius=0.9)
    bits[::11] = False
    v[5] *= 3.0  # view directions need not be unit
    p[:6] = r.centers[:6] * 0.25  # one point per camera ray, in front of it
    p[100:300], v[100:300] = border_queries(r, 200, seed=k)
    p[300:400] *= 2.5  # outside some images
    eye = np.random.default_rng(1).uniform(2, 6, len(p))
    args = _kernel_args(r, p, v, bits, k, eye, rw)
    got = camera_select(*args)
    ref = camera_select_ref(*args)
    np.testing.assert_array_equal(got[0], ref[0])  # cameras
    np.testing.assert_allclose(got[1], ref[1], atol=1e-6)  # weights
    np.testing.assert_allclose(got[2], ref[2], atol=1e-4)  # projections (pixels)
    np.testing.assert_array_equal(got[3], ref[3])  # fallback
    assert got[3].sum() >= 700 // 11


def test_light_kernel_matches_numpy_twin(rig):
    pv = rotated_light_rig(rig)
    rng = np.random.default_rng(4)
    l = unit(rng.normal(size=(500, 3))) * rng.uniform(0.5, 2.0, (500, 1))
    sets = rng.integers(-1, rig.n_views, (500, 4)).astype(np.int32)
    D = np.ascontiguousarray(np.swapaxes(pv.light_dir, 1, 2))
    for k in (1, 3, 12, 20):  # 12 = L, 20 > L: padding
        got = light_select(l, D, sets, k)
        ref = light_select_ref(l, D, sets, k)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_allclose(got[1], ref[1], atol=1e-6)


def test_blend_weights_matches_numpy_twin_and_edge_cases():
    rng = np.random.default_rng(9)
    k = 4
    pen = np.sort(rng.uniform(0, 1, (400, k + 1)), axis=1)
    pen[:40, 0] = 0.0  # exactly on a camera ray
    pen[40:60] = 0.5  # all tied: uniform
    pen[60:80] = 0.0  # coincident cameras: uniform
    pen[80:100, : k + 1] = pen[80:100, :1]  # k + 1 equal penalties
    m = rng.integers(0, k + 2, 400)
    m[:100] = k + 1
    ref = blend_weights_ref(pen, m, k)
    out = np.empty(k)
    for n in range(400):
        blend_weights(pen[n], m[n], k, out)
        np.testing.assert_allclose(out, ref[n], atol=1e-12)
        nsel = min(m[n], k)
        assert np.all(out >= 0) and np.all(out[nsel:] == 0)
        assert (nsel == 0 and out.sum() == 0) or abs(out.sum() - 1) < 1e-12
    np.testing.assert_allclose(ref[:40, 0], 1.0, atol=1e-9)
    np.testing.assert_allclose(ref[40:100], 0.25)
    # one candidate (threshold 1.1 x its penalty, or 0): weight 1
    blend_weights(np.array([0.3, 9.0]), 1, 1, out[:1])
    assert out[0] == 1.0
    blend_weights(np.array([0.0, 9.0]), 1, 2, out[:2])
    assert out[0] == 1.0 and out[1] == 0.0


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def test_inputs_are_validated(rig):
    p, v, bits = random_queries(rig, 5, seed=0)
    vis = pack_bits(bits)
    bad = [
        dict(p=p[:, :2]),
        dict(v=v[:4]),
        dict(v=np.zeros_like(v)),
        dict(p=np.full_like(p, np.nan)),
        dict(vis=vis[:, :2]),
        dict(vis=vis.astype(np.int32)),
        dict(k=0),
        dict(k=True),
        dict(k=2.5),
        dict(resolution_weight=-1.0),
        dict(resolution_weight=0.5),  # needs eye_dist
        dict(resolution_weight=0.5, eye_dist=np.ones(4)),
        dict(rig="tiny"),
    ]
    for kw in bad:
        args = dict(p=p, v=v, rig=rig, vis=vis) | kw
        with pytest.raises(InputError):
            camera_weights(**args)
    l = v
    for args, kw in [((l[:, :2], rig), {}), ((l, rig), dict(k=0)),
                     ((l, rig), dict(cams=np.zeros((4, 2), np.int32))),
                     ((l, rig), dict(cams=np.full((5, 2), rig.n_views, np.int32))),
                     ((l, rig), dict(cams=np.zeros((5, 2)))), ((np.zeros((5, 3)), rig), {})]:
        with pytest.raises(InputError):
            light_weights(*args, **kw)
    per_cam = LightBlend(np.zeros((5, 2, 3), np.int32), np.zeros((5, 2, 3), np.float32))
    with pytest.raises(InputError):
        per_cam.for_cameras(3)


# --------------------------------------------------------------------------------------------
# The virtual light stage
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def doll_impostor():
    from srf.capture.scenes import builtin_scene
    from srf.capture.stage import DirectionalLights, LightStage
    from srf.impostor.surfels import build_impostor

    rig = TINY.rig()
    stage = LightStage(builtin_scene("doll"), spp=TINY.spp)
    masks = np.stack([
        stage.render(rig.camera(c), DirectionalLights(rig.light_dir[c, :1])).mask
        for c in range(rig.n_views)
    ])
    surfels, _, _ = build_impostor(rig, masks, TINY.hull_resolution, TINY.surfel_spacing_px)
    return rig, surfels


def test_captured_views_and_lights_are_selected_alone(doll_impostor):
    """For surfels visible in camera c, v toward C_c and l along acquisition light j select
    camera c and light j with weight 1, and xy is camera c's projection of p0: the look-ups
    that reproduce the captured image R[c, j]."""
    rig, s = doll_impostor
    bits = unpack_bits(s.vis, rig.n_views)
    rng = np.random.default_rng(0)
    idx, cams = [], []
    for c in range(rig.n_views):
        seen = np.flatnonzero(bits[:, c])
        assert seen.size > 50  # the doll is seen by every camera
        pick = rng.choice(seen, 12, replace=False)
        idx.append(pick)
        cams.append(np.full(12, c))
    idx, cams = np.concatenate(idx), np.concatenate(cams)
    p0 = s.p0[idx]
    v = unit(rig.centers[cams] - p0.astype(np.float64)).astype(np.float32)
    b = camera_weights(p0, v, rig, s.vis[idx])
    np.testing.assert_array_equal(b.cam[:, 0], cams)
    assert b.w[:, 0].min() > 1 - 1e-5 and not b.fallback.any()
    for c in range(rig.n_views):
        sel = cams == c
        xy, _ = rig.camera(c).project(p0[sel])
        np.testing.assert_allclose(b.xy[sel, 0], xy, atol=1e-3)
    j = (5 * cams + 1) % rig.n_lights
    lb = light_weights(rig.light_dir[cams, j].astype(np.float32), rig, b.cam)
    np.testing.assert_array_equal(lb.light[:, 0], j)
    assert lb.w[:, 0].min() > 1 - 1e-5
    # and with a query between two views, the blend uses visible cameras only
    mid = unit(rig.centers[cams] + rig.centers[(cams + 3) % rig.n_views] - 2 * p0)
    bm = camera_weights(p0, mid.astype(np.float32), rig, s.vis[idx])
    ok = bm.cam >= 0
    assert np.all(bits[idx][np.nonzero(ok)[0], bm.cam[ok]] | bm.fallback[np.nonzero(ok)[0]])
    assert isinstance(bm, CameraBlend)
