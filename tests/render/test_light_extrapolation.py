"""Light extrapolation in the frame statistics: a new light farther than LIGHT_EXTRAPOLATION_DEG
from every acquisition light of the set a surfel blends from (and above its tangent plane) is
counted (``surfels_light_extrapolated``), as view extrapolation is. The kernel against its NumPy
twin, then renders of a stage capture whose lights are fixed to the cameras (a DiLiGenT-MV-like
rig: each view's lights lie in a cone around its viewing direction)."""

from __future__ import annotations

import numpy as np
import pytest

from srf._kernels.frame import light_extrapolation, light_extrapolation_ref, light_order
from srf.acquire import acquire
from srf.build import build
from srf.render.lights import DirectionalLight
from srf.render.options import LIGHT_EXTRAPOLATION_DEG
from srf.render.renderer import Renderer
from srf.rig import Rig, get_preset
from srf.store import SrfStore

COS = float(np.cos(np.radians(LIGHT_EXTRAPOLATION_DEG)))
# what the cosine prior must gain over linear blending (measured: side 16.85 against 10.33 dB,
# back 18.86 against 0.29 dB)
MARGIN_DB = {"side": 4.0, "back": 10.0}


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


@pytest.mark.parametrize("near", [False, True])
@pytest.mark.parametrize("sets", [1, 6])
@pytest.mark.parametrize("mapped", [False, True])
def test_kernel_twin(near, sets, mapped):
    rng = np.random.default_rng(7 + sets + near + 2 * mapped)
    m, n, N, L = 4, 500, 800, 9
    kind = np.array([0, 1, 0, 1], np.int32)
    vec = rng.normal(size=(m, 3))
    vec[kind == 0] = _unit(vec[kind == 0])
    vec[kind == 1] *= 2.0
    pa = (0.3 * rng.normal(size=(n, 3))).astype(np.float32)
    Lm = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0] if mapped else np.zeros((0, 3, 3))
    u0 = rng.normal(size=(N, 3)).astype(np.float32)
    v0 = rng.normal(size=(N, 3)).astype(np.float32)
    set_of = rng.integers(-1, sets, n).astype(np.int32)
    D = _unit(rng.normal(size=(sets, L, 3)))
    P = 2.5 * D
    p0 = (0.3 * rng.normal(size=(N, 3))).astype(np.float32)
    a = rng.choice(N, n, replace=False).astype(np.int64)
    args = (kind, vec, pa, Lm, u0, v0, a, set_of, D, P, p0, near, COS)
    got, ref = light_extrapolation(*args, light_order(vec, D)), light_extrapolation_ref(*args)
    # the order the lights are tried in does not change the result
    rev = np.ascontiguousarray(np.broadcast_to(np.arange(L)[::-1], (sets, m, L)), np.int32)
    assert light_extrapolation(*args, rev) == got
    assert got[0] == ref[0] and got[0] > 0
    assert got[1] == pytest.approx(ref[1], abs=1e-9)
    assert LIGHT_EXTRAPOLATION_DEG < got[1] <= 180.0
    # a shared set holding the directional lights themselves: they are never extrapolated
    D2 = np.broadcast_to(vec[kind == 0][None], (1, 2, 3)).copy()
    only = (kind[kind == 0], vec[kind == 0], pa, np.zeros((0, 3, 3)), u0, v0, a, np.zeros(n, np.int32), D2, D2, p0,
            False, COS)
    assert light_extrapolation(*only, light_order(only[1], D2)) == (0, 0.0) == light_extrapolation_ref(*only)


def _camera_fixed_rig() -> Rig:
    """The tiny preset's cameras, each with 12 lights within 25 degrees of its own direction
    from the object (lights fixed to the camera)."""
    r = get_preset("tiny").rig()
    dirs = []
    for C in r.centers:
        c = _unit(C)
        e1 = _unit(np.cross(c, [0.0, 0.0, 1.0] if abs(c[2]) < 0.9 else [1.0, 0.0, 0.0]))
        e2 = np.cross(c, e1)
        ring = []
        for k in range(12):
            t = np.radians(12.0 if k < 6 else 25.0)
            ph = 2 * np.pi * (k % 6) / 6 + (0.5 if k >= 6 else 0.0)
            ring.append(np.cos(t) * c + np.sin(t) * (np.cos(ph) * e1 + np.sin(ph) * e2))
        dirs.append(ring)
    return Rig(K=r.K, R=r.R, t=r.t, size=r.size, light_dir=np.array(dirs), light_rgb=np.ones((r.n_views, 12, 3)),
               name="camera-fixed", meta=r.meta)


@pytest.fixture(scope="module")
def fixed(tmp_path_factory):
    p = tmp_path_factory.mktemp("lx") / "fixed.srf"
    acquire(p, scene="doll", preset="tiny", rig=_camera_fixed_rig())
    build(str(p))
    return SrfStore.open(p, require=("impostor",))


def test_camera_fixed_lights_count_extrapolation(fixed, tiny_store):
    """From view 0, a light along the camera is inside its set's cone: nothing extrapolated;
    one from the side, 90 degrees away, is beyond every set the surfels blend from. The stage's
    own rig, its lights all around, covers that light."""
    st = fixed
    cam = st.rig.camera(0)
    c = _unit(st.rig.centers[0])
    side = _unit(np.cross(c, [0.0, 0.0, 1.0]))
    r = Renderer(st)
    along = r.render(cam, [DirectionalLight(c)]).stats
    across = r.render(cam, [DirectionalLight(side)]).stats
    assert along["surfels_light_extrapolated"] == 0 and along["light_extrapolation_max_deg"] == 0.0
    assert across["surfels_light_extrapolated"] > 0.3 * across["surfels_active"]
    assert across["light_extrapolation_max_deg"] > 60.0
    full = Renderer(SrfStore.open(tiny_store, require=("impostor",))).render(cam, [DirectionalLight(side)]).stats
    assert full["surfels_light_extrapolated"] < 0.1 * full["surfels_active"]
    # an environment's samples are not counted (a map lights every side)
    from srf.render.envmap import EnvironmentMap

    env = r.render(cam, [], env=EnvironmentMap.builtin("studio")).stats
    assert env["surfels_light_extrapolated"] == 0


def test_light_subset_on_per_view_sets(fixed):
    """RenderOptions.lights on a light set per view (the per-camera path maps the subset's
    light indices back to the store's): every light as a subset renders the full set's bits,
    a subset without light j renders acquisition light j from the others."""
    from srf.render.options import RenderOptions

    st, v, j = fixed, 6, 3
    light = [DirectionalLight(st.rig.light_dir[v, j])]
    full = Renderer(st).render(st.rig.camera(v), light).rgb
    same = Renderer(st, RenderOptions(lights=tuple(range(st.n_lights)))).render(st.rig.camera(v), light).rgb
    np.testing.assert_array_equal(full, same)
    without = Renderer(st, RenderOptions(lights=tuple(i for i in range(st.n_lights) if i != j)))
    assert np.abs(without.render(st.rig.camera(v), light).rgb - full).max() > 1e-3


@pytest.mark.parametrize("where", ["side", "back"])
def test_cosine_prior_extrapolates_camera_fixed_lights(fixed, where):
    """Lights fixed to the cameras cover a cone around each view. A new light from the side or
    from behind the object lies outside every set the surfels blend from: linear blending
    shades them with the nearest (frontal) lights, as if lit from the front; the cosine prior
    scales each blend by the surfel's cosine to the new light over the blend's (design §11), so
    the side light shades the side it faces, and a light from behind leaves the front dark.
    Scored against the stage's render of the same view and light."""
    from srf.capture.scenes import builtin_scene
    from srf.capture.stage import DirectionalLights, LightStage
    from srf.metrics import exposure_of, psnr_masked
    from srf.render.options import RenderOptions
    from srf.viz import to_ldr

    st = fixed
    cam = st.rig.camera(0)
    c = _unit(st.rig.centers[0])
    side = _unit(np.cross(c, [0.0, 0.0, 1.0]))
    d = _unit(side + 0.2 * c) if where == "side" else _unit(-c + 0.3 * side)
    truth = LightStage(builtin_scene("doll"), spp=2).render(cam, DirectionalLights(d[None]), combine=True)
    m = truth.mask > 0.5
    k = exposure_of(truth.images, truth.mask)
    g = to_ldr(truth.images, k)
    got = {}
    for prior in ("cosine", "none"):
        f = Renderer(st, RenderOptions(light_prior=prior)).render(cam, [DirectionalLight(d)])
        got[prior] = (psnr_masked(g, to_ldr(f.rgb, k), m), float(f.rgb[m].mean()), f.stats)
    if where == "side":  # the frame statistics count the surfels it extrapolates for
        assert got["cosine"][2]["surfels_light_extrapolated"] > 0.3 * got["cosine"][2]["surfels_active"]
    assert got["cosine"][0] > got["none"][0] + MARGIN_DB[where]
    if where == "back":  # the front is dark in the truth: linear blending lights it
        assert got["cosine"][1] < 0.5 * got["none"][1]
