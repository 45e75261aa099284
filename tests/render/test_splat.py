"""EWA surface splatting (srf.splat, design §13): laws, and the Numba kernels against
their NumPy twins."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from srf._kernels import splat as K_
from srf.errors import InputError
from srf.rig import Camera
from srf.render.splat import (
    DEFAULT_CUTOFF,
    DEPTH_EPS_RADII,
    FULL_WEIGHT,
    TILE,
    kernel_integral,
    kernel_weight,
    splat,
    splat_coords,
    splat_ref,
)

E1 = np.array([1.0, 0.0, 0.0])
E2 = np.array([0.0, 1.0, 0.0])

SHEAR = np.array([[1.0, 0.7], [0.0, 1.0]])  # skewed axes: v = (0.7, 1) r
STRETCH = np.diag([4.0, 1.0])


# --------------------------------------------------------------------------------------------
# scenes


def plane(nx, ny, h, radius=1.3, jitter=0.25, seed=0, L=np.eye(2), origin=(0.0, 0.0, 0.0),
          e1=E1, e2=E2):
    """A grid of nx x ny surfels at spacing h (jittered by +-jitter h), radius = radius * h, on
    the plane origin + a e1 + b e2, deformed by the linear map L (2 x 2) of (a, b): positions
    and tangent axes alike. Returns p, u, v (N, 3) f4 and the undeformed grid coords g (N, 2)."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy"), -1).reshape(-1, 2)
    g = (g - [(nx - 1) / 2, (ny - 1) / 2]) * h + rng.uniform(-jitter, jitter, (nx * ny, 2)) * h
    q = g @ L.T
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    p = np.asarray(origin, float) + q[:, :1] * e1 + q[:, 1:] * e2
    au, av = L @ [radius * h, 0.0], L @ [0.0, radius * h]
    u = np.broadcast_to(au[0] * e1 + au[1] * e2, p.shape)
    v = np.broadcast_to(av[0] * e1 + av[1] * e2, p.shape)
    return p.astype(np.float32), u.astype(np.float32), v.astype(np.float32), g


def plane_interior(cam, nx, ny, h, margin, L=np.eye(2), origin=(0.0, 0.0, 0.0), e1=E1, e2=E2):
    """(H, W) bool: pixels whose center ray meets the plane (before L) at least ``margin`` grid
    cells inside the grid's rectangle."""
    o, d = cam.pixel_rays(1)
    o, d = o[:, :, 0], d[:, :, 0]
    n = np.cross(e1, e2)
    lam = ((np.asarray(origin) - o) @ n) / (d @ n)
    X = o + lam[..., None] * d - np.asarray(origin)
    q = np.stack([X @ e1, X @ e2], -1)
    g = q @ np.linalg.inv(L).T
    return ((np.abs(g[..., 0]) < ((nx - 1) / 2 - margin) * h)
            & (np.abs(g[..., 1]) < ((ny - 1) / 2 - margin) * h) & (lam > 0))


def oblique_camera(width=64, height=56):
    return Camera.look_at((0.6, -0.9, 2.4), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=40.0,
                          width=width, height=height)


def sphere(N, R=0.8, seed=0, radius_factor=1.25):
    """Fibonacci sphere: p, u, v (N, 3) f4 (outward normals) and random colors (N, 3) f4."""
    i = np.arange(N) + 0.5
    phi = np.arccos(1 - 2 * i / N)
    th = np.pi * (1 + 5**0.5) * i
    n = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    a = np.where(np.abs(n[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(a, n)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    r = radius_factor * np.sqrt(4 * np.pi * R * R / N)
    col = np.random.default_rng(seed).random((N, 3)).astype(np.float32)
    return ((R * n).astype(np.float32), (r * e1).astype(np.float32),
            (r * e2).astype(np.float32), col)


# --------------------------------------------------------------------------------------------
# constant color, coverage, the kernel's integral


@pytest.mark.parametrize("name, L, nx", [("plain", np.eye(2), 24), ("stretched 4:1", STRETCH, 7),
                                         ("skewed", SHEAR, 20)])
def test_constant_plane_gives_constant_image_without_holes(name, L, nx):
    cam = oblique_camera()
    ny, h = 22, 0.05
    p, u, v, _ = plane(nx, ny, h, radius=1.3, jitter=0.25, seed=1, L=L)
    c = np.array([0.3, 1.7, 5.0], np.float32)  # HDR
    img = splat(cam, p, u, v, np.tile(c, (len(p), 1)))
    inside = plane_interior(cam, nx, ny, h, 1.5, L=L)
    assert inside.sum() > 400, name
    assert np.all(img.alpha[inside] == 1.0), name
    assert img.weight[inside].min() > FULL_WEIGHT, name  # no holes, with margin to spare
    np.testing.assert_allclose(img.rgb[inside], np.broadcast_to(c, img.rgb[inside].shape),
                               rtol=2e-6)
    # only covered pixels have a color, a depth and alpha > 0
    cov = img.weight > 0
    assert np.all(img.alpha[~cov] == 0) and np.all(img.rgb[~cov] == 0)
    assert np.all(np.isinf(img.depth[~cov])) and np.all(np.isfinite(img.depth[cov]))
    assert (~cov).sum() > 100  # the plane does not fill the frame: the test sees an outside
    # far from the plane nothing is covered, near its rim alpha falls off smoothly
    edge = cov & ~inside
    assert np.any((img.alpha[edge] > 0.05) & (img.alpha[edge] < 0.95))


def test_kernel_integrates_to_its_integral():
    # quadrature of the radial profile over the (s, t) plane
    s = np.linspace(-1.5, 1.5, 2001)
    S, T = np.meshgrid(s, s)
    ds = s[1] - s[0]
    for cutoff in (1.0, 1.4):
        num = kernel_weight(S**2 + T**2, cutoff).sum() * ds * ds
        assert num == pytest.approx(kernel_integral(cutoff), rel=2e-3)
    # profile: 1 at the center, continuous 0 at the cutoff, monotone
    r2 = np.linspace(0, 2.0, 500)
    w = kernel_weight(r2)
    assert w[0] == 1.0 and np.all(np.diff(w) <= 0) and np.all(w[r2 >= DEFAULT_CUTOFF**2] == 0)
    assert 0 < kernel_weight((0.999 * DEFAULT_CUTOFF) ** 2) < 2e-3


@pytest.mark.parametrize("L, nx", [(np.eye(2), 40), (STRETCH, 12), (SHEAR, 34)])
def test_accumulated_weight_is_density_times_kernel_integral(L, nx):
    """sum w over a surface = (surfels per unit (s, t) area) * integral of the kernel: for an
    oblique view of a regular grid (spacing r / 2), plain, stretched and skewed. This holds only
    if (s, t) at every pixel is the exact ray-plane intersection."""
    cam = oblique_camera(72, 64)
    ny, h = 36, 0.03
    p, u, v, _ = plane(nx, ny, h, radius=2.0, jitter=0.0, L=L)
    img = splat(cam, p, u, v, np.ones((len(p), 3), np.float32), lowpass_px=0.0)
    inside = plane_interior(cam, nx, ny, h, 2.5, L=L)
    assert inside.sum() > 300
    expect = 2.0**2 * kernel_integral()  # |u x v| / cell area = r^2 / h^2
    w = img.weight[inside]
    assert w.mean() == pytest.approx(expect, rel=0.01)
    assert np.abs(w / expect - 1).max() < 0.03


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_impostor_surfels_give_full_coverage(seed):
    """The impostor's own sampler (Poisson-disk, radius 1.25 h) on a square: no holes, also
    when the square and its surfels are stretched 3:1 (positions and axes by the same map)."""
    from srf.impostor.surfels import sample_surfels

    V = np.array([[-0.6, -0.6, 0], [0.6, -0.6, 0], [0.6, 0.6, 0], [-0.6, 0.6, 0]], float)
    s = sample_surfels(V, np.array([[0, 1, 2], [0, 2, 3]]), 0.04, seed=seed)
    ones = np.ones((len(s.p0), 3), np.float32)
    cam = oblique_camera(96, 96)
    img = splat(cam, s.p0, s.u0, s.v0, ones)
    inside = plane_interior(cam, 2, 2, 1.2 - 4 * 0.04, 0.0)
    assert inside.sum() > 2000 and np.all(img.alpha[inside] == 1)
    S = np.diag([3.0, 1.0, 1.0]).astype(np.float32) * np.float32(0.4)
    img = splat(cam, s.p0 @ S, s.u0 @ S, s.v0 @ S, ones)
    inside = plane_interior(cam, 2, 2, 1.2 - 4 * 0.04, 0.0, L=np.diag([1.2, 0.4]))
    assert inside.sum() > 800 and np.all(img.alpha[inside] == 1)


# --------------------------------------------------------------------------------------------
# anti-aliasing


def test_far_striped_plane_does_not_alias():
    """Stripes of pitch 1/7.3 pixel: the low-pass gives their mean everywhere; without it the
    image is a moire pattern."""
    W = 48
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=30.0,
                         width=W, height=W)
    foot = 2 * 3.0 * np.tan(np.radians(15.0)) / W  # pixel footprint on the plane
    h = foot / 7.3
    n = 220
    p, u, v, g = plane(n, n, h, radius=1.3, jitter=0.0)
    col_idx = np.rint(g[:, 0] / h + (n - 1) / 2).astype(int)
    a, b = np.array([1.0, 0.0, 0.2]), np.array([0.0, 1.0, 0.2])
    color = np.where((col_idx % 2 == 0)[:, None], a, b).astype(np.float32)
    inside = plane_interior(cam, n, n, h, 3 * 7.3)
    assert inside.sum() > 400
    img = splat(cam, p, u, v, color)
    rgb = img.rgb[inside]
    np.testing.assert_allclose(rgb.mean(0), (a + b) / 2, atol=0.01)
    assert rgb[:, :2].std(0).max() < 0.01
    assert np.all(img.alpha[inside] == 1)
    aliased = splat(cam, p, u, v, color, lowpass_px=0.0).rgb[inside]
    assert aliased[:, :2].std(0).max() > 0.1


def test_minified_closed_surface_has_full_coverage():
    """Splats below a pixel (radius ~0.7 px): the low-pass keeps the sphere closed."""
    cam = Camera.orbit(30.0, 20.0, 4.0, width=64, height=64)
    p, u, v, c = sphere(20000)
    r_px = np.linalg.norm(u[0]) * cam.K[0, 0] / 4.0
    assert r_px < 0.8
    img = splat(cam, p, u, v, c)
    xy, _ = cam.project(np.zeros((1, 3)))
    R_px = 0.8 * cam.K[0, 0] / np.sqrt(4.0**2 - 0.8**2)  # silhouette radius, pixels
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    d = np.hypot(jj - xy[0, 0], ii - xy[0, 1])
    assert np.all(img.alpha[d < R_px - 1.5] == 1)
    assert np.all(img.alpha[d > R_px + 2.0] == 0)
    rim = (d > R_px - 1.5) & (d < R_px + 2.0)
    assert np.any((img.alpha[rim] > 0) & (img.alpha[rim] < 1))  # soft silhouette


# --------------------------------------------------------------------------------------------
# visibility


def test_back_faces_are_culled():
    p, u, v, _ = plane(20, 20, 0.05)
    c = np.ones((len(p), 3), np.float32)
    behind = Camera.look_at((0.3, 0.4, -2.4), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=40.0,
                            width=48, height=48)
    img = splat(behind, p, u, v, c)
    assert img.alpha.max() == 0 and np.all(np.isinf(img.depth)) and img.rgb.max() == 0
    both = splat(behind, p, u, v, c, cull_backfaces=False)
    inside = plane_interior(behind, 20, 20, 0.05, 1.5)
    assert inside.sum() > 200 and np.all(both.alpha[inside] == 1)
    # flipping the normal (swap u and v) makes the front side visible
    flipped = splat(behind, p, v, u, c)
    np.testing.assert_array_equal(flipped.alpha, both.alpha)


def test_nearer_plane_occludes_farther_one():
    cam = oblique_camera()
    h = 0.05
    pn, un, vn, _ = plane(16, 16, h, seed=2, origin=(-0.15, 0.0, 0.0))
    pf, uf, vf, _ = plane(16, 16, h, seed=3, origin=(0.25, 0.1, -0.4))
    red = np.tile(np.float32([1, 0, 0]), (len(pn), 1))
    blue = np.tile(np.float32([0, 0, 1]), (len(pf), 1))
    img = splat(cam, np.vstack([pf, pn]), np.vstack([uf, un]), np.vstack([vf, vn]),
                np.vstack([blue, red]))
    near = plane_interior(cam, 16, 16, h, 1.5, origin=(-0.15, 0.0, 0.0))
    far = plane_interior(cam, 16, 16, h, 1.5, origin=(0.25, 0.1, -0.4))
    assert (near & far).sum() > 50 and (far & ~near).sum() > 50
    assert np.all(img.rgb[near] == [1, 0, 0])
    assert np.all(img.rgb[far & ~plane_interior(cam, 16, 16, h, -3.0, origin=(-0.15, 0.0, 0.0))]
                  == [0, 0, 1])
    # the depth is the near plane's: camera-z of the ray's hit on z = 0
    o, d = cam.pixel_rays(1)
    lam = -o[..., 0, 2] / d[..., 0, 2]
    zc = lam * (d[..., 0, :] @ cam.forward)
    np.testing.assert_allclose(img.depth[near], zc[near], rtol=1e-5)


def test_fuzzy_depth_blends_one_surface():
    """Surfels of one surface, jittered along the normal by 0.2 radius, alternating red/blue:
    within the tolerance both colors blend at every pixel; with tolerance 0 every pixel shows
    exactly one splat."""
    cam = oblique_camera()
    h = 0.05
    p, u, v, _ = plane(20, 20, h, seed=4)
    rng = np.random.default_rng(5)
    r = 1.3 * h
    p = p.copy()
    p[:, 2] += rng.uniform(-0.2, 0.2, len(p)).astype(np.float32) * r
    color = np.where((np.arange(len(p)) % 2 == 0)[:, None], [1, 0, 0], [0, 0, 1]).astype(np.float32)
    inside = plane_interior(cam, 20, 20, h, 1.5)
    mixed = lambda im: (im.rgb[..., 0] > 0.02) & (im.rgb[..., 2] > 0.02)  # noqa: E731
    fuzzy = splat(cam, p, u, v, color)
    assert mixed(fuzzy)[inside].mean() > 0.97
    np.testing.assert_allclose(fuzzy.rgb[inside].sum(-1), 1.0, rtol=1e-5)
    hard = splat(cam, p, u, v, color, depth_eps=0.0)
    assert not mixed(hard)[inside].any()
    assert np.all(hard.alpha[inside] > 0)
    # an absolute tolerance of 2 radii behaves like the default (1.5 radii)
    assert DEPTH_EPS_RADII < 2
    np.testing.assert_allclose(splat(cam, p, u, v, color, depth_eps=2 * r).rgb[inside],
                               fuzzy.rgb[inside], atol=1e-6)


def test_result_does_not_depend_on_surfel_order_or_threads():
    cam = Camera.orbit(40.0, 25.0, 4.0, width=80, height=72)
    p, u, v, c = sphere(6000, seed=6)
    # two layers: the back faces too, so the depth test decides
    a = splat(cam, p, u, v, c, cull_backfaces=False)
    perm = np.random.default_rng(7).permutation(len(p))
    b = splat(cam, p[perm], u[perm], v[perm], c[perm], cull_backfaces=False)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_allclose(a.rgb, b.rgb, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.weight, b.weight, rtol=1e-5, atol=1e-6)
    # the front layer's colors only: the back half of the sphere is hidden
    front = splat(cam, p, u, v, c)
    cov = front.alpha == 1
    np.testing.assert_allclose(a.rgb[cov], front.rgb[cov], rtol=1e-5, atol=1e-6)
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = splat(cam, p, u, v, c, cull_backfaces=False)
    finally:
        numba.set_num_threads(n)
    for k in ("rgb", "alpha", "depth", "weight"):
        np.testing.assert_array_equal(getattr(one, k), getattr(a, k))


# --------------------------------------------------------------------------------------------
# the exact ray-plane intersection


def _on_pixel_center(cam, X):
    """The camera with its principal point shifted so that X projects to a pixel center."""
    xy, _ = cam.project(X[None])
    Kc = cam.K.copy()
    Kc[0, 2] += np.floor(xy[0, 0]) + 0.5 - xy[0, 0]
    Kc[1, 2] += np.floor(xy[0, 1]) + 0.5 - xy[0, 1]
    cam2 = Camera(K=Kc, R=cam.R, t=cam.t, width=cam.width, height=cam.height)
    xy2, _ = cam2.project(X[None])
    return cam2, xy2[0]


@pytest.mark.parametrize("st", [(0.5, 0.0), (0.3, -0.6), (-0.45, 0.2)])
def test_exact_intersection_for_an_oblique_skewed_splat(st):
    p = np.array([0.1, -0.05, 0.02])
    u = np.array([0.30, 0.05, 0.02])
    v = np.array([0.16, 0.22, -0.03])  # skewed: 37 degrees off u, different length
    n = np.cross(u, v) / np.linalg.norm(np.cross(u, v))
    eye = p + 2.0 * (0.45 * n + 0.89 * np.cross(n, u / np.linalg.norm(u)))  # ~63 deg off normal
    cam = Camera.look_at(eye, p, up=(0.0, 0.0, 1.0), fov_deg=30.0, width=96, height=96)
    X = p + st[0] * u + st[1] * v
    cam, xy = _on_pixel_center(cam, X)
    P, U, V = (a[None].astype(np.float32) for a in (p, u, v))
    s, t, z = splat_coords(cam, P, U, V, xy[:1], xy[1:])
    assert abs(np.degrees(np.arccos(abs(n @ cam.forward)))) > 50
    np.testing.assert_allclose([s[0], t[0]], st, atol=2e-6)
    assert z[0] == pytest.approx(cam.world_to_camera(X[None])[0, 2], rel=1e-6)
    # the renderer's weight at that pixel is the kernel at (s, t)
    img = splat(cam, P, U, V, np.ones((1, 3), np.float32), lowpass_px=0.0)
    j, i = int(xy[0]), int(xy[1])
    w_expect = float(kernel_weight(st[0] ** 2 + st[1] ** 2))
    assert float(img.weight[i, j]) == pytest.approx(w_expect, abs=1e-5)
    # and at every covered pixel, (s, t) is the solution of o + lam d = p + s u + t v
    ii, jj = np.nonzero(img.weight > 0)
    o, d = cam.rays_through(jj + 0.5, ii + 0.5)
    M = np.stack([np.broadcast_to(u, d.shape), np.broadcast_to(v, d.shape), -d], axis=2)
    sol = np.linalg.solve(M, (o - p)[..., None])[..., 0]  # (s, t, lam) per pixel
    s2, t2, _ = splat_coords(cam, np.repeat(P, len(ii), 0), np.repeat(U, len(ii), 0),
                             np.repeat(V, len(ii), 0), jj + 0.5, ii + 0.5)
    np.testing.assert_allclose(s2, sol[:, 0], atol=1e-5)
    np.testing.assert_allclose(t2, sol[:, 1], atol=1e-5)
    np.testing.assert_allclose(img.weight[ii, jj], kernel_weight(sol[:, 0] ** 2 + sol[:, 1] ** 2),
                               atol=1e-5)


def test_screen_bounding_box_is_exact():
    """The box from the dual conic holds every pixel of the support and is tight."""
    cam = oblique_camera(80, 80)
    rng = np.random.default_rng(8)
    N = 200
    p = rng.uniform(-0.5, 0.5, (N, 3)).astype(np.float32)
    u = rng.normal(0, 0.08, (N, 3)).astype(np.float32)
    v = rng.normal(0, 0.08, (N, 3)).astype(np.float32)
    Kinv = np.linalg.inv(cam.K)
    rec, box = K_.setup_ref(cam.K, Kinv, cam.R, cam.t, p, u, v, np.ones_like(p), 80, 80, False,
                            0.0, 1.0, DEPTH_EPS_RADII, -1.0)
    live = np.flatnonzero(box[:, 0] <= box[:, 1])
    assert len(live) > 150
    # dense boundary samples of each ellipse, projected
    a = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    for n in live[:60]:
        X = p[n] + np.cos(a)[:, None] * u[n] + np.sin(a)[:, None] * v[n]
        xy, _ = cam.project(X.astype(np.float64))
        j0, j1 = np.ceil(xy[:, 0].min() - 0.5), np.floor(xy[:, 0].max() - 0.5)
        i0, i1 = np.ceil(xy[:, 1].min() - 0.5), np.floor(xy[:, 1].max() - 0.5)
        j0, i0 = max(j0, 0), max(i0, 0)
        j1, i1 = min(j1, 79), min(i1, 79)
        assert (box[n, 0], box[n, 1], box[n, 2], box[n, 3]) == (j0, j1, i0, i1)


# --------------------------------------------------------------------------------------------
# Numba kernels == NumPy twins


def _twin_case():
    cam = Camera.orbit(40.0, 25.0, 4.0, width=70, height=52, fov_deg=35.0)
    p, u, v, c = sphere(2500, seed=9)
    rng = np.random.default_rng(10)
    # deform: anisotropic stretch and shear of the axes, so the splats are skewed ellipses
    A = np.array([[1.6, 0.4, 0.0], [0.0, 0.7, 0.3], [0.2, 0.0, 1.1]], np.float32)
    u = u @ A.T
    v = v @ A.T
    c = (c * rng.uniform(0.5, 8.0, (len(c), 1))).astype(np.float32)
    return cam, p, u, v, c


def test_setup_and_binning_match_their_twins():
    cam, p, u, v, c = _twin_case()
    Kinv = np.linalg.inv(cam.K)
    for cull, lowpass, eps in ((True, 1.0, -1.0), (False, 0.0, 0.05), (True, 2.5, 0.0)):
        args = (cam.K, Kinv, cam.R, cam.t, p, u, v, c, cam.width, cam.height, cull, lowpass, 1.0,
                DEPTH_EPS_RADII, eps)
        rec = np.empty((len(p), K_.REC), np.float32)
        box = np.empty((len(p), 4), np.int32)
        K_.setup(*args, rec, box)
        rec_r, box_r = K_.setup_ref(*args)
        np.testing.assert_array_equal(box, box_r)
        scale = np.abs(rec_r).max(0) + 1e-30
        assert (np.abs(rec - rec_r) / scale).max() < 1e-6
        assert (box[:, 0] <= box[:, 1]).sum() > 500
        ntx, nty = -(-cam.width // TILE), -(-cam.height // TILE)
        for nchunks in (1, 3, 8):
            off, ids, trec, tbox = K_.bin_tiles(rec, box, TILE, ntx, nty, nchunks)
            off_r, ids_r = K_.bin_tiles_ref(box, TILE, ntx, nty)
            np.testing.assert_array_equal(off, off_r)
            np.testing.assert_array_equal(ids, ids_r)
            np.testing.assert_array_equal(trec, rec[ids])
            np.testing.assert_array_equal(tbox, box[ids])


def test_raster_matches_its_twin():
    cam, p, u, v, c = _twin_case()
    W, H = cam.width, cam.height
    Kinv = np.linalg.inv(cam.K)
    for cull, lowpass, cutoff in ((False, 1.0, 1.0), (True, 0.0, 1.3)):
        rec, box = K_.setup_ref(cam.K, Kinv, cam.R, cam.t, p, u, v, c, W, H, cull, lowpass,
                                cutoff, DEPTH_EPS_RADII, -1.0)
        inv_sig2 = 4.0
        lp_inv2 = 1.0 / (lowpass * 0.5) ** 2 if lowpass else 0.0
        qc = cutoff**2 * inv_sig2
        off, ids, trec, tbox = K_.bin_tiles(rec, box, TILE, -(-W // TILE), -(-H // TILE), 4)
        rgb = np.empty((H, W, 3), np.float32)
        w = np.empty((H, W), np.float32)
        z = np.empty((H, W), np.float32)
        dom = np.empty((H, W), np.int32)
        K_.raster(trec, tbox, off, ids, TILE, -(-W // TILE), -(-H // TILE), W, H, inv_sig2, lp_inv2,
                  qc, rgb, w, z, dom)
        rgb_r, w_r, z_r, dom_r = K_.raster_ref(rec, box, W, H, inv_sig2, lp_inv2, qc)
        assert (w > 0).sum() > 1000
        np.testing.assert_array_equal(z, z_r)
        np.testing.assert_array_equal(dom, dom_r)
        np.testing.assert_array_equal(dom >= 0, w > 0)
        np.testing.assert_allclose(w, w_r, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(rgb, rgb_r, rtol=1e-5, atol=1e-6)


def test_splat_matches_splat_ref():
    cam, p, u, v, c = _twin_case()
    for kw in ({}, {"cull_backfaces": False, "depth_eps": 0.03}, {"lowpass_px": 0.0,
                                                                  "cutoff": 1.2}):
        a = splat(cam, p, u, v, c, **kw)
        b = splat_ref(cam, p, u, v, c, **kw)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.weight, b.weight, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a.alpha, b.alpha, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a.rgb, b.rgb, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(a.id, b.id)


def test_dominant_splat_is_the_nearest_center():
    """On a regular grid of equal, camera-facing splats the splat of largest weight at a pixel is
    the one whose center is nearest (the kernel falls off with distance): the G-buffer id."""
    cam = Camera.look_at((0, 0, 4), (0, 0, 0), (0, 1, 0), fov_deg=30.0, width=96, height=96)
    g = np.linspace(-0.6, 0.6, 9)
    X, Y = np.meshgrid(g, g)
    p = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    r = 0.1
    u = np.tile([r, 0.0, 0.0], (len(p), 1))
    v = np.tile([0.0, r, 0.0], (len(p), 1))
    img = splat(cam, p, u, v, np.ones_like(p), lowpass_px=0.0)
    iy, ix = np.nonzero(img.id >= 0)
    assert len(iy) > 2000
    P = np.stack(cam.rays_through(ix + 0.5, iy + 0.5), 0)  # origins, directions
    o, d = P[0], P[1]
    hit = o + d * (-o[:, 2] / d[:, 2])[:, None]  # the rays meet the plane z = 0
    dist = np.linalg.norm(hit[:, None, :2] - p[None, :, :2], axis=2)
    near = np.argmin(dist, axis=1)
    # away from the ties (equidistant centers), the dominant splat is the nearest center
    srt = np.sort(dist, axis=1)
    clear = srt[:, 1] - srt[:, 0] > 1e-3
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(img.id[iy, ix][clear], near[clear])


# --------------------------------------------------------------------------------------------
# pinholes


def _facing_grid(n=15, h=0.08, radius=1.0, drop=(), dist=8.0):
    """A camera at ``dist`` looking down -z at an n x n grid (spacing h, no jitter: about 2.7
    pixels at dist 8) of camera-facing splats of radius ``radius * h`` in the plane z = 0, the
    grid indices ``drop`` left out."""
    cam = Camera.look_at((0, 0, dist), (0, 0, 0), (0, 1, 0), fov_deg=20.0, width=96, height=96)
    g = (np.arange(n) - (n - 1) / 2) * h
    X, Y = np.meshgrid(g, g)
    p = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    p = p[np.setdiff1d(np.arange(len(p)), drop)]
    u = np.tile([radius * h, 0.0, 0.0], (len(p), 1))
    v = np.tile([0.0, radius * h, 0.0], (len(p), 1))
    return cam, p, u, v


@pytest.mark.parametrize("radius", [0.65, 0.7])
def test_gaps_between_splats_are_closed(radius):
    """Splats too small for their spacing leave the surface partly covered between them, and a
    surfel missing from the grid leaves a gap of a few pixels (none of them reached by any splat
    at radius 0.65 h); the pinhole filling makes the surface's interior opaque, with the
    surface's colour, gives the unreached pixels a neighbour's splat (the G-buffer then shades
    them on that splat) and changes no covered pixel's splat."""
    n, h = 15, 0.08
    cam, p, u, v = _facing_grid(n=n, h=h, radius=radius, drop=[(n * n) // 2])
    c = np.tile(np.array([0.2, 0.9, 3.0], np.float32), (len(p), 1))
    raw = splat(cam, p, u, v, c, lowpass_px=0.0, fill_pinholes=False)
    img = splat(cam, p, u, v, c, lowpass_px=0.0)
    P = np.stack(cam.rays_through(*(np.indices((96, 96))[::-1] + 0.5)), 0)
    hit = P[0] + P[1] * (-P[0][..., 2] / P[1][..., 2])[..., None]
    gap = np.linalg.norm(hit[..., :2], axis=-1) < 0.3 * h  # around the missing centre
    inside = (np.abs(hit[..., :2]) < ((n - 1) / 2 - 1) * h).all(-1)
    assert gap.sum() >= 4 and raw.alpha[gap].max() < 0.5  # the test sees a hole
    assert raw.pinholes == 0 and img.pinholes >= gap.sum()
    assert (img.alpha[inside] == 1.0).all()
    np.testing.assert_allclose(img.rgb[inside], np.broadcast_to(c[0], (inside.sum(), 3)), rtol=1e-6)
    assert np.isfinite(img.depth[inside]).all()
    unreached = gap & (raw.id < 0)
    if radius == 0.65:
        assert unreached.sum() >= 4
    # each unreached pixel's splat is one of the missing surfel's 8 neighbours
    assert (img.id[unreached] >= 0).all() and np.all(np.abs(p[img.id[unreached], :2]) <= h + 1e-6)
    had = raw.id >= 0
    np.testing.assert_array_equal(img.id[had], raw.id[had])
    assert (img.alpha >= raw.alpha).all()
    np.testing.assert_array_equal(img.alpha[~inside & (raw.alpha == 0)], 0.0)  # nothing grows outward


def test_pinhole_filling_leaves_straight_silhouettes_alone():
    cam, p, u, v = _facing_grid(radius=1.25)
    c = np.ones_like(p)
    a = splat(cam, p, u, v, c)
    b = splat(cam, p, u, v, c, fill_pinholes=False)
    assert a.pinholes == 0
    for x, y in ((a.alpha, b.alpha), (a.id, b.id), (a.rgb, b.rgb), (a.depth, b.depth)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("seed", range(6))
def test_fill_pinholes_matches_its_twin(seed):
    rng = np.random.default_rng(seed)
    H, W = rng.integers(2, 48, 2)
    # quantized weights: ties between neighbours, exactly full and exactly half coverage
    w = (rng.integers(0, 5, (H, W)) * (FULL_WEIGHT / 2)).astype(np.float32)
    w[rng.random((H, W)) < 0.5] = np.float32(FULL_WEIGHT)
    ids = np.where(w > 0, rng.integers(0, 1000, (H, W)), -1).astype(np.int32)  # -1: no splat
    z = np.where(ids >= 0, rng.random((H, W)), np.inf).astype(np.float32)
    rgb = (rng.random((H, W, 3)) * (ids >= 0)[..., None]).astype(np.float32)
    a = [x.copy() for x in (rgb, w, z, ids)]
    b = [x.copy() for x in (rgb, w, z, ids)]
    na = K_.fill_pinholes(*a, FULL_WEIGHT, 6, 7, 2, 2)
    nb = K_.fill_pinholes_ref(*b, FULL_WEIGHT, 6, 7, 2, 2)
    assert na == nb
    np.testing.assert_allclose(a[0], b[0], rtol=1e-6)
    for x, y in zip(a[1:], b[1:]):
        np.testing.assert_array_equal(x, y)
    assert na > 0 and (a[3] != ids).any()  # pinholes filled, unreached ones among them


# --------------------------------------------------------------------------------------------
# the boundary


def test_inputs_are_validated():
    cam = oblique_camera(16, 16)
    p, u, v, _ = plane(4, 4, 0.1)
    c = np.ones((16, 3), np.float32)
    with pytest.raises(InputError, match="shape"):
        splat(cam, p[:, :2], u, v, c)
    with pytest.raises(InputError, match="rows"):
        splat(cam, p, u[:5], v, c)
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        splat(cam, bad, u, v, c)
    with pytest.raises(InputError, match="lowpass"):
        splat(cam, p, u, v, c, lowpass_px=-1)
    with pytest.raises(InputError, match="cutoff"):
        splat(cam, p, u, v, c, cutoff=0)
    with pytest.raises(InputError, match="depth_eps"):
        splat_ref(cam, p, u, v, c, depth_eps=float("inf"))
    with pytest.raises(InputError, match="Camera"):
        splat("camera", p, u, v, c)
    empty = splat(cam, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty.rgb.shape == (16, 16, 3) and empty.alpha.max() == 0
    assert np.all(np.isinf(empty.depth))
