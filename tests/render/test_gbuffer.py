"""Deferred per-pixel look-ups (srf.render.gbuffer): the kernels against their twins, the
G-buffer's geometry laws, and the renderer's captured-view reproduction at sparse surfels."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from srf import codec
from srf._kernels import gbuffer as K_
from srf.render import Renderer, RenderOptions, gbuffer, splat
from srf.render.lights import DirectionalLight
from srf.render.ops import MergedOps
from srf.rig import Camera
from srf.store import SrfStore


def _plane_splats(n=400, seed=0):
    """Camera-facing splats on a wavy sheet (world), with a rest frame that differs by an affine map."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.8, 0.8, (n, 2))
    p = np.column_stack([xy, 0.1 * np.sin(3 * xy[:, 0])]).astype(np.float32)
    r = 0.09
    u = np.tile([r, 0.0, 0.0], (n, 1)).astype(np.float32)
    v = np.tile([0.0, r, 0.0], (n, 1)).astype(np.float32)
    return p, u, v


def test_pixel_points_match_their_twin():
    p, u, v = _plane_splats()
    rng = np.random.default_rng(1)
    p0, u0, v0 = (x + rng.normal(0, 0.01, x.shape).astype(np.float32) for x in (p, u, v))
    cam = Camera.look_at((0.3, -0.4, 3.0), (0, 0, 0), (0, 1, 0), fov_deg=40, width=80, height=72)
    img = splat.splat(cam, p, u, v, np.ones_like(p))
    a = gbuffer.pixel_points(cam, img.id, p, u, v, p0, u0, v0)
    b = gbuffer.pixel_points(cam, img.id, p, u, v, p0, u0, v0, impl="ref")
    assert len(a) > 2000
    np.testing.assert_array_equal(a.pix, b.pix)
    np.testing.assert_array_equal(a.dom, b.dom)
    np.testing.assert_allclose(a.P0, b.P0, rtol=0, atol=1e-12)


def test_pixel_points_invert_an_affine_pose():
    """Where the pose is affine (p = A p0 + c, axes A u0, A v0), the pixel's point P0 is the
    rest point of what the pixel's ray hits: A P0 + c lies on the ray, within its splat."""
    p0, u0, v0 = _plane_splats(seed=2)
    A = np.array([[1.3, 0.2, 0.0], [-0.1, 0.8, 0.1], [0.05, 0.0, 1.1]]) @ np.array(
        [[np.cos(0.4), -np.sin(0.4), 0], [np.sin(0.4), np.cos(0.4), 0], [0, 0, 1]])
    c = np.array([0.1, -0.2, 0.05])
    p = (p0 @ A.T + c).astype(np.float32)
    u = (u0 @ A.T).astype(np.float32)
    v = (v0 @ A.T).astype(np.float32)
    cam = Camera.look_at((0.5, 0.3, 3.2), (0, 0, 0), (0, 1, 0), fov_deg=45, width=96, height=96)
    img = splat.splat(cam, p, u, v, np.ones_like(p))
    pts = gbuffer.pixel_points(cam, img.id, p, u, v, p0, u0, v0)
    assert len(pts) > 3000
    X = pts.P0 @ A.T + c
    yy, xx = np.divmod(pts.pix, cam.width)
    o, d = cam.rays_through(xx + 0.5, yy + 0.5)
    off = np.linalg.norm(np.cross(X - o, d), axis=1)
    # float32 splats; the clamp at the kernel's support leaves a few grazing pixels off their ray
    assert np.quantile(off, 0.99) < 1e-6
    # and the hit lies near the dominant splat's centre (within the kernel's support)
    dist = np.linalg.norm(X - p[pts.dom], axis=1) / np.linalg.norm(u[pts.dom], axis=1)
    assert dist.max() < 1.2 * np.linalg.norm(A, 2) / np.linalg.svd(A, compute_uv=False)[-1] + 1e-6


def test_pixel_ops_match_their_twin():
    rng = np.random.default_rng(3)
    n, Q, V = 50, 700, 6
    cams = [Camera.look_at(3 * np.array([np.cos(a), np.sin(a), 0.4]), (0, 0, 0), (0, 0, 1), width=64, height=48)
            for a in np.linspace(0, 5, V)]
    from srf.rig import Rig

    rig = Rig(K=[c.K for c in cams], R=[c.R for c in cams], t=[c.t for c in cams], size=[(64, 48)] * V,
              light_dir=np.tile([[[0, 0, 1.0]]], (V, 1, 1)), light_rgb=np.ones((V, 1, 3)))
    G = 160
    surfel = rng.integers(0, n, G).astype(np.int32)
    cnt = rng.integers(1, 4, G)
    ent_start = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
    m = MergedOps(surfel=surfel, cam=rng.integers(0, V, G).astype(np.int32), x=np.zeros(G, np.float32),
                  y=np.zeros(G, np.float32), ent_start=ent_start,
                  ent_light=np.zeros(ent_start[-1], np.int32), ent_w=np.ones((ent_start[-1], 3), np.float32),
                  op_w=rng.uniform(0.1, 1.0, G).astype(np.float32))
    pts = gbuffer.PixelPoints(pix=np.arange(Q), dom=rng.integers(0, n, Q), P0=rng.uniform(-0.5, 0.5, (Q, 3)))
    for nearest in (False, True):
        a = gbuffer.pixel_ops(m, pts, rig, nearest)
        b = gbuffer.pixel_ops(m, pts, rig, nearest, impl="ref")
        for name in ("surfel", "cam", "x", "y", "ent_of", "op_w"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        a.check(Q, V, 1)
        # each pixel carries exactly its surfel's operations, at its own projection
        assert a.n_ops == int(np.bincount(surfel, minlength=n)[pts.dom].sum())
        q = a.surfel
        np.testing.assert_array_equal(m.surfel[a.ent_of], pts.dom[q])
        np.testing.assert_array_equal(a.op_w, m.op_w[a.ent_of])  # (here ops and groups are one to one)
        if not nearest:
            for k in rng.integers(0, a.n_ops, 20):
                xy, _ = cams[a.cam[k]].project(pts.P0[q[k]][None])
                np.testing.assert_allclose([a.x[k], a.y[k]], xy[0], rtol=1e-5)


def test_fill_unsampled_takes_the_neighbours_mean():
    W, H = 6, 5
    rgb = np.zeros((W * H, 3), np.float32)
    covered = np.arange(W * H)
    rgb[:] = np.arange(W * H)[:, None]
    hole = 2 * W + 3
    rgb[hole] = 0.0
    gbuffer.fill_unsampled(rgb, np.array([hole]), covered, W)
    nb = [hole + dy * W + dx for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    np.testing.assert_allclose(rgb[hole], np.mean(nb))
    # a hole with no sampled pixel near it stays black
    rgb2 = np.zeros((W * H, 3), np.float32)
    gbuffer.fill_unsampled(rgb2, np.array([0]), np.array([0]), W)
    assert rgb2[0].sum() == 0


def _psnr(a, b, m):
    peak = np.percentile(b[m], 99.5)
    return 10 * np.log10(peak**2 / np.mean((a - b)[m] ** 2))


@pytest.fixture(scope="module")
def sparse_store(demo_store, tmp_path_factory):
    """The demo doll rebuilt with surfels 1 acquisition pixel apart (about 6,000)."""
    from srf.build import build

    path = tmp_path_factory.mktemp("sparse") / "doll_1px.srf"
    shutil.copytree(demo_store, path)
    build(str(path), spacing_px=1.0)
    return path


def test_pixel_lookups_reproduce_the_captures_at_sparse_surfels(sparse_store):
    """In an acquisition view under an acquisition light, look-ups at the pixels reproduce the
    decoded capture whatever the surfel spacing; look-ups at surfels 1 px apart blur it."""
    st = SrfStore.open(sparse_store)
    rig = st.rig
    scores = {}
    for v, j in ((12, 4), (40, 11)):
        cam = rig.camera(v)
        light = DirectionalLight(direction=rig.light_dir[v, j], rgb=rig.light_rgb[v, j])
        want = codec.relight_view(st.code(v), np.eye(rig.n_lights)[j])
        for shade in ("surfel", "pixel"):
            f = Renderer(st, RenderOptions(shade_at=shade)).render(cam, [light])
            m = (f.alpha > 0.99) & (want.sum(-1) > 0)
            scores[v, shade] = _psnr(f.rgb, want, m)
            if shade == "pixel":
                assert f.stats["shade_at"] == "pixel" and f.stats["sampling"] == "nearest"
                assert f.stats["surfels_shown"] <= f.stats["surfels_active"]
    for v in (12, 40):
        # (view 12: 41.9 on the doll whose arms hang further out)
        assert scores[v, "pixel"] > 41.0, scores
        assert scores[v, "pixel"] > scores[v, "surfel"] + 12.0, scores


def test_pixel_lookups_follow_the_deformation(sparse_store):
    """An identity warp renders what the undeformed object renders; a rigid motion of object
    and camera together leaves the frame unchanged (the look-ups happen at rest)."""
    from srf import warps

    st = SrfStore.open(sparse_store)
    r = Renderer(st, RenderOptions(shade_at="pixel"))
    cam = Camera.orbit(30, 25, 3.4, width=160, height=160)
    light = DirectionalLight(direction=np.array([0.4, -0.5, 0.75]))
    ref = r.render(cam, [light])
    same = r.render(cam, [light], deformed=r.deform(warps.parse_warp("twist:angle=0")))
    np.testing.assert_allclose(same.rgb, ref.rgb, rtol=0, atol=1e-5 * ref.rgb.max())
    # rotate the object 40 degrees about +Z and the camera and light with it
    ang = np.radians(40)
    Rz = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    sf = r.surfels
    moved = (sf.p0 @ Rz.T, sf.u0 @ Rz.T, sf.v0 @ Rz.T, np.broadcast_to(Rz, (len(sf.p0), 3, 3)))
    cam2 = Camera.orbit(70, 25, 3.4, width=160, height=160)
    rot = r.render(cam2, [DirectionalLight(direction=Rz @ light.direction)], deformed=moved)
    m = (ref.alpha > 0.99) & (rot.alpha > 0.99)
    assert m.sum() > 3000
    assert _psnr(rot.rgb, ref.rgb, m) > 40.0


def test_silhouette_coverage_is_the_captured_mask(demo_store, monkeypatch):
    """In an acquisition view the frame's silhouette pixels take the captured coverage (the
    view's own mask, antialiased by the stage), where the splats' falloff differs from it; the
    pixels inside keep full coverage. Composited over black, the frame then reproduces the
    decoded capture better at its silhouette."""
    from scipy.ndimage import minimum_filter

    from srf.render import renderer as rmod

    st = SrfStore.open(demo_store)
    rig = st.rig
    v, j = 12, 4
    cam = rig.camera(v)
    light = DirectionalLight(direction=rig.light_dir[v, j], rgb=rig.light_rgb[v, j])
    f = Renderer(st, RenderOptions()).render(cam, [light])
    mask = st.mask(v).astype(np.float32)
    covered = f.alpha > 0
    near = covered & (minimum_filter(f.alpha, size=3, mode="constant", cval=0.0) < 0.5)
    assert f.stats["pixels_silhouette"] >= near.sum() > 200
    part = near & (mask > 0.05) & (mask < 0.95)
    assert part.sum() > 50  # antialiased edge pixels of the capture
    # the acquisition camera itself dominates the blend: its mask at the pixel centre
    assert np.median(np.abs(f.alpha[part] - mask[part])) < 0.02
    assert np.all(f.alpha[covered & ~near] == 1.0)
    # against the splats' own falloff at the silhouette
    monkeypatch.setattr(rmod, "_silhouette_alpha", lambda alpha, pix, cov, stats: alpha)
    g = Renderer(st, RenderOptions()).render(cam, [light])
    want = codec.relight_view(st.code(v), np.eye(rig.n_lights)[j])  # premultiplied by the mask
    ring = (minimum_filter(mask, size=3) < 0.5) & (mask > 0) | near
    err_f = np.abs(f.rgb * f.alpha[..., None] - want)[ring].mean()
    err_g = np.abs(g.rgb * g.alpha[..., None] - want)[ring].mean()
    assert err_f < 0.8 * err_g, (err_f, err_g)


def test_silhouette_alpha_touches_only_the_rim_and_opens_no_pinholes():
    from srf.render.renderer import _silhouette_alpha

    a = np.zeros((12, 12), np.float32)
    a[2:10, 2:10] = 1.0
    a[5, 5] = 0.0  # a gap no splat covers: its neighbours are rim pixels too
    before = a.copy()
    pix = np.flatnonzero(a.ravel() > 0)
    st = {}
    out = _silhouette_alpha(a, pix, np.full(len(pix), 0.25, np.float32), st)
    assert np.array_equal(a, before)  # the input is left alone
    rim = np.zeros_like(a, bool)
    rim[2:10, 2:10] = True
    rim[3:9, 3:9] = False
    rim[4:7, 4:7] = True  # around the gap
    rim[5, 5] = False
    assert np.all(out[rim] == 0.25) and np.all(out[~rim & (a > 0)] == 1.0) and out[5, 5] == 0
    assert st["pixels_silhouette"] == rim.sum()
    # a rim pixel the captures leave uncovered while 7 of its neighbours stay covered would be a
    # pinhole: it keeps the splats' coverage; one at the outer edge does not
    cov = np.ones(len(pix), np.float32)
    cov[pix == 4 * 12 + 5] = 0.0  # above the gap
    cov[pix == 2 * 12 + 6] = 0.0  # on the outer edge
    out = _silhouette_alpha(a, pix, cov, st)
    assert out[4, 5] == 1.0 and out[2, 6] == 0.0
