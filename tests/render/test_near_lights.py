"""Near acquisition lights (``Rig.light_pos``): the kernel and its twin, the point-light law
(a render under an acquisition point light reproduces that image), directional lights on a
near capture, per-view near light sets, environment maps, the rig and store formats, and the
import/export round trip of a near capture."""

from __future__ import annotations

import numpy as np
import pytest

from srf import codec
from srf._kernels.ulr import light_select_near, light_select_near_ref
from srf.acquire import acquire
from srf.build import build
from srf.errors import InputError, RigError
from srf.render.envmap import EnvironmentMap
from srf.render.lights import DirectionalLight, PointLight
from srf.render.options import RenderOptions
from srf.render.renderer import Renderer
from srf.rig import Rig, directions_of, get_preset
from srf.store import SrfStore

#: acquisition lights at this many object radii (the doll fits the unit sphere)
DIST = 2.2


def _near_rig(per_view: bool = False) -> Rig:
    r = get_preset("tiny").rig()
    pos = DIST * r.light_dir
    if per_view:
        # lights fixed to the cameras (a DiLiGenT-like rig): each view's set turns with it
        ang = np.radians(15.0) * np.arange(r.n_views)
        c, s = np.cos(ang), np.sin(ang)
        Rz = np.zeros((r.n_views, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        pos = np.einsum("vij,vlj->vli", Rz, pos)
    return Rig(K=r.K, R=r.R, t=r.t, size=r.size, light_dir=directions_of(pos), light_rgb=r.light_rgb,
               name="near", meta=r.meta, light_pos=pos)


@pytest.fixture(scope="module")
def stores(tmp_path_factory, near_store, tiny_store):
    """near: the session's near-light doll; far: the session's tiny doll (directional lights,
    the same directions); near_pv: per-view near light sets, acquired here."""
    d = tmp_path_factory.mktemp("near")
    acquire(d / "near_pv.srf", scene="doll", preset="tiny", rig=_near_rig(per_view=True))
    build(str(d / "near_pv.srf"))
    return {name: SrfStore.open(p, require=("impostor",))
            for name, p in (("near", near_store), ("far", tiny_store), ("near_pv", d / "near_pv.srf"))}


def _psnr(gt, x, m):
    peak = float(np.percentile(gt[m], 99.5))
    return 10 * np.log10(peak**2 / float(np.mean((gt[m] - x[m]) ** 2)))


@pytest.mark.parametrize("shared", [True, False])
def test_kernel_twin(shared):
    rng = np.random.default_rng(3)
    N, S, L, k, kc = 700, 1 if shared else 5, 17, 3, 3
    Q = rng.normal(size=(S, L, 3)) * 2.5
    p0 = rng.normal(size=(N, 3)) * 0.5
    p0[5] = Q[0, 4]  # a query at a light: that light never enters
    l = rng.normal(size=(N, 3))
    sets = np.zeros((N, 1), np.int32) if shared else rng.integers(-1, S, size=(N, kc)).astype(np.int32)
    sets[5] = 0
    a = light_select_near(l, p0, Q, sets, k)
    b = light_select_near_ref(l, p0, Q, sets, k)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_allclose(a[1], b[1], atol=2e-6)
    np.testing.assert_allclose(a[2], b[2], rtol=1e-6)
    assert not np.any(a[0][5] == 4)
    live = a[0] >= 0
    d = Q[np.where(sets >= 0, sets, 0)[..., None].repeat(k, -1), np.maximum(a[0], 0)] - p0[:, None, None, :]
    np.testing.assert_allclose(a[2][live], np.einsum("...x,...x->...", d, d)[live], rtol=1e-5)


def _law(store, v, j) -> tuple[float, float]:
    """PSNR (dB) of the render of acquisition view v under a point light equal to acquisition
    light j against image j, and the ratio of their means."""
    cov = store.mask(v)
    m = cov > 0
    gt = codec.decode_view(store.code(v), cov)[j]  # premultiplied by the capture's coverage
    got = Renderer(store).render(store.rig.camera(v), [PointLight(store.rig.light_pos[v, j])]).rgb
    got = got * cov[..., None]  # the render's colours, at the capture's coverage
    return _psnr(gt, got, m), float(got[m].mean() / gt[m].mean())


def test_point_light_law(stores):
    """A render from acquisition view v under a point light equal to acquisition light j
    reproduces image j as well as a directional capture's render reproduces its own under its
    light (the tiny preset's 64 px renders reach 46 to 50 dB on either, weighted by the
    capture's coverage); without the r^2 gains the render would be about DIST^2 times too dark."""
    near, far = stores["near"], stores["far"]
    for v, j in ((7, 3), (0, 0), (13, 5)):
        db, ratio = _law(near, v, j)
        m = far.mask(v) > 0
        gtf = codec.decode_view(far.code(v), far.mask(v))[j]
        ref = Renderer(far).render(far.rig.camera(v), [DirectionalLight(far.rig.light_dir[v, j])]).rgb
        assert db > 40.0 and db > _psnr(gtf, ref * far.mask(v)[..., None], m) - 2.5, (v, j)
        assert ratio == pytest.approx(1.0, abs=0.2), (v, j)


def test_point_light_law_per_view_sets(stores):
    """The same law with light sets that turn with the cameras (the per-view path): view 0's
    set is the shared capture's, so it scores as the shared capture does there."""
    pv, near = stores["near_pv"], stores["near"]
    assert abs(_law(pv, 0, 0)[0] - _law(near, 0, 0)[0]) < 0.3
    for v, j in ((7, 3), (13, 5), (20, 9)):
        db, ratio = _law(pv, v, j)
        assert db > 14.0 and ratio == pytest.approx(1.0, abs=0.2), (v, j, db, ratio)


def test_directional_light_on_near_capture(stores):
    """A directional light on a near capture shades like the directional capture: the
    reflectance comes back through the acquisition lights' d^2."""
    near, far = stores["near"], stores["far"]
    for v, j in ((7, 3), (13, 5)):
        lt = [DirectionalLight(far.rig.light_dir[v, j])]
        a = Renderer(near).render(near.rig.camera(v), lt).rgb
        b = Renderer(far).render(far.rig.camera(v), lt).rgb
        m = far.mask(v) > 0
        assert _psnr(b, a, m) > 18.0
        assert a[m].mean() == pytest.approx(b[m].mean(), rel=0.25)


def test_environment_on_near_capture(stores):
    near = stores["near"]
    env = EnvironmentMap.builtin("studio")
    f = Renderer(near).render(near.rig.camera(4), env=env)
    assert f.stats["env_path"] == "sample" and float(f.rgb.max()) > 0
    with pytest.raises(InputError, match="near point lights"):
        Renderer(near, RenderOptions(env_path="project")).render(near.rig.camera(4), env=env)
    with pytest.raises(InputError, match="directional acquisition lights"):
        Renderer(near, RenderOptions(lookup="fitted-brdf")).render(near.rig.camera(4), [DirectionalLight([0, 0, 1])])


def test_rig_and_store_formats(stores, tmp_path):
    near = stores["near"]
    rig = near.rig
    assert rig.near and rig.shared_lights and not stores["near_pv"].rig.shared_lights
    np.testing.assert_array_equal(rig.light_pos, _near_rig().light_pos)
    rig.to_json(tmp_path / "r.json")
    back = Rig.from_json(tmp_path / "r.json")
    np.testing.assert_allclose(back.light_pos, rig.light_pos)
    assert back.near
    pos = rig.light_pos.copy()
    pos[2, 5] = 0.0
    with pytest.raises(RigError, match="centre"):
        Rig(K=rig.K, R=rig.R, t=rig.t, size=rig.size, light_dir=rig.light_dir, light_rgb=rig.light_rgb,
            light_pos=pos)
    with pytest.raises(RigError, match="directions of light_pos"):
        Rig(K=rig.K, R=rig.R, t=rig.t, size=rig.size, light_dir=rig.light_dir[:, ::-1], light_rgb=rig.light_rgb,
            light_pos=rig.light_pos)


def test_near_import_round_trip(stores, tmp_path):
    """A near capture exported in the folder layout (light positions, capture units) and
    imported back in millimetres renders its captured images as the original store does."""
    import json

    from srf.export import export_store
    from srf.ingest.pipeline import import_capture

    near = stores["near"]
    export_store(near.path, tmp_path / "f")
    doc = json.loads((tmp_path / "f" / "capture.json").read_text())
    assert "position" in doc["lights"][0]
    # the same capture in millimetres, without its bounds: the frame must rescale the lights'
    # intensities by 1000^2 (their 1 / d^2 falloff)
    for cam in doc["cameras"]:
        cam["t"] = (1000.0 * np.asarray(cam["t"])).tolist()
    for li in doc["lights"]:
        li["position"] = (1000.0 * np.asarray(li["position"])).tolist()
        li["rgb"] = (1e6 * np.asarray(li["rgb"])).tolist()
    del doc["bounds"]
    (tmp_path / "f" / "capture.json").write_text(json.dumps(doc))
    res = import_capture(tmp_path / "f", tmp_path / "mm.srf")
    build(str(res.path))
    mm = SrfStore.open(res.path, require=("impostor",))
    assert mm.rig.near
    for v, j in ((7, 3), (13, 5)):
        m = near.mask(v) > 0
        gt = codec.decode_view(near.code(v), near.mask(v))[j]
        gt_mm = codec.decode_view(mm.code(v), mm.mask(v))[j] * mm.rig.light_rgb[v, j].astype(np.float32)
        a = Renderer(near).render(near.rig.camera(v), [PointLight(near.rig.light_pos[v, j])]).rgb
        b = Renderer(mm).render(mm.rig.camera(v), [PointLight(mm.rig.light_pos[v, j], mm.rig.light_rgb[v, j])]).rgb
        # mm's light j, at its own intensity, is the captured lamp: the same image, in the
        # capture's units (its codes hold the original's images within the codec's error)
        assert _psnr(gt, gt_mm, m) > 30.0, (v, j)
        assert abs(_psnr(gt_mm, b, mm.mask(v) > 0) - _psnr(gt, a, m)) < 1.0, (v, j)
