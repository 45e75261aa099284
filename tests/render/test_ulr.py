"""ULR blending weights (design §10): partition of unity, the k-best rule against an independent
brute force, epipole consistency (a captured view or light gets weight 1), continuity as the
selected set changes, visibility and fallback, per-view light sets, the Numba kernels against
their NumPy twins, an end-to-end check on the tiny virtual light stage, and the fast search
(direction index) against the brute force: bit-for-bit equal on random rigs and queries."""

from __future__ import annotations

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from srf._kernels import ulr as kern
from srf._kernels.ulr import (
    THR_MARGIN,
    blend_weights,
    blend_weights_ref,
    camera_select,
    camera_select_fast,
    camera_select_fast_ref,
    camera_select_ref,
    light_select,
    light_select_fast,
    light_select_fast_ref,
    light_select_ref,
)
from srf.errors import InputError
from srf.impostor.surfels import pack_bits, unpack_bits
from srf.rig import PRESETS, Camera, Rig, TurntableSpec
from srf.render.ulr import (
    IMAGE_MARGIN_PX,
    CameraBlend,
    DirectionIndex,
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
# An independent brute force of design §10 (arccos penalties, Camera.project, per-query loops)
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


def test_one_light_ranking_for_every_order_of_candidates():
    """kern._rank_lights, the selection of every light kernel: the k + 1 smallest (key, index)
    of the candidates in any order, their directions gathered from D or passed as rows; ties
    keep the lower index, nan and +inf keys never enter."""
    rng = np.random.default_rng(12)
    L = 40
    D = unit(rng.normal(size=(L, 3)))
    D[10:20] = D[3]  # tied keys
    D[25] = [0.0, 1.0, 0.0]  # 0 x inf: a nan key for the infinite query
    D = np.ascontiguousarray(D.T)
    kb = np.empty(L)
    for trial in range(300):
        kk = int(rng.integers(1, 8))
        l = rng.normal(size=3) * rng.uniform(0.1, 3.0)
        if trial % 3 == 0:
            l = D[:, 3] * 2.0  # many equal keys at the top
        nc = int(rng.integers(1, L + 1))
        ids = rng.permutation(L)[:nc].astype(np.int32)
        if trial % 50 == 1:  # +-inf and nan keys, fewer of them below +inf than kk
            l = np.array([np.inf, 0.0, 0.0])
            kk, nc = 7, 8
            ids = rng.permutation(np.r_[25, rng.permutation(np.r_[:25, 26:L])[:7]]).astype(np.int32)
        with np.errstate(invalid="ignore"):
            key = -(l[0] * D[0] + l[1] * D[1] + l[2] * D[2])
        c = ids[key[ids] < np.inf]
        want = c[np.lexsort((c, key[c]))][:kk]
        for gather in (True, False):
            Dc = D if gather else np.ascontiguousarray(D[:, ids])
            sk = np.empty(kk)
            sc = np.empty(kk, np.int64)
            m = kern._rank_lights(l[0], l[1], l[2], Dc, ids, nc, gather, kk, kb, sk, sc)
            assert m == len(want)
            np.testing.assert_array_equal(sc[:m], want)
            np.testing.assert_array_equal(sk[:m], key[want])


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
    # the twin takes fewer columns than k + 1 (ranks >= m are ignored)
    mq = np.minimum(m, 3)
    np.testing.assert_array_equal(blend_weights_ref(pen[:, :3], mq, k), blend_weights_ref(pen, mq, k))
    # without the 1 / pen factor (the environment map's projection): w ~ 1 - pen / thr
    full = np.nonzero(m > k)[0][-50:]
    r = 1.0 - pen[full, :k] / pen[full, k:]
    np.testing.assert_allclose(blend_weights_ref(pen[full], m[full], k, epipole=False),
                               r / r.sum(axis=1, keepdims=True), rtol=1e-12)
    np.testing.assert_allclose(blend_weights_ref(pen[40:100], m[40:100], k, epipole=False), 0.25)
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


# --------------------------------------------------------------------------------------------
# The fast search (direction index) against the brute force
# --------------------------------------------------------------------------------------------


def _assert_same_cameras(a: CameraBlend, b: CameraBlend, msg=""):
    """Bit-for-bit equality of two camera blends."""
    for name in ("cam", "w", "xy", "fallback"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, f"{name} {msg}"
        bad = np.nonzero(~np.all((x == y).reshape(len(x), -1), axis=1))[0]
        assert bad.size == 0, f"{name} differs at queries {bad[:10]} {msg}"


def _random_rig(rng, V: int, kind: str, n_lights: int = 12, light_sets: int = 1) -> Rig:
    """A turntable-like rig (rings of cameras on a sphere) or cameras at random positions and
    distances looking near the origin, with duplicated cameras (exact key ties) and random
    light sets (light_sets distinct ones among the views)."""
    size = int(rng.choice([32, 64, 96]))
    if kind == "turntable":
        ne = int(rng.integers(1, 7))
        spec = TurntableSpec(
            camera_elevations_deg=tuple(np.sort(rng.uniform(-80, 80, ne)).round(3)),
            steps=max(1, V // ne), distance=float(rng.uniform(1.6, 8.0)),
            fov_deg=float(rng.uniform(25, 70)), width=size, height=size)
        r = Rig.turntable(spec)
        K, R, t = r.K, r.R, r.t
    else:
        eyes = unit(rng.normal(size=(V, 3))) * rng.uniform(1.3, 8.0, (V, 1))
        cams = [Camera.look_at(e, rng.normal(scale=0.2, size=3), fov_deg=float(rng.uniform(25, 70)),
                               width=size, height=size) for e in eyes]
        K = np.stack([c.K for c in cams])
        R = np.stack([c.R for c in cams])
        t = np.stack([c.t for c in cams])
        dup = rng.integers(0, V, (V // 10, 2))  # coincident cameras: keys tie exactly
        K[dup[:, 1]], R[dup[:, 1]], t[dup[:, 1]] = K[dup[:, 0]], R[dup[:, 0]], t[dup[:, 0]]
    V = len(K)
    sets = unit(rng.normal(size=(light_sets, n_lights, 3)))
    if n_lights > 3:
        sets[:, 1] = sets[:, 0]  # duplicated light: exact ties
        sets[:, 2] = -sets[:, 0]
        # 1e-4 rad from light 0: with the norms below, the brute force's key -l.d ranks them
        # differently from their angles
        sets[:, 3] = unit(sets[:, 0] + rng.normal(scale=1e-4, size=(light_sets, 3)))
    # stored directions are unit only to 1e-6 (Rig.validate)
    sets *= 1.0 + rng.uniform(-9e-7, 9e-7, sets.shape[:2] + (1,))
    light_dir = sets[rng.integers(0, light_sets, V)]
    return Rig(K=K, R=R, t=t, size=[[size, size]] * V, light_dir=light_dir,
               light_rgb=np.ones(light_dir.shape))


def _special_directions(rng, n):
    """Directions on cube-map cell boundaries, edges and corners, and axis directions."""
    base = np.array([[1, 0, 0], [0, -1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 1], [-1, 1, 1],
                     [0.5, 1, 0], [1, 0.25, -0.75], [-1, 0.125, 0.5], [1, 1, 1e-9]], np.float64)
    return base[rng.integers(0, len(base), n)] * rng.choice([-1.0, 1.0], (n, 3))


def _random_camera_queries(rng, rig, n):
    """Points in the unit ball (a few at the center, outside it and near cameras) and view
    directions: random, exactly toward a camera, exactly between two cameras (ties), on cube
    cell boundaries; not always unit. Visibility rows from none to all."""
    C = rig.centers
    V = len(C)
    p = unit(rng.normal(size=(n, 3))) * rng.random((n, 1)) ** (1 / 3)
    p[: n // 20] = 0.0
    far = rng.random(n) < 0.05
    p[far] *= rng.uniform(1.0, 3.0, (far.sum(), 1))
    near = np.nonzero(rng.random(n) < 0.02)[0]
    p[near] = C[rng.integers(0, V, near.size)] * rng.uniform(0.6, 1.0, (near.size, 1))
    kind = rng.integers(0, 4, n)
    v = unit(rng.normal(size=(n, 3)))
    a, b = rng.integers(0, V, n), rng.integers(0, V, n)
    toward = C[a] - p
    v[kind == 1] = toward[kind == 1]
    between = unit(C[a] - p) + unit(C[b] - p)
    ok = (kind == 2) & (np.linalg.norm(between, axis=1) > 1e-6)
    v[ok] = between[ok]
    v[kind == 3] = _special_directions(rng, int((kind == 3).sum()))
    v *= rng.choice([1.0, 1.0, 1e-3, 37.0], (n, 1))
    if rng.random() < 0.5:  # the renderer passes float32 arrays
        p, v = p.astype(np.float32), v.astype(np.float32)
    density = rng.choice([0.0, 0.02, 0.3, 0.7, 1.0], n)
    bits = rng.random((n, V)) < density[:, None]
    return p, v, pack_bits(bits)


@settings(max_examples=100, derandomize=True, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), V=st.sampled_from([3, 13, 40, 96, 200, 432]),
       kind=st.sampled_from(["turntable", "random"]), k=st.integers(1, 8),
       cells=st.sampled_from([1, 3, 8, 16, 24]), prefix=st.sampled_from([None, 4, 16, 1000]),
       res=st.booleans())
def test_fast_cameras_equal_brute_force(seed, V, kind, k, cells, prefix, res):
    """Property: on random rigs (turntables and scattered cameras, V up to 432), random
    visibility and points, view directions at random, exactly along camera directions, exactly
    between two cameras and on cell boundaries, k in 1..8, with and without the resolution
    term, and indexes of any resolution and list length (so lists run out and full lists get
    walked to the end), the fast search returns the brute force's cameras, weights, projections
    and fallback flags bit for bit."""
    rng = np.random.default_rng(seed)
    rig = _random_rig(rng, V, kind)
    center = (0.0, 0.0, 0.0) if rng.random() < 0.7 else tuple(rng.normal(scale=0.3, size=3))
    idx = DirectionIndex(rig, cells=cells, prefix=prefix, center=center)
    n = 300
    p, v, vis = _random_camera_queries(rng, rig, n)
    kw = {}
    if res:
        kw = dict(eye_dist=rng.uniform(0.5, 9.0, n), resolution_weight=float(rng.uniform(0.01, 2)))
    brute = camera_weights(p, v, rig, vis, k=k, method="brute", **kw)
    fast = camera_weights(p, v, rig, vis, k=k, method="fast", index=idx, **kw)
    _assert_same_cameras(fast, brute, f"(seed {seed})")


@settings(max_examples=60, derandomize=True, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), L=st.sampled_from([1, 2, 5, 12, 60, 80]),
       k=st.integers(1, 8), cells=st.sampled_from([1, 4, 16, 32]), sets=st.sampled_from([1, 1, 3]))
def test_fast_lights_equal_brute_force(seed, L, k, cells, sets):
    """Property: random light sets (with duplicated and opposite lights), queries at random,
    exactly along a light, exactly between two lights (ties), on cell boundaries, not unit;
    shared and per-view light sets: the fast search returns the brute force's lights and
    weights bit for bit."""
    rng = np.random.default_rng(seed)
    rig = _random_rig(rng, 24, "random", n_lights=L, light_sets=sets)
    idx = DirectionIndex(rig, light_cells=cells)
    n = 400
    D = rig.light_dir[0]
    l = unit(rng.normal(size=(n, 3)))
    kind = rng.integers(0, 4, n)
    a, b = rng.integers(0, L, n), rng.integers(0, L, n)
    l[kind == 1] = D[a[kind == 1]]
    if L > 3:
        near = rng.random(n) < 0.2  # between lights 0 and 3
        l[near] = unit(D[0] + rng.uniform(0, 1, (int(near.sum()), 1)) * (D[3] - D[0]))
    mid = D[a] + D[b]
    ok = (kind == 2) & (np.linalg.norm(mid, axis=1) > 1e-6)
    l[ok] = mid[ok]
    l[kind == 3] = _special_directions(rng, int((kind == 3).sum()))
    l *= rng.choice([1.0, 1e-3, 50.0], (n, 1))
    cams = rng.integers(-1, rig.n_views, (n, 3)).astype(np.int32)
    brute = light_weights(l, rig, cams, k=k, method="brute")
    fast = light_weights(l, rig, cams, k=k, method="fast", index=idx)
    assert fast.per_camera == (not rig.shared_lights)
    np.testing.assert_array_equal(fast.light, brute.light)
    np.testing.assert_array_equal(fast.w, brute.w)


def test_fast_search_skips_most_cameras_on_a_turntable():
    """On a 432-camera turntable (the doll preset's layout), queries from a convex object's
    surface are decided by the index (not by the brute-force fallback), with the same
    results."""
    rig = Rig.turntable(TurntableSpec(camera_elevations_deg=(-15.0, 0.0, 15.0, 35.0, 55.0, 75.0),
                                      steps=72, width=64, height=64))
    rng = np.random.default_rng(3)
    n = 2000
    nrm = unit(rng.normal(size=(n, 3)))
    p = nrm * rng.uniform(0.0, 0.9, (n, 1))
    v = unit(rng.normal(size=(n, 3)))
    v = np.where(np.sum(v * nrm, axis=1, keepdims=True) < 0, -v, v)
    bits = np.einsum("ncj,nj->nc", rig.centers[None] - p[:, None], nrm) > 0
    args = (p, v, np.ascontiguousarray(rig.centers.T), projection_matrices(rig), 64.0, 64.0,
            IMAGE_MARGIN_PX, pack_bits(bits), 4, np.zeros(n), 0.0)
    idx = DirectionIndex(rig)
    cell_cams, cell_lb, r_min = idx.camera_tables()
    got = camera_select_fast(*args, idx.cells, cell_cams, cell_lb, idx.center, r_min)
    ref = camera_select(*args)
    for a, b in zip(got[:4], ref):
        np.testing.assert_array_equal(a, b)
    path = got[4]
    assert np.mean(path == kern.PATH_FAST) > 0.95
    assert not np.any(path == kern.PATH_FAR)


# --------------------------------------------------------------------------------------------
# The fast kernels and their parts against the NumPy twins; the bounds they rely on
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["tiny", "odd", "scattered"])
@pytest.mark.parametrize("k,rw,prefix", [(4, 0.0, None), (1, 0.0, 6), (3, 0.3, None), (6, 0.0, 3),
                                         (30, 0.0, None)])
def test_fast_camera_kernel_matches_numpy_twin(rig, odd_rig, which, k, rw, prefix):
    r = {"tiny": rig, "odd": odd_rig}.get(which)
    if r is None:
        r = _random_rig(np.random.default_rng(5), 60, "random")
    p, v, bits = random_queries(r, 700, seed=k + 7, radius=0.9)
    bits[::11] = False
    bits[1::13] = False
    bits[1::13, 3] = True  # one visible camera
    v[5] *= 3.0
    p[:6] = r.centers[:6] * 0.25
    p[100:300], v[100:300] = border_queries(r, 200, seed=k)
    p[300:400] *= 2.5  # outside some images
    p[400:410] = r.centers[:10] * 1.2  # beyond the index's domain
    eye = np.random.default_rng(1).uniform(2, 6, len(p))
    idx = DirectionIndex(r, cells=8, prefix=prefix)
    cell_cams, cell_lb, r_min = idx.camera_tables()
    args = _kernel_args(r, p, v, bits, k, eye, rw) + (idx.cells, cell_cams, cell_lb, idx.center,
                                                      r_min)
    got = camera_select_fast(*args)
    ref = camera_select_fast_ref(*args)
    np.testing.assert_array_equal(got[0], ref[0])  # cameras
    np.testing.assert_allclose(got[1], ref[1], atol=1e-6)  # weights
    np.testing.assert_allclose(got[2], ref[2], atol=1e-4)  # projections (pixels)
    np.testing.assert_array_equal(got[3], ref[3])  # fallback
    np.testing.assert_array_equal(got[4], ref[4])  # which queries the index decided
    assert np.any(got[4] == kern.PATH_FAR)
    if prefix is not None and prefix <= k:  # lists shorter than k + 1 never decide
        assert np.all(got[4] != kern.PATH_FAST)
    elif prefix is None:
        assert np.mean(got[4] == kern.PATH_FAST) > 0.5
    else:  # short lists: some queries decided, others handed to the brute force
        assert np.any(got[4] == kern.PATH_FAST) and np.any(got[4] == kern.PATH_EXHAUSTED)
    brute = camera_select(*args[:11])  # and the kernel equals the brute force bit for bit
    for a, b in zip(got[:4], brute):
        np.testing.assert_array_equal(a, b)


def test_fast_light_kernel_matches_numpy_twin(rig):
    pv = rotated_light_rig(rig)
    idx = DirectionIndex(pv, light_cells=8)
    rng = np.random.default_rng(4)
    l = unit(rng.normal(size=(500, 3))) * rng.uniform(0.5, 2.0, (500, 1))
    l[:5] = _special_directions(rng, 5)
    l[5] = [1e-60, 0.0, 0.0]  # |l|^2 below the index's domain: all lights
    sets = rng.integers(-1, rig.n_views, (500, 4)).astype(np.int32)
    D = np.ascontiguousarray(np.swapaxes(pv.light_dir, 1, 2))
    for k in (1, 3, 12, 20):  # 12 = L, 20 > L: padding
        cand, count = idx.light_tables(k)
        got = light_select_fast(l, D, sets, k, idx.light_cells, idx.set_of, cand, count)
        ref = light_select_fast_ref(l, D, sets, k, idx.light_cells, idx.set_of, cand, count)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_allclose(got[1], ref[1], atol=1e-6)
        brute = light_select(l, D, sets, k)
        np.testing.assert_array_equal(got[0], brute[0])
        np.testing.assert_array_equal(got[1], brute[1])


def test_cube_cells_cover_their_directions():
    """The binning of a direction matches its twin, and every direction lies within its cell's
    radius of the cell's center (the bound all candidate lists rest on), including directions
    on cell edges, cube edges and corners."""
    rng = np.random.default_rng(0)
    for n in (1, 3, 16, 32):
        d = np.concatenate([unit(rng.normal(size=(20000, 3))), _special_directions(rng, 2000),
                            unit(rng.normal(size=(2000, 3))).round(1) + 1e-300])
        d = d[np.linalg.norm(d, axis=1) > 0]
        g = np.array([kern.cube_cell(*x, n) for x in d[:3000]])
        gr = kern.cube_cell_ref(d, n)
        np.testing.assert_array_equal(g, gr[:3000])
        centers, radii = kern.cube_cells(n)
        assert centers.shape == (6 * n * n, 3) and gr.min() >= 0 and gr.max() < 6 * n * n
        ang = np.arccos(np.clip(np.sum(unit(d) * centers[gr], axis=1), -1, 1))
        assert np.all(ang <= radii[gr])


def test_bound_functions_are_upper_bounds():
    """acos_upper and asin_upper (cheap stand-ins for libm in the stop rule and the point's
    angular offset) bound acos and asin from above, tightly; the stop angle matches its twin."""
    x = np.concatenate([np.linspace(-1, 1, 200001), [-1.0, 0.0, 1.0, 1 - 1e-12, -1 + 1e-12]])
    up = kern.acos_upper_ref(x)
    assert np.all(up >= np.arccos(x)) and np.all(up - np.arccos(x) < 2e-7)
    for xi in x[::997]:
        assert kern.acos_upper(xi) == pytest.approx(kern.acos_upper_ref(xi), abs=1e-15)
    worst = np.linspace(-2.0, 2.0, 41).astype(np.float32)
    for use_res in (False, True):
        got = [kern.camera_stop_angle(w, 1.7, use_res) for w in worst]
        np.testing.assert_allclose(got, kern.camera_stop_angle_ref(worst, 1.7, use_res), atol=1e-15)
    s = np.linspace(0, kern.R_FAR, 100001)
    assert np.all(kern.asin_upper_ref(s) >= np.arcsin(s))
    assert kern.asin_upper(0.3) == pytest.approx(kern.asin_upper_ref(0.3), abs=1e-15)
    assert np.all(kern.asin_upper_ref(s[s <= 0.3]) - np.arcsin(s[s <= 0.3]) < 1e-5)


def test_float32_keys_stay_within_the_stated_rounding():
    """The stop rule allows KEY_EPS_REL |v|^2 of float32 rounding in the angle-only key and
    KEY_EPS_ANGLE rad in the resolution mode's acos key: check both against float64 angles of
    the same float32 inputs, with angles near 0 and pi (where acos is steepest), points near
    and far, and non-unit v."""
    rng = np.random.default_rng(2)
    V, n = 64, 4000
    C = (unit(rng.normal(size=(V, 3))) * rng.uniform(1.2, 9.0, (V, 1))).T.copy()
    p = unit(rng.normal(size=(n, 3))) * rng.uniform(0, 1.19, (n, 1))
    v = unit(rng.normal(size=(n, 3)))
    c = rng.integers(0, V, n)
    along = rng.random(n) < 0.5
    jit = rng.normal(scale=rng.choice([0, 1e-7, 1e-4, 1e-2], n)[:, None], size=(n, 3))
    v[along] = (C.T[c] - p + jit)[along] * rng.choice([1, -1], (int(along.sum()), 1))
    v *= rng.choice([1.0, 1e-3, 40.0], (n, 1))
    C32 = C.astype(np.float32).astype(np.float64)
    p32 = p.astype(np.float32).astype(np.float64)
    v32 = v.astype(np.float32).astype(np.float64)
    d = C32.T[None, :, :] - p32[:, None, :]
    ang = kern._angle_ref(v32[:, None, :], d)
    vv = np.sum(v32 * v32, axis=1)[:, None]
    key = kern._camera_keys_ref(C, p, v, np.zeros(n), 0.0).astype(np.float64)
    exact = -vv * np.cos(ang) * np.abs(np.cos(ang))
    err = np.abs(key - exact) / vv
    assert err.max() < kern.KEY_EPS_REL / 2
    keyr = kern._camera_keys_ref(C, p, v, np.full(n, 1e9), 1e-3).astype(np.float64)
    _, vn32, _ = kern._query_f32_ref(p, v, 1.0)
    angr = kern._angle_ref(vn32[:, None, :], d)
    assert np.abs(keyr - angr).max() < kern.KEY_EPS_ANGLE / 2


def test_direction_index_api():
    rig = TINY.rig()
    DirectionIndex.clear_cache()
    assert DirectionIndex.cached(rig) is None
    idx = DirectionIndex.for_rig(rig)
    assert DirectionIndex.for_rig(TINY.rig()) is idx  # keyed by content, not identity
    assert DirectionIndex.cached(rig) is idx
    assert idx.nbytes == 0  # tables are built on first use
    assert idx.n_light_sets == 1 and idx.set_of.shape == (rig.n_views,)
    cams, lb, r_min = idx.camera_tables()
    assert cams.shape == lb.shape == (6 * idx.cells**2, rig.n_views) and idx.nbytes > 0
    assert np.all(np.diff(lb, axis=1) >= 0) and r_min == pytest.approx(4.0, rel=1e-6)
    every = np.broadcast_to(np.arange(rig.n_views), cams.shape)
    assert np.array_equal(np.sort(cams, axis=1), every)  # 24 views <= prefix: complete lists
    moved = Rig(K=rig.K, R=rig.R, t=rig.t + 0.01, size=rig.size, light_dir=rig.light_dir,
                light_rgb=rig.light_rgb)
    assert DirectionIndex.for_rig(moved) is not idx
    assert DirectionIndex.for_rig(rotated_light_rig(rig)).n_light_sets == rig.n_views
    p, v, bits = random_queries(rig, 50, seed=1)
    vis = pack_bits(bits)
    with pytest.raises(InputError, match="method"):
        camera_weights(p, v, rig, vis, method="kd-tree")
    with pytest.raises(InputError, match="different rig"):
        camera_weights(p, v, rig, vis, index=DirectionIndex.for_rig(moved))
    with pytest.raises(InputError, match="DirectionIndex"):
        camera_weights(p, v, rig, vis, index="tiny")
    with pytest.raises(InputError, match="method"):
        light_weights(v, rig, method="nope")
    with pytest.raises(InputError):
        DirectionIndex(rig, cells=0)
    with pytest.raises(InputError):
        DirectionIndex(rig, prefix=0)
    # every method gives the same blend
    blends = [camera_weights(p, v, rig, vis, method=m) for m in ("brute", "fast", "auto")]
    _assert_same_cameras(blends[1], blends[0])
    _assert_same_cameras(blends[2], blends[0])
    lb = [light_weights(v, rig, k=4, method=m) for m in ("brute", "fast", "auto")]
    for other in lb[1:]:
        np.testing.assert_array_equal(other.light, lb[0].light)
        np.testing.assert_array_equal(other.w, lb[0].w)


@numba.njit
def _atan2_many(s, c, out):
    for i in range(s.shape[0]):
        out[i] = kern._atan2_pos(s[i], c[i])


def test_angle_arctangent_is_atan2_to_a_few_ulps_and_its_twin_bit_for_bit():
    """The penalties' arctangent (a polynomial after an octant reduction) against NumPy's
    atan2 over the whole half turn, at tiny angles (where the penalties need relative accuracy)
    and at the octant edges; the NumPy twin computes the same bits."""
    rng = np.random.default_rng(31)
    t = np.concatenate([rng.uniform(0, np.pi, 200_000), np.geomspace(1e-300, 1e-2, 500),
                        np.pi - np.geomspace(1e-15, 1e-2, 500),
                        np.pi / 8 * np.arange(9) + rng.uniform(-1e-9, 1e-9, 9)])
    t = np.clip(t, 0.0, np.pi)
    r = rng.uniform(1e-3, 1e3, len(t))
    s, c = r * np.sin(t), r * np.cos(t)
    s, c = np.append(s, 0.0), np.append(c, 0.0)
    got = np.empty_like(s)
    _atan2_many(s, c, got)
    ref = np.arctan2(s, c)
    assert np.abs(got - ref).max() < 2e-15
    small = ref < 1e-2
    assert (np.abs(got - ref)[small] / np.maximum(ref[small], 1e-300)).max() < 4e-15
    assert got[-1] == 0.0
    np.testing.assert_array_equal(kern._atan2_pos_ref(s, c), got)
