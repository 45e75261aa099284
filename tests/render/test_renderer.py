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


def test_per_view_light_sets_render_as_the_shared_set(tiny_store, per_view_store):
    """The per-view light path (light weights per selected camera) renders what the shared
    path renders when each view's set is the shared one reordered: undeformed and deformed,
    point and directional lights, and an environment sampled into directional lights."""
    from srf import warps
    from srf.render.envmap import EnvironmentMap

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
    """Per-view light sets: the dense per-camera weights (a few new lights) render what the raw
    (surfel, camera, light) operations render; the kernel against its NumPy twin."""
    from srf._kernels.ulr import light_dense_cams, light_dense_cams_ref
    from srf.render import renderer as rmod

    cam = Camera.orbit(40, 20, 3.6, 32, 64, 64)
    lights = [PointLight((1.6, -1.2, 1.4), (9.0, 7.0, 5.0)), DirectionalLight((0.3, -0.4, 0.8), (0.5, 0.4, 0.3))]
    for prior in ("cosine", "none"):  # with the cosine prior, the gains of both paths agree too
        opts = RenderOptions(light_prior=prior)
        monkeypatch.setattr(rmod, "DENSE_CAMS_MAX_LIGHTS", 16)
        dense = Renderer(per_view_store, opts).render(cam, lights)
        monkeypatch.setattr(rmod, "DENSE_CAMS_MAX_LIGHTS", 0)
        raw = Renderer(per_view_store, opts).render(cam, lights)
        peak = raw.rgb.max()
        assert peak > 0 and np.abs(dense.rgb - raw.rgb).max() < 1e-5 * peak
        assert dense.stats["merged_ops"] == raw.stats["merged_ops"]

    rng = np.random.default_rng(5)
    m, N, V, L, k = 3, 400, 6, 11, 4
    l = rng.normal(size=(m, N, 3))
    l[0, :7] = 0.0  # a light at the surfel: skipped
    e = rng.uniform(0.1, 2.0, size=(m, N, 3)).astype(np.float32)
    sets = rng.integers(-1, V, size=(N, 3)).astype(np.int32)
    D = rng.normal(size=(V, L, 3))
    D = np.ascontiguousarray(np.swapaxes(D / np.linalg.norm(D, axis=2, keepdims=True), 1, 2))
    got = light_dense_cams(l, e, sets, D, k, np.zeros((N, 3, L, 3), np.float32), np.zeros((0, 3)), False)
    np.testing.assert_allclose(got, light_dense_cams_ref(l, e, sets, D, k), rtol=1e-5, atol=1e-6)
    assert np.all(got[sets < 0] == 0) and np.any(got > 0)
    # the cosine prior's gains per (query, slot): the kernel against the twin, and it changes things
    n0 = rng.normal(size=(N, 3))
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
    pri = light_dense_cams(l, e, sets, D, k, np.zeros((N, 3, L, 3), np.float32), n0, True)
    np.testing.assert_allclose(pri, light_dense_cams_ref(l, e, sets, D, k, n0, True), rtol=1e-5, atol=1e-6)
    assert np.abs(pri - got).max() > 0.1 and np.all(pri[sets < 0] == 0)
