"""The renderer's composition laws on a real store."""

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from srf import codec
from srf.errors import InputError
from srf.render.lights import DirectionalLight, PointLight
from srf.render import Renderer, RenderOptions
from srf.rig import Camera
from srf.store import SrfStore


@pytest.fixture(scope="module")
def demo_renderer(demo_store):
    return Renderer(SrfStore.open(demo_store, require=("acquire", "codes", "impostor")))


@pytest.mark.parametrize("v,j", [(12, 4), (77, 13)])
def test_captured_view_reproduces_the_decoded_reflectance_image(demo_renderer, v, j):
    """A query along an acquisition camera's own rays under an acquisition light's own
    direction returns that reflectance image (the stored one, decoded), pixel for pixel."""
    s = demo_renderer.store
    f = demo_renderer.render(s.rig.camera(v), [DirectionalLight(direction=s.rig.light_dir[v, j])])
    dec = np.maximum(codec.decode_view(s.code(v))[j], 0.0)  # the renderer clamps at 0
    m = binary_erosion(s.mask(v) > 0.99, iterations=2) & (f.alpha > 0.99)
    assert m.sum() > 0.9 * binary_erosion(s.mask(v) > 0.99, iterations=2).sum()
    peak = np.percentile(dec[m], 99.5)
    psnr = 10 * np.log10(peak**2 / np.mean((f.rgb[m] - dec[m]) ** 2))
    assert psnr > 60.0
    assert f.stats["surfels_fallback"] == 0


def test_light_linearity_and_finiteness(demo_renderer):
    cam = Camera.orbit(40, 25, 4.0, 32, 96, 96)
    a = PointLight(position=(1.5, -1.0, 1.5), rgb=(6.0, 4.0, 2.0))
    b = PointLight(position=(-1.0, 1.5, 1.0), rgb=(1.0, 2.0, 5.0))
    fa = demo_renderer.render(cam, [a])
    fb = demo_renderer.render(cam, [b])
    fab = demo_renderer.render(cam, [a, b])
    for f in (fa, fb, fab):
        assert np.isfinite(f.rgb).all() and f.rgb.min() >= 0
    m = fab.alpha > 0.99
    # linear up to the clamp of slightly negative codec reconstructions at zero
    diff = np.abs(fab.rgb[m] - (fa.rgb[m] + fb.rgb[m]))
    peak = fab.rgb[m].max()
    assert diff.max() < 0.03 * peak and diff.mean() < 1e-3 * peak
    # doubling a light's intensity doubles the image (exactly: the clamp commutes with scaling)
    f2 = demo_renderer.render(cam, [PointLight(position=a.position, rgb=(12.0, 8.0, 4.0))])
    assert np.allclose(f2.rgb[m], 2 * fa.rgb[m], rtol=1e-4, atol=1e-7)


def test_sorted_and_naive_orders_render_the_same(demo_store):
    s = SrfStore.open(demo_store)
    cam = Camera.orbit(200, 10, 4.0, 32, 48, 48)
    light = [PointLight(position=(0.5, 2.0, 1.0), rgb=(5.0, 5.0, 5.0))]
    fs = Renderer(s, RenderOptions(order="sorted", cache_mb=0.1)).render(cam, light)
    # the naive order really executes op by op: give it a cache that holds the frame, or it
    # rereads a chunk for nearly every operation (that case is covered on tiny in test_shading)
    fn = Renderer(s, RenderOptions(order="naive", cache_mb=64)).render(cam, light)
    assert np.allclose(fs.rgb, fn.rgb, rtol=1e-4, atol=1e-6)
    assert fs.stats["chunk_reads"] == fs.stats["chunks_needed"]
    assert fs.stats["naive_chunk_reads"] > fs.stats["chunk_reads"]


def test_nothing_to_light_is_an_error(demo_renderer):
    with pytest.raises(InputError, match="nothing lights the scene"):
        demo_renderer.render(Camera.orbit(0, 0, 4.0), [])


@pytest.fixture(scope="module")
def per_view_store(tiny_store, tmp_path_factory):
    """The tiny doll acquired again with every view's light set in its own random order: per-view
    light sets (``rig.shared_lights`` is False) that are physically the shared set of
    ``tiny_store``."""
    from srf.acquire import acquire
    from srf.build import build
    from srf.rig import Rig

    base = SrfStore.open(tiny_store).rig
    rng = np.random.default_rng(0)
    perm = np.stack([rng.permutation(base.n_lights) for _ in range(base.n_views)])[..., None]
    rig = Rig(K=base.K, R=base.R, t=base.t, size=base.size,
              light_dir=np.take_along_axis(base.light_dir, perm, 1),
              light_rgb=np.take_along_axis(base.light_rgb, perm, 1), name=base.name, meta=base.meta)
    path = tmp_path_factory.mktemp("per_view") / "doll.srf"
    acquire(path, scene="doll", preset="tiny", rig=rig)
    build(str(path))
    return SrfStore.open(path, require=("acquire", "codes", "impostor"))


def test_per_view_light_sets_render_as_the_shared_set(tiny_store, per_view_store, monkeypatch):
    """The per-view light path (light weights per selected camera) renders what the shared
    path renders when each view's set is the shared one reordered: undeformed and deformed,
    point and directional lights, and an environment sampled into directional lights."""
    from srf import warps
    from srf.render import renderer as rmod
    from srf.render.envmap import EnvironmentMap

    # the shared path's environment weights per surfel, as the per-view path's (it weighs
    # clusters of surfels by default: tested in test_envmap)
    monkeypatch.setattr(rmod, "ENV_MAP_LEVELS", 0)

    shared = SrfStore.open(tiny_store, require=("acquire", "codes", "impostor"))
    assert shared.rig.shared_lights and not per_view_store.rig.shared_lights
    cam = Camera.orbit(40, 20, 3.6, 32, 64, 64)
    lights = [PointLight((1.6, -1.2, 1.4), (9.0, 7.0, 5.0)), PointLight((-1.4, 1.6, 0.8), (2.0, 3.0, 7.0)),
              DirectionalLight((0.3, -0.4, 0.8), (0.5, 0.4, 0.3))]
    env = EnvironmentMap.builtin("studio")
    warp = warps.parse_warp("sinusoid")
    # (linear light blending: the cosine prior shapes shared sets only, design §10)
    for opts, kw in ((RenderOptions(light_prior="none"), {"lights": lights}),
                     (RenderOptions(env_path="sample", env_samples=24, light_prior="none"), {"env": env})):
        rs, rp = Renderer(shared, opts), Renderer(per_view_store, opts)
        for deform in (False, True):
            fs = rs.render(cam, deformed=rs.deform(warp, 0.2) if deform else None, **kw)
            fp = rp.render(cam, deformed=rp.deform(warp, 0.2) if deform else None, **kw)
            m = fs.alpha > 0.5
            assert m.sum() > 200 and np.array_equal(fs.alpha > 0.5, fp.alpha > 0.5)
            peak = fs.rgb[m].max()
            assert peak > 0 and np.abs(fs.rgb - fp.rgb).max() < 1e-5 * peak
    # projecting a map onto "the" acquisition lights needs one set: by default the map is
    # sampled into directional lights instead, and asking for the projection is a clean error
    f = Renderer(per_view_store).render(cam, env=env)
    assert f.stats["env_path"] == "sample" and float(f.rgb.max()) > 0
    with pytest.raises(InputError, match="one light set shared by all views"):
        Renderer(per_view_store, RenderOptions(env_path="project")).render(cam, env=env)


def test_per_view_dense_path_equals_the_raw_operations(per_view_store, monkeypatch):
    """Per-view light sets: the fused dense per-camera weights render what the raw (surfel,
    camera, light) operations render, for point lights and an environment's samples; the kernel
    against its NumPy twin, with and without the prior, mapped and not."""
    from srf._kernels.frame import DIRECTIONAL, POINT, light_dense_views, light_dense_views_ref
    from srf._kernels.ulr import light_table
    from srf.render import renderer as rmod
    from srf.render.envmap import EnvironmentMap

    cam = Camera.orbit(40, 20, 3.6, 32, 64, 64)
    lights = [PointLight((1.6, -1.2, 1.4), (9.0, 7.0, 5.0)), DirectionalLight((0.3, -0.4, 0.8), (0.5, 0.4, 0.3))]
    env = EnvironmentMap.builtin("studio")
    for prior in ("cosine", "none"):  # with the cosine prior, the gains of both paths agree too
        opts = RenderOptions(light_prior=prior, env_samples=24)
        for kw in ({"lights": lights}, {"env": env}):
            monkeypatch.setattr(rmod, "DENSE_CAMS_MAX_LIGHTS", 4096)
            dense = Renderer(per_view_store, opts).render(cam, **kw)
            monkeypatch.setattr(rmod, "DENSE_CAMS_MAX_LIGHTS", 0)
            raw = Renderer(per_view_store, opts).render(cam, **kw)
            peak = raw.rgb.max()
            assert peak > 0 and np.abs(dense.rgb - raw.rgb).max() < 1e-5 * peak, (prior, list(kw))
            assert dense.stats["merged_ops"] == raw.stats["merged_ops"]

    rng = np.random.default_rng(5)
    n, V, T, L, k, kc, nf = 400, 7, 4, 11, 4, 3, 4
    p = rng.normal(size=(n, 3)).astype(np.float32)
    p[:5] = [0.4, 0.2, -0.3]  # at the point light: no direction, no intensity (skipped)
    kind = np.array([POINT, DIRECTIONAL, POINT], np.int32)
    vec = np.array([[0.4, 0.2, -0.3], [0.0, 0.6, 0.8], [2.0, -1.0, 0.5]])
    rgb = np.array([[1.0, 2.0, 0.5], [0.3, 0.3, 0.3], [4.0, 1.0, 1.0]])
    att = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.2, 0.0]])
    cams = rng.integers(-1, V, size=(n, kc)).astype(np.int32)
    set_of = rng.integers(0, T, size=V).astype(np.int32)
    D = rng.normal(size=(T, L, 3))
    D = np.ascontiguousarray(np.swapaxes(D / np.linalg.norm(D, axis=2, keepdims=True), 1, 2))
    tabs = [light_table(D[t], nf, k) for t in range(T)]
    Kc = max(c.shape[1] for c, _ in tabs)
    cand = np.full((T, 6 * nf * nf, Kc), -1, np.int32)
    for t, (c, _) in enumerate(tabs):
        cand[t, :, : c.shape[1]] = c
    count = np.stack([m for _, m in tabs]).astype(np.int32)
    n0 = rng.normal(size=(n, 3))
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    Lm = rng.normal(size=(n, 3, 3)) * 0.2 + np.eye(3)
    outs = {}
    for has_L in (False, True):
        for prior in (False, True):
            out = np.full((n, kc, L, 3), np.nan, np.float32)  # every entry is written
            bad = light_dense_views(p, Lm, has_L, kind, vec, rgb, att, cams, set_of, D, k, nf, cand, count, out,
                                    n0, prior)
            ref, bad_ref = light_dense_views_ref(p, Lm, has_L, kind, vec, rgb, att, cams, set_of, D, k, n0, prior)
            np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
            assert not bad.any() and not bad_ref.any()
            assert np.all(out[cams < 0] == 0) and np.any(out > 0)
            outs[has_L, prior] = out
    assert np.abs(outs[False, True] - outs[False, False]).max() > 0.1  # the prior changes things
    assert np.abs(outs[True, False] - outs[False, False]).max() > 0.1  # so does the map
    # a non-finite light is flagged
    vec_bad = vec.copy()
    vec_bad[1] = np.nan
    bad = light_dense_views(p, Lm, False, kind, vec_bad, rgb, att, cams, set_of, D, k, nf, cand, count,
                            np.empty((n, kc, L, 3), np.float32), n0, False)
    assert bad.all() and light_dense_views_ref(p, Lm, False, kind, vec_bad, rgb, att, cams, set_of, D, k)[1].all()
