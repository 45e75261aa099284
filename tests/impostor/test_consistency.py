"""Photo-consistency of the visibility bits (srf.impostor.consistency, srf._kernels.consistency)."""

import numpy as np
import pytest

from srf._kernels.consistency import pair_scores, pair_scores_ref
from srf.impostor import consistency as pc
from srf.impostor.surfels import unpack_bits

LOG_DARK = np.float32(np.log(pc.DARK_RATIO))
TOL = np.float32(pc.CHROMA_TOLERANCE)
FLOOR = np.float32(1e-3)


def _scores(rgbs, ok=None, weight=None, min_cams=pc.MIN_CAMERAS, kernel=pair_scores):
    """Scores of one surfel's pairs with colours rgbs (n, 3)."""
    rgb = np.asarray(rgbs, np.float32)
    n = len(rgb)
    ok = np.ones(n, bool) if ok is None else np.asarray(ok, bool)
    weight = np.ones(n, np.float32) if weight is None else np.asarray(weight, np.float32)
    return kernel(np.array([0, n], np.int64), rgb, weight, ok, FLOOR, LOG_DARK, TOL, min_cams)


def _random_csr(rng, N=300, max_pairs=40):
    counts = rng.integers(0, max_pairs, N)
    start = np.zeros(N + 1, np.int64)
    np.cumsum(counts, out=start[1:])
    P = int(start[-1])
    base = rng.uniform(0.05, 1.0, (N, 3))
    rgb = np.repeat(base, counts, axis=0) * rng.lognormal(0, 0.3, (P, 1))
    out = rng.random(P) < 0.15  # outliers: another surface's colour, or much darker
    rgb[out] = rng.uniform(0.0, 1.0, (out.sum(), 3)) * rng.choice([1.0, 0.05], (out.sum(), 1))
    weight = rng.uniform(0, 1, P) * (rng.random(P) > 0.1)
    ok = rng.random(P) > 0.1
    return start, rgb.astype(np.float32), weight.astype(np.float32), ok


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_matches_numpy_twin(seed):
    start, rgb, weight, ok = _random_csr(np.random.default_rng(seed))
    args = (start, rgb, weight, ok, FLOOR, LOG_DARK, TOL, pc.MIN_CAMERAS)
    a, b = pair_scores(*args), pair_scores_ref(*args)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert (a > 1).any() and (a <= 1).any()


def test_consistent_colours_score_zero():
    s = _scores([[0.3, 0.2, 0.1]] * 8)
    np.testing.assert_allclose(s, 0.0, atol=1e-6)


def test_another_hue_disagrees_and_a_highlight_does_not():
    gold = np.array([0.6, 0.4, 0.1])
    blue = np.array([0.3, 0.3, 0.6])  # the dress seen instead of the belt
    highlight = 2.0 * gold + 0.8  # the same surface with a white specular lobe added
    s = _scores([gold] * 6 + [blue, highlight, 3.0 * gold])
    assert s[6] > 1.0  # another surface
    assert s[7] <= 1.0 and s[8] <= 1.0  # view dependence of the surfel's own reflectance is kept
    assert np.all(s[:6] < 1e-5)


def test_much_darker_disagrees_and_shading_variation_does_not():
    c = np.array([0.4, 0.3, 0.2])
    s = _scores([c] * 6 + [c / 5.0, c / 2.0])
    assert s[6] > 1.0  # a crease or an occluder's shadowed side
    assert s[7] <= 1.0


def test_untested_pairs_are_kept_and_do_not_vote():
    c = np.array([0.4, 0.3, 0.2])
    other = np.array([0.1, 0.3, 0.6])
    # five untested pairs of another colour would outvote the surfel's own if they were counted
    s = _scores([other] * 5 + [c] * 4 + [other], ok=[False] * 5 + [True] * 5)
    assert np.all(s[:5] == 0.0)
    assert s[9] > 1.0 and np.all(s[5:9] < 1e-5)


def test_the_weights_choose_the_reference():
    a, b = np.array([0.5, 0.3, 0.1]), np.array([0.1, 0.3, 0.6])
    s = _scores([a, a, b, b, b], weight=[1.0, 1.0, 0.1, 0.1, 0.1], min_cams=0)
    assert np.all(s[:2] < 1e-5) and np.all(s[2:] > 1.0)  # squarely seen cameras outweigh grazing ones
    s = _scores([a, a, b, b, b], weight=[0.0] * 5, min_cams=0)  # all grazing: equal weights
    assert np.all(s[2:] < 1e-5) and np.all(s[:2] > 1.0)


@pytest.mark.parametrize("kernel", [pair_scores, pair_scores_ref])
def test_every_surfel_keeps_its_most_consistent_cameras(kernel):
    c = np.array([0.4, 0.3, 0.2])
    rgbs = [c, c * 0.01, c * 0.02, c * 0.05, [0.0, 0.0, 0.9]]
    s = _scores(rgbs, weight=[0.01, 1, 1, 1, 1], kernel=kernel)  # the outliers' median decides
    assert np.count_nonzero(s <= 1.0) == pc.MIN_CAMERAS
    s2 = _scores(rgbs[:2], kernel=kernel)  # fewer pairs than MIN_CAMERAS: all kept
    assert np.all(s2 <= 1.0)


def test_irradiance_directional_and_near():
    from srf.rig import Rig, directions_of, get_preset

    r = get_preset("tiny").rig()
    p = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.2]])
    n = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    e = pc.irradiance(r, 3, p, n)
    want = np.maximum(n @ r.light_dir[3].T, 0) @ r.light_rgb[3] / r.n_lights
    np.testing.assert_allclose(e, want)
    pos = 2.0 * r.light_dir
    near = Rig(K=r.K, R=r.R, t=r.t, size=r.size, light_dir=directions_of(pos), light_rgb=r.light_rgb,
               name="near", meta=r.meta, light_pos=pos)
    e = pc.irradiance(near, 3, p, n)
    d = pos[3][None] - p[:, None]
    r2 = (d ** 2).sum(-1)
    want = (np.maximum((d * n[:, None]).sum(-1), 0) / np.sqrt(r2) / r2) @ r.light_rgb[3] / r.n_lights
    np.testing.assert_allclose(e, want)


def test_build_refines_the_hull_bits(tiny_store):
    """The built store keeps the hull's bits (vis) and their photo-consistent subset (vis_own):
    never a bit added, each surfel keeps min(MIN_CAMERAS, its hull cameras), and the record says
    what was dropped."""
    from srf.impostor.surfels import compute_visibility
    from srf.store import SrfStore

    st = SrfStore.open(tiny_store)
    sf = st.surfels()
    rec = st.stage("impostor")["photo_consistency"]
    assert rec["enabled"] and rec["pairs"] >= rec["tested"] > 0
    assert 0 < rec["dropped"] < 0.2 * rec["pairs"]
    hv, hf = st.group["impostor/hull_vertices"][:], st.group["impostor/hull_faces"][:]
    np.testing.assert_array_equal(sf.vis, compute_visibility(sf, st.rig, hv, hf))
    hull = unpack_bits(sf.vis, st.n_views)
    mine = unpack_bits(sf.vis_own, st.n_views)
    assert not np.any(mine & ~hull)
    assert int((hull & ~mine).sum()) == rec["dropped"]
    assert np.all(mine.sum(1) >= np.minimum(pc.MIN_CAMERAS, hull.sum(1)))
    from srf.build import store_info

    assert store_info(st)["photo_inconsistent_pairs"] == pytest.approx(rec["dropped"] / rec["pairs"])


def test_dropped_pairs_see_another_surface(demo_store):
    """On the demo doll, a camera whose bit the test clears sees another surface than the
    surfel's (its ray meets the true mesh well before the surfel's closest true point) far more
    often than a kept camera does."""
    from srf.capture.scenes import builtin_scene
    from srf.eval.impostor import closest_points
    from srf.raycast import RayCaster
    from srf.store import SrfStore

    st = SrfStore.open(demo_store)
    sf = st.surfels()
    hull = unpack_bits(sf.vis, st.n_views)
    mine = unpack_bits(sf.vis_own, st.n_views)
    sc = builtin_scene("doll")
    rng = np.random.default_rng(0)
    ids = rng.choice(len(sf.p0), 20000, replace=False)
    _, q, _ = closest_points(sf.p0[ids].astype(np.float64), sc.vertices, sc.faces)
    si, ci = np.nonzero(hull[ids])
    o = st.rig.centers[ci]
    d = q[si] - o
    L = np.linalg.norm(d, axis=1)
    hit = RayCaster(sc.vertices, sc.faces).intersect(o, d / L[:, None])
    wrong = hit.t < L - 3 * sf.spacing
    dropped = ~mine[ids[si], ci]
    assert dropped.mean() < 0.1
    # measured: 11.6 % of the dropped pairs and 3.6 % of the kept ones (1.9 % of all dropped)
    assert wrong[dropped].mean() > 2.0 * wrong[~dropped].mean()


def test_build_without_photo_consistency_keeps_the_hull_bits(store_copy):
    from srf.build import build
    from srf.impostor.surfels import compute_visibility
    from srf.store import SrfStore

    res = build(str(store_copy), photo_consistency=False, evaluate=False)
    assert res.stages_run == ["impostor"]
    st = SrfStore.open(store_copy)
    assert st.stage("impostor")["photo_consistency"] == {"enabled": False}
    sf = st.surfels()
    assert sf.vis_own is None and not st.has("impostor/vis_own")
    hv, hf = st.group["impostor/hull_vertices"][:], st.group["impostor/hull_faces"][:]
    np.testing.assert_array_equal(sf.vis, compute_visibility(sf, st.rig, hv, hf))
    assert build(str(store_copy), photo_consistency=False).stages_run == []  # the same choice: nothing to do
    assert build(str(store_copy), photo_consistency=True, evaluate=False).stages_run == ["impostor"]
    assert SrfStore.open(store_copy).stage("impostor")["photo_consistency"]["enabled"]


def test_frames_that_deform_blend_over_the_own_bits(demo_store):
    """Undeformed and identity frames use the hull's bits everywhere; the arm lift uses vis_own
    for the surfels it moves apart from their surroundings (the arm's root and what lies beside
    the arm), not for the base, and its render changes there."""
    from srf.render import Renderer, RenderOptions
    from srf.render.lights import PointLight
    from srf.rig import Camera
    from srf.store import SrfStore
    from srf.warps import parse_warp

    st = SrfStore.open(demo_store)
    r = Renderer(st, RenderOptions())
    cam = Camera.orbit(40, 20, 3.6, 32, 96, 96)
    lights = [PointLight(position=(1.6, -1.2, 1.4), rgb=(9.0, 7.0, 5.0))]
    sf = r.surfels
    assert r.render(cam, lights).stats["surfels_own_bits"] == 0
    eye = np.ascontiguousarray(np.broadcast_to(np.eye(3), (len(sf.p0), 3, 3)))
    assert r.render(cam, lights, deformed=(sf.p0, sf.u0, sf.v0, eye)).stats["surfels_own_bits"] == 0
    lift = r.deform(parse_warp("skin:rig=doll,arm=left,angle=110"), 0.0)
    f_own = r.render(cam, lights, deformed=lift)
    n = f_own.stats["surfels_own_bits"]
    assert 0 < n < 0.2 * f_own.stats["surfels_active"]
    flagged = np.flatnonzero(r._own_bits)
    assert np.all(sf.p0[flagged, 2] > -0.3)  # near the arm (z 0.25 .. -0.07), none on the base
    own, r.ulr_vis_own = r.ulr_vis_own, None  # as a store without vis_own
    f_hull = r.render(cam, lights, deformed=lift)
    r.ulr_vis_own = own
    assert f_hull.stats["surfels_own_bits"] == 0
    assert not np.array_equal(f_own.rgb, f_hull.rgb)


@pytest.mark.parametrize("seed", [0, 1])
def test_moved_apart_kernel_matches_twin_and_laws(seed):
    from srf._kernels.consistency import moved_apart, moved_apart_ref

    rng = np.random.default_rng(seed)
    N = 3000
    p0 = rng.uniform(-1, 1, (N, 3)).astype(np.float32)
    nbr = pc.motion_neighbours(p0)
    a = np.sort(rng.choice(N, 2000, replace=False)).astype(np.int64)
    h = 0.01
    # a rigid motion and a smooth twist move nothing apart; a cut (half the points displaced) does
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))
    rigid = (p0.astype(np.float64) @ Q.T + 0.3).astype(np.float32)
    J = np.ascontiguousarray(np.broadcast_to(Q, (N, 3, 3)))
    assert not moved_apart(rigid, p0, J, nbr, a, h, 0.5).any()
    th = 0.2 * p0[:, 2].astype(np.float64)
    c, s_ = np.cos(th), np.sin(th)
    x, y, z = (p0[:, k].astype(np.float64) for k in range(3))
    tw = np.stack([c * x - s_ * y, s_ * x + c * y, z], axis=1).astype(np.float32)
    Jt = np.zeros((N, 3, 3))
    Jt[:, 0, 0], Jt[:, 0, 1], Jt[:, 0, 2] = c, -s_, -0.2 * (s_ * x + c * y)
    Jt[:, 1, 0], Jt[:, 1, 1], Jt[:, 1, 2] = s_, c, 0.2 * (c * x - s_ * y)
    Jt[:, 2, 2] = 1.0
    assert not moved_apart(tw, p0, Jt, nbr, a, h, 0.5).any()
    cut = p0.copy()
    cut[p0[:, 0] > 0.5, 1] += 0.5
    eye = np.ascontiguousarray(np.broadcast_to(np.eye(3), (N, 3, 3)))
    got = moved_apart(cut, p0, eye, nbr, a, h, 0.5)
    np.testing.assert_array_equal(got, moved_apart_ref(cut, p0, eye, nbr, a, h, 0.5))
    np.testing.assert_array_equal(moved_apart(tw, p0, Jt, nbr, a, h, 0.01), moved_apart_ref(tw, p0, Jt, nbr, a, h, 0.01))
    near_cut = np.abs(p0[a, 0] - 0.5) < 0.05
    assert got[near_cut].mean() > 0.9 and not got[np.abs(p0[a, 0] - 0.5) > 1.0].any()  # beyond the reach
