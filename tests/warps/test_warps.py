"""Warps (srf.warps, design §8): Jacobians, composition, keyframes, parsing, degeneracy, and the
doll's arm lift."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from srf import warps as W
from srf.capture import doll as doll_rig
from srf.capture.scenes import builtin_scene
from srf.errors import InputError


def ball(n: int, seed: int, radius: float = 0.95) -> np.ndarray:
    """n points uniform in the ball of ``radius`` (explicit seed)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * radius * rng.uniform(0.0, 1.0, (n, 1)) ** (1.0 / 3.0)


@pytest.fixture(scope="module")
def doll():
    return builtin_scene("doll")


# Non-trivial parameters for every warp of the registry.
SAMPLES = {
    "identity": "identity",
    "rigid": "rigid:axis=1/0.5/2,angle=40,center=0.1/0/0.2,translate=0.05/-0.04/0.03",
    "scale": "scale:s=1.5,sx=0.5,sz=2,center=0/0.1/0",
    "stretch": "stretch:factor=2,axis=1/1/0,center=0/0/0.3",
    "shear": "shear:k=0.3,along=y,by=x,center=0/0/0.2",
    "twist": "twist:rate=60,axis=0/1/1,center=0.1/0/0",
    "bend": "bend:angle=75,z0=-0.6,z1=0.5,direction=30",
    "taper": "taper:k=0.4,z0=0.2,axis=1/0/1",
    "sinusoid": "sinusoid:amplitude=0.1,wavelength=0.9,phase=20,speed=0.5,direction=1/1/0,along=0/0.3/1",
    "ffd": "ffd:res=4,amplitude=0.08,seed=3",
    "rbf": "rbf:x=0.1,y=0.2,z=0.3,dx=0.1,dy=-0.05,dz=0.08,radius=0.5",
    "skin": "skin:rig=doll,arm=both,angle=70",
}


def test_samples_cover_the_registry():
    assert set(SAMPLES) == set(W.WARPS)


# --------------------------------------------------------------------------------------------
# Jacobians
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_analytic_jacobian_matches_central_differences(name, doll):
    w = W.parse_warp(SAMPLES[name])
    assert w.name == name and type(w).analytic_jacobian
    x = ball(300, seed=sorted(SAMPLES).index(name))
    if name == "skin":
        # the interesting part is the shoulder's blend region
        sh = doll_rig.arm("left")[0] + doll_rig.LIFT
        near = doll.vertices[np.linalg.norm(np.abs(doll.vertices) - np.abs(sh), axis=1) < 0.2]
        x = np.concatenate([x, near[::7] + np.random.default_rng(1).normal(0, 0.01, (len(near[::7]), 3))])
    y, J = w.map_and_jacobian(x, 0.3)
    np.testing.assert_allclose(y, w(x, 0.3), rtol=0, atol=1e-14)
    Jn = W.central_jacobian(w, x, 0.3, eps=1e-6)
    np.testing.assert_allclose(J, Jn, rtol=1e-5, atol=1e-6)
    assert not np.allclose(J, np.eye(3)) or name == "identity"


def test_central_jacobian_of_a_known_map():
    w = W.FunctionWarp(lambda x, t: np.stack([x[:, 0] * x[:, 1], np.sin(x[:, 2]), x[:, 0] ** 2], 1))
    x = ball(50, 2)
    J = W.central_jacobian(w, x, 0.0)
    exact = np.zeros((50, 3, 3))
    exact[:, 0, 0], exact[:, 0, 1] = x[:, 1], x[:, 0]
    exact[:, 1, 2] = np.cos(x[:, 2])
    exact[:, 2, 0] = 2 * x[:, 0]
    np.testing.assert_allclose(J, exact, atol=1e-7)
    np.testing.assert_allclose(w.jacobian(x), exact, atol=1e-7)  # the fallback


def test_compose_chain_rule():
    a, b = W.parse_warp(SAMPLES["bend"]), W.parse_warp(SAMPLES["twist"])
    c = W.Compose([a, b, W.parse_warp(SAMPLES["rigid"])])
    x = ball(200, 5)
    y1, J1 = a.map_and_jacobian(x)
    y2, J2 = b.map_and_jacobian(y1)
    J3 = W.parse_warp(SAMPLES["rigid"]).jacobian(y2)
    y, J = c.map_and_jacobian(x)
    np.testing.assert_allclose(y, W.parse_warp(SAMPLES["rigid"])(y2), atol=1e-14)
    np.testing.assert_allclose(J, J3 @ J2 @ J1, atol=1e-12)
    np.testing.assert_allclose(J, W.central_jacobian(c, x, 0.0, 1e-6), rtol=1e-5, atol=1e-6)
    assert c.analytic_jacobian
    assert W.describe(c).count(" then ") == 2


def test_identity_and_empty_stack():
    x = ball(40, 6)
    for w in (W.Identity(), W.parse_warp("identity"), W.parse_warps([]), W.Compose([])):
        y, J = w.map_and_jacobian(x)
        np.testing.assert_array_equal(y, x)
        np.testing.assert_array_equal(J, np.broadcast_to(np.eye(3), (40, 3, 3)))


@settings(max_examples=25, derandomize=True, deadline=None)
@given(angle=st.floats(-720, 720), ax=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
       tr=st.tuples(*[st.floats(-1, 1)] * 3))
def test_rigid_is_a_rotation(angle, ax, tr):
    w = W.build_warp("rigid", {"axis": list(ax), "angle": angle, "translate": list(tr), "center": [0.1, -0.2, 0.3]})
    x = ball(30, 7)
    y, J = w.map_and_jacobian(x)
    R = J[0]
    np.testing.assert_allclose(J, np.broadcast_to(R, J.shape), atol=0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    np.testing.assert_allclose(R @ (np.asarray(ax) / np.linalg.norm(ax)), np.asarray(ax) / np.linalg.norm(ax), atol=1e-12)
    dx = np.linalg.norm(x[:, None] - x[None], axis=-1)
    dy = np.linalg.norm(y[:, None] - y[None], axis=-1)
    np.testing.assert_allclose(dy, dx, atol=1e-12)
    np.testing.assert_allclose(w(np.array([[0.1, -0.2, 0.3]])), [np.array([0.1, -0.2, 0.3]) + tr], atol=1e-12)


def test_rigid_quarter_turn():
    w = W.parse_warp("rigid:axis=z,angle=90")
    np.testing.assert_allclose(w(np.array([[1.0, 0, 0]])), [[0, 1, 0]], atol=1e-15)


def test_linear_warps_closed_forms():
    x = ball(100, 8)
    y, J = W.parse_warp("stretch:factor=3,axis=y").map_and_jacobian(x)
    np.testing.assert_allclose(y, x * [1, 3, 1], atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(J), 3.0)
    y = W.parse_warp("shear:k=0.5").map_and_jacobian(x)[0]
    np.testing.assert_allclose(y - x, np.stack([0.5 * x[:, 2], 0 * x[:, 0], 0 * x[:, 0]], 1), atol=1e-15)
    y, J = W.parse_warp("scale:s=2,sy=0.5,center=0/0/1").map_and_jacobian(x)
    np.testing.assert_allclose(y, (x - [0, 0, 1]) * [2, 1, 2] + [0, 0, 1], atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(J), 4.0)


def test_twist_rotates_by_rate_times_height():
    w = W.parse_warp("twist:rate=60")
    x = np.array([[1.0, 0.0, 1.5], [1.0, 0.0, -1.0], [0.0, 0.0, 0.7]])
    y, J = w.map_and_jacobian(x)
    np.testing.assert_allclose(y[0], [math.cos(math.radians(90)), math.sin(math.radians(90)), 1.5], atol=1e-12)
    np.testing.assert_allclose(y[1], [math.cos(math.radians(-60)), math.sin(math.radians(-60)), -1.0], atol=1e-12)
    np.testing.assert_allclose(y[2], x[2], atol=1e-15)  # the axis stays
    np.testing.assert_allclose(np.linalg.det(J), 1.0, atol=1e-12)
    # angle = the total twist between s = -1 and s = +1
    np.testing.assert_allclose(W.parse_warp("twist:angle=120")(x), y, atol=1e-12)


def test_bend_geometry():
    w = W.parse_warp("bend:angle=90,z0=-0.5,z1=0.5")
    # below the range nothing moves
    lo = ball(50, 9) * 0.3 + [0, 0, -0.9]
    y, J = w.map_and_jacobian(lo)
    np.testing.assert_array_equal(y, lo)
    # the axis keeps its length (|dC/dz| = 1) and turns by the full angle above the range
    z = np.linspace(-0.8, 0.9, 101)
    axis = np.stack([0 * z, 0 * z, z], 1)
    Ja = w.jacobian(axis)
    np.testing.assert_allclose(np.linalg.norm(Ja[:, :, 2], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(Ja[-1, :, 2], [1, 0, 0], atol=1e-12)  # 90 degrees: toward +x
    top = ball(50, 10) * 0.2 + [0, 0, 0.8]
    Jt = w.jacobian(top)
    np.testing.assert_allclose(Jt @ np.swapaxes(Jt, 1, 2), np.broadcast_to(np.eye(3), Jt.shape), atol=1e-12)
    # the end of the range: C(z1) = int (sin theta, cos theta) dz, checked by trapezoid
    s = np.linspace(0, 1, 200001)
    th = math.pi / 2 * s * s * (3 - 2 * s)
    cx, cz = np.trapezoid(np.sin(th), s), np.trapezoid(np.cos(th), s)
    np.testing.assert_allclose(w(np.array([[0, 0, 0.5]]))[0], [cx, 0, -0.5 + cz], atol=1e-9)
    # det = 1 - x' kappa: compressed on the bending side
    m = np.array([[0.2, 0, 0.0], [-0.2, 0, 0.0]])
    d = np.linalg.det(w.jacobian(m))
    kappa = math.pi / 2 * 1.5  # peak curvature at the middle
    np.testing.assert_allclose(d, [1 - 0.2 * kappa, 1 + 0.2 * kappa], atol=1e-12)
    # direction 90 bends toward +y
    w90 = W.parse_warp("bend:angle=90,z0=-0.5,z1=0.5,direction=90")
    np.testing.assert_allclose(w90.jacobian(np.array([[0, 0, 0.9]]))[0, :, 2], [0, 1, 0], atol=1e-12)


def test_taper_sinusoid_ffd_rbf_closed_forms():
    x = ball(100, 11)
    y, J = W.parse_warp("taper:k=0.5,z0=0.1").map_and_jacobian(x)
    f = 1 + 0.5 * (x[:, 2] - 0.1)
    np.testing.assert_allclose(y, x * np.stack([f, f, np.ones_like(f)], 1), atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(J), f ** 2, rtol=1e-12)
    s = W.parse_warp("sinusoid:speed=0.25")
    y = s(x, 1.0)  # a quarter period later: sin(. + pi/2) = cos(.)
    np.testing.assert_allclose(y[:, 0] - x[:, 0], 0.08 * np.cos(2 * np.pi * x[:, 2] / 1.2), atol=1e-15)
    np.testing.assert_allclose(y[:, 1:], x[:, 1:], atol=0)
    # FFD: constant displacements translate (linear precision), zero displacements do nothing
    D = np.zeros((3, 4, 2, 3)) + [0.1, -0.2, 0.05]
    y = W.build_warp("ffd", {"displacements": D.tolist()})(x)
    np.testing.assert_allclose(y, x + [0.1, -0.2, 0.05], atol=1e-14)
    out = np.array([[1.5, 0.0, 0.0], [0.0, -3.0, 0.2]])
    f = W.parse_warp("ffd:amplitude=0.1,seed=4")
    np.testing.assert_allclose(f(out) - out, f(np.clip(out, -1, 1)) - np.clip(out, -1, 1), atol=1e-15)
    # RBF: each handle moves by its displacement exactly, nothing moves beyond the radius
    r = W.build_warp("rbf", {"radius": 0.5, "handles": [
        {"center": [0, 0, 0.3], "displacement": [0.1, 0, 0]},
        {"center": [0.2, 0, 0.3], "displacement": [0, 0.05, -0.05]},
        {"center": [0, 0, -0.4]}]})
    c = np.array([[0, 0, 0.3], [0.2, 0, 0.3], [0, 0, -0.4]])
    np.testing.assert_allclose(r(c) - c, [[0.1, 0, 0], [0, 0.05, -0.05], [0, 0, 0]], atol=1e-14)
    far = np.array([[0.9, 0, 0.3], [0, 0.0, 0.85]])
    np.testing.assert_array_equal(r(far), far)


def test_generic_skin_bones_and_parents():
    bones = [
        {"name": "upper", "joint": [0, 0, 0], "tail": [0, 0, -0.5], "axis": "x", "angle": 90,
         "radius": 0.05, "falloff": 0.05, "ramp": [0.05, 0.15]},
        {"name": "lower", "joint": [0, 0, -0.5], "tail": [0, 0, -1.0], "axis": "x", "angle": [[0, 0], [1, 90]],
         "radius": 0.05, "falloff": 0.05, "parent": "upper"},
    ]
    w = W.build_warp("skin", {"bones": bones})
    # a point on the upper bone (full weight) rotates 90 about +X at the origin: (0,0,-0.3) -> (0,0.3,0)
    np.testing.assert_allclose(w(np.array([[0, 0, -0.3]]), 0.0), [[0, 0.3, 0]], atol=1e-12)
    # the lower bone follows its parent at t = 0 and adds its own turn at t = 1
    p = np.array([[0, 0, -0.9]])
    np.testing.assert_allclose(w(p, 0.0), [[0, 0.9, 0]], atol=1e-12)
    np.testing.assert_allclose(w(p, 1.0), [[0, 0.5, 0.4]], atol=1e-12)
    # far from every bone nothing moves
    q = np.array([[0.5, 0.5, 0.5], [-0.4, 0, -0.6]])
    np.testing.assert_array_equal(w(q, 1.0), q)
    wb, _, root = w.weights(np.concatenate([q, p]))
    np.testing.assert_allclose(wb.sum(1) + root, 1.0, atol=1e-15)
    x = np.concatenate([ball(200, 12) * 0.2 + [0, 0, -0.5], ball(100, 13) * 0.1])
    np.testing.assert_allclose(w.jacobian(x, 0.5), W.central_jacobian(w, x, 0.5, 1e-6), rtol=1e-5, atol=1e-6)
    with pytest.raises(InputError, match="parent"):
        W.build_warp("skin", {"bones": [dict(bones[1], parent="nope")]})
    with pytest.raises(InputError, match="'tail'"):
        W.build_warp("skin", {"bones": [{"joint": [0, 0, 0]}]})


# --------------------------------------------------------------------------------------------
# Keyframes
# --------------------------------------------------------------------------------------------


def test_keyframes_interpolate_continuously():
    k = W.Keyframes.make("warp 'x'", "a", [(0.0, 0.0), (1.0, 90.0), (3.0, 30.0), (4.0, 30.0)])
    for t, v in zip(k.times, k.values):
        assert k(t) == pytest.approx(v, abs=1e-12)
    ts = np.concatenate([np.linspace(-1, 5, 601), k.times])
    for t in ts:
        assert abs(k(t + 1e-7) - k(t)) < 1e-4
    assert k(-3.0) == 0.0 and k(9.0) == 30.0
    # monotone cubic: no overshoot between keys, C1 across a key
    vals = np.array([k(t) for t in np.linspace(0, 4, 401)])
    assert vals.min() >= 0.0 and vals.max() <= 90.0 + 1e-12
    h = 1e-6
    left, right = (k(3.0) - k(3.0 - h)) / h, (k(3.0 + h) - k(3.0)) / h
    assert abs(left - right) < 1e-3
    # two keys: linear
    lin = W.Keyframes.make("w", "a", [(0.0, 0.0), (2.0, 10.0)])
    assert lin(0.5) == pytest.approx(2.5)


def test_keyframed_warp_parameters():
    w = W.parse_warp("rigid:angle=0@0,90@1,translate=0/0/0@0,0.2/0/0.4@2,axis=x")
    assert isinstance(w.params["angle"], W.Keyframes)
    p = w.at(1.0)
    assert p["angle"] == pytest.approx(90.0)
    np.testing.assert_allclose(p["translate"], [0.1, 0, 0.2], atol=1e-12)
    np.testing.assert_allclose(p["axis"], [1, 0, 0])
    assert w.at(-5)["angle"] == 0.0 and w.at(7)["angle"] == pytest.approx(90.0)
    x = ball(10, 14)
    np.testing.assert_allclose(w(x, 0.0), x, atol=1e-15)
    assert not np.allclose(w(x, 0.5), x)
    # file form keyframes, including vectors
    f = W.build_warp("rigid", {"angle": [[0, 0], [1, 90]], "axis": "x",
                               "translate": [[0, [0, 0, 0]], [2, [0.2, 0, 0.4]]]})
    assert f == w


@pytest.mark.parametrize("spec", ["rigid:angle=0@1,90@0", "rigid:angle=0@1,90@1", "bend:angle=10@0,20@2,30@1"])
def test_keyframes_out_of_order(spec):
    with pytest.raises(InputError, match=r"key 'angle'.*keyframes out of order"):
        W.parse_warp(spec)
    with pytest.raises(InputError, match="keyframes out of order"):
        W.build_warp("rigid", {"translate": [[1, [0, 0, 0]], [0, [1, 0, 0]]]})


def test_keyframed_values_are_range_checked():
    with pytest.raises(InputError, match="'s' must be > 0"):
        W.parse_warp("scale:s=1@0,-1@1")
    # cross-parameter bounds are checked between keys too
    with pytest.raises(InputError, match=r"'amplitude'.*at t="):
        W.parse_warp("sinusoid:amplitude=0.1,wavelength=1@0,0.5@1")


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


def test_good_specs_parse():
    for name, spec in SAMPLES.items():
        w = W.parse_warp(spec)
        assert isinstance(w, W.WARPS[name]) and W.describe(w).startswith(name)
    w = W.parse_warp(" Rigid : axis = 0/0/2 , angle = 30 ")
    assert w.params["axis"] == (0.0, 0.0, 1.0) and w.params["angle"] == 30.0
    assert W.parse_warp("stretch:axis=-y").params["axis"] == (0.0, -1.0, 0.0)
    assert W.parse_warp("rigid") == W.build_warp("rigid", {})
    stack = W.parse_warps(["bend:angle=30", "twist:rate=10"])
    assert isinstance(stack, W.Compose) and [x.name for x in stack.warps] == ["bend", "twist"]
    assert W.parse_warps(["bend:angle=30"]) == W.parse_warp("bend:angle=30")


@pytest.mark.parametrize("spec, words", [
    ("foo:x=1", ["unknown warp 'foo'"]),
    ("rigid:angel=30", ["'rigid'", "'angel'"]),
    ("rigid:angle=3x", ["'rigid'", "'angle'", "'3x'"]),
    ("rigid:axis=1/2", ["'rigid'", "'axis'"]),
    ("rigid:axis=0/0/0", ["'axis'", "non-zero"]),
    ("rigid:angle=nan", ["'angle'", "finite"]),
    ("rigid:angle", ["'rigid'", "key=value"]),
    ("rigid:angle=1,angle=2", ["'angle'", "twice"]),
    ("rigid:angle=1@", ["'angle'", "value@time"]),
    ("scale:s=-1", ["'scale'", "'s'", "> 0"]),
    ("stretch:factor=0", ["'stretch'", "'factor'"]),
    ("bend:angle=200", ["'bend'", "'angle'", "<= 180"]),
    ("bend:z0=0.5,z1=0.2", ["'bend'", "'z1'"]),
    ("taper:k=2", ["'taper'", "'k'"]),
    ("shear:along=z", ["'shear'", "'by'"]),
    ("shear:along=w", ["'shear'", "'along'"]),
    ("twist:rate=10,angle=20", ["'twist'", "'angle'"]),
    ("sinusoid:amplitude=0.2", ["'sinusoid'", "'amplitude'", "< 1"]),
    ("ffd:res=9", ["'ffd'", "'res'"]),
    ("ffd:res=2.5", ["'ffd'", "'res'", "integer"]),
    ("ffd:displacements=1", ["'ffd'", "'displacements'", "file"]),
    ("ffd:res=6,amplitude=1", ["'ffd'", "'amplitude'", "folds"]),
    ("rbf:dx=0.5,radius=0.4", ["'rbf'", "folds"]),
    ("rbf:radius=0", ["'rbf'", "'radius'"]),
    ("skin:rig=cat", ["'skin'", "'rig'"]),
    ("skin:rig=doll,angle=170", ["'skin'", "'angle'", "<= 150"]),
    ("skin:arm=left", ["'skin'", "'arm'", "rig=doll"]),
    ("skin", ["'skin'", "'rig'"]),
])
def test_bad_specs_name_warp_and_key(spec, words):
    with pytest.raises(InputError) as e:
        W.parse_warp(spec)
    msg = str(e.value)
    assert "\n" not in msg
    for word in words:
        assert word in msg, msg


def test_sinusoid_bound_is_strict():
    W.parse_warp("sinusoid:amplitude=0.19,wavelength=1.2")
    with pytest.raises(InputError, match="amplitude"):
        W.build_warp("sinusoid", {"amplitude": 1.2 / (2 * math.pi), "wavelength": 1.2})


def test_files_load_to_the_cli_warp(tmp_path):
    toml = tmp_path / "w.toml"
    toml.write_text(
        '[[warp]]\nname = "bend"\nangle = 45\ndirection = 30\n\n'
        '[[warp]]\nname = "rigid"\naxis = [1, 0, 0]\nangle = [[0, 0], [1, 90]]\ntranslate = [0, 0, 0.1]\n')
    js = tmp_path / "w.json"
    js.write_text(json.dumps({"warp": [{"name": "bend", "angle": 45, "direction": 30},
                                       {"name": "rigid", "axis": "x", "angle": "0@0,90@1",
                                        "translate": [0, 0, 0.1]}]}))
    cli = W.parse_warps(["bend:angle=45,direction=30", "rigid:axis=1/0/0,angle=0@0,90@1,translate=0/0/0.1"])
    a, b = W.load_warps(toml), W.load_warps(js)
    assert a == cli and b == cli
    x = ball(20, 15)
    np.testing.assert_array_equal(a(x, 0.4), cli(x, 0.4))
    # round trip through the file form
    rt = tmp_path / "rt.json"
    rt.write_text(json.dumps(cli.to_spec()))
    assert W.load_warps(rt) == cli
    for name, spec in SAMPLES.items():
        w = W.parse_warp(spec)
        assert W.build_warp(name, {k: v for k, v in json.loads(json.dumps(w.to_spec())).items() if k != "name"}) == w


def test_file_errors_name_the_file_warp_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[warp]]\nname = "bend"\nangle = 45\n\n[[warp]]\nname = "twist"\nrat = 3\n')
    with pytest.raises(InputError, match=r"bad\.toml: warp #2: warp 'twist': unknown key 'rat'"):
        W.load_warps(bad)
    order = tmp_path / "order.json"
    order.write_text(json.dumps({"warp": [{"name": "rigid", "angle": [[1, 0], [0, 90]]}]}))
    with pytest.raises(InputError, match=r"order\.json.*'angle'.*keyframes out of order"):
        W.load_warps(order)
    for text, word in (("{not json", "not valid"), ('{"warps": []}', "'warp'"), ('{"warp": [{"angle": 1}]}', "name")):
        f = tmp_path / "x.json"
        f.write_text(text)
        with pytest.raises(InputError, match=word):
            W.load_warps(f)
    with pytest.raises(InputError, match="no such warp file"):
        W.load_warps(tmp_path / "missing.toml")


# --------------------------------------------------------------------------------------------
# Surfels and degeneracy
# --------------------------------------------------------------------------------------------


def test_deform_surfels_carries_axes_by_the_jacobian():
    rng = np.random.default_rng(16)
    p0 = ball(100, 16)
    u0 = rng.normal(size=(100, 3)) * 0.01
    v0 = rng.normal(size=(100, 3)) * 0.01
    w = W.parse_warp("rigid:axis=1/2/3,angle=50,translate=0.1/0/0")
    d = W.deform_surfels(w, p0, u0, v0)
    R = W.rotation_matrix([1, 2, 3], 50)
    assert d.p.dtype == np.float32 and d.u.dtype == np.float32 and d.J.dtype == np.float64
    np.testing.assert_allclose(d.p, p0 @ R.T + [0.1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(d.u, u0 @ R.T, atol=1e-7)
    np.testing.assert_allclose(d.v, v0 @ R.T, atol=1e-7)
    np.testing.assert_allclose(d.det, 1.0, atol=1e-12)
    # a warp without a closed form: central differences give the same axes
    b = W.parse_warp("bend:angle=60")
    f = W.FunctionWarp(lambda x, t: b(x, t))
    da, dn = W.deform_surfels(b, p0, u0, v0), W.deform_surfels(f, p0, u0, v0)
    np.testing.assert_allclose(dn.u, da.u, atol=1e-8)
    np.testing.assert_allclose(dn.det, da.det, atol=1e-7)


def test_carry_axes_kernel_matches_its_twin():
    from srf._kernels import warps as kw

    rng = np.random.default_rng(17)
    n = 500
    J = rng.normal(size=(n, 3, 3))
    J[:5] = np.eye(3)
    J[5] = 0.0  # singular
    J[6, 1] = J[6, 0]  # rank 2
    J[7, 2, 2] = np.nan  # non-finite stays non-finite
    u0, v0 = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    u, v, det = kw.carry_axes(J, u0, v0)
    ur, vr, dr = kw.carry_axes_ref(J, u0, v0)
    assert u.dtype == np.float32 and v.dtype == np.float32 and det.dtype == np.float64
    np.testing.assert_allclose(u, ur, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(v, vr, rtol=1e-6, atol=1e-6)
    ok = np.isfinite(dr)
    np.testing.assert_allclose(det[ok], dr[ok], rtol=1e-10, atol=1e-12)
    assert not np.isfinite(det[7]) and not np.isfinite(u[7]).all()
    assert det[5] == 0.0 and abs(det[6]) < 1e-12
    np.testing.assert_allclose(det[:5], 1.0)


def test_sinusoid_kernel_matches_its_twin():
    from srf._kernels import warps as kw

    rng = np.random.default_rng(18)
    x = rng.normal(size=(700, 3))
    d = np.array([1.0, 0.0, 0.0])
    a = np.array([0.0, 0.6, 0.8])
    args = (x, d, a, 2 * np.pi / 1.3, 0.7, 0.09)
    for jac in (False, True):
        (y, J), (yr, Jr) = kw.sinusoid(*args, jac), kw.sinusoid_ref(*args, jac)
        np.testing.assert_allclose(y, yr, rtol=0, atol=1e-13)
        if jac:
            np.testing.assert_allclose(J, Jr, rtol=0, atol=1e-13)
        else:
            assert J is None and Jr is None
    # the warp itself: the closed form against central differences of its map
    w = W.Sinusoid(amplitude=0.09, wavelength=1.3, speed=0.5, along=(0.0, 0.6, 0.8))
    y, J = w.map_and_jacobian(x, 0.3)
    np.testing.assert_allclose(J, W.central_jacobian(w, x, 0.3), atol=1e-7)
    assert kw.sinusoid(x[:0], d, a, 1.0, 0.0, 0.1, True)[1].shape == (0, 3, 3)


def test_twist_kernel_matches_its_twin():
    from srf._kernels import warps as kw

    rng = np.random.default_rng(20)
    x = rng.normal(size=(500, 3))
    a = np.array([0.3, -0.2, 0.9])
    a /= np.linalg.norm(a)
    c = np.array([0.1, 0.0, -0.2])
    for jac in (False, True):
        (y, J), (yr, Jr) = kw.twist(x, a, c, 0.8, jac), kw.twist_ref(x, a, c, 0.8, jac)
        np.testing.assert_allclose(y, yr, rtol=0, atol=1e-13)
        if jac:
            np.testing.assert_allclose(J, Jr, rtol=0, atol=1e-13)
        else:
            assert J is None and Jr is None
    w = W.Twist(angle=70.0, axis=tuple(a), center=tuple(c))
    y, J = w.map_and_jacobian(x, 0.0)
    np.testing.assert_allclose(J, W.central_jacobian(w, x, 0.0), atol=1e-7)
    np.testing.assert_allclose(np.linalg.det(J), 1.0, atol=1e-12)  # a twist keeps volume


def test_skin_kernel_matches_its_twin():
    from srf._kernels import warps as kw

    rng = np.random.default_rng(21)
    n, B = 400, 3
    x = rng.normal(size=(n, 3))
    w = rng.uniform(0, 0.3, (n, B))
    gw = rng.normal(size=(n, B, 3))
    w_root = 1.0 - w.sum(1)
    M = np.stack([W.rotation_matrix(v / np.linalg.norm(v), a) for v, a in
                  zip(rng.normal(size=(B, 3)), (20.0, -35.0, 60.0))])
    c = rng.normal(size=(B, 3))
    for jac in (False, True):
        (y, J), (yr, Jr) = kw.skin(x, w, gw, w_root, M, c, jac), kw.skin_ref(x, w, gw, w_root, M, c, jac)
        np.testing.assert_allclose(y, yr, rtol=0, atol=1e-13)
        if jac:
            np.testing.assert_allclose(J, Jr, rtol=0, atol=1e-13)
        else:
            assert J is None and Jr is None
    y, J = kw.skin(x[:0], w[:0], gw[:0], w_root[:0], M, c, True)
    assert y.shape == (0, 3) and J.shape == (0, 3, 3)


def test_matmul33_kernel_matches_its_twin_and_composes_the_chain_rule():
    from srf._kernels import warps as kw

    rng = np.random.default_rng(19)
    A, B = rng.normal(size=(600, 3, 3)), rng.normal(size=(600, 3, 3))
    np.testing.assert_allclose(kw.matmul33(A, B), kw.matmul33_ref(A, B), rtol=1e-14, atol=1e-14)
    assert kw.matmul33(A[:0], B[:0]).shape == (0, 3, 3)
    # a stack's Jacobian is the product of its warps' at the carried points
    x = rng.normal(size=(300, 3)) * 0.4
    a, b, c = W.Twist(angle=40.0), W.Sinusoid(amplitude=0.05, wavelength=1.1), W.Bend(angle=30.0)
    y, J = W.Compose([a, b, c]).map_and_jacobian(x, 0.2)
    ya, Ja = a.map_and_jacobian(x, 0.2)
    yb, Jb = b.map_and_jacobian(ya, 0.2)
    yc, Jc = c.map_and_jacobian(yb, 0.2)
    np.testing.assert_array_equal(y, yc)
    np.testing.assert_allclose(J, Jc @ (Jb @ Ja), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(J, W.central_jacobian(W.Compose([a, b, c]), x, 0.2), atol=1e-6)
    _, J1 = W.Compose([a]).map_and_jacobian(x, 0.2)
    np.testing.assert_array_equal(J1, Ja)
    assert W.Compose([]).map_and_jacobian(x)[1].shape == (300, 3, 3)


def _fold_warp():
    """x -> x^3 - 0.25 x: det = 3 x^2 - 0.25 <= 0 for |x| <= 0.2887 (a fold)."""
    return W.FunctionWarp(
        lambda x, t: np.stack([x[:, 0] ** 3 - 0.25 * x[:, 0], x[:, 1], x[:, 2]], 1),
        jac=lambda x, t: np.stack([np.diag([3 * a * a - 0.25, 1.0, 1.0]) for a in x[:, 0]]), name="fold")


def test_degenerate_jacobians_are_reported():
    n = 1000
    p0 = np.stack([np.linspace(-1, 1, n), np.zeros(n), np.zeros(n)], 1)
    u0 = np.tile([0.01, 0, 0], (n, 1))
    v0 = np.tile([0, 0.01, 0], (n, 1))
    d = W.deform_surfels(_fold_warp(), p0, u0, v0)
    bad = 3 * p0[:, 0] ** 2 - 0.25 <= 1e-6
    count = int(bad.sum())
    assert 250 < count < 330
    with pytest.raises(InputError) as e:
        W.check_degenerate(d, "fold")
    assert str(e.value) == (f"warp 'fold': Jacobian singular or orientation-flipping at "
                            f"{100 * count / n:.2f}% of surfels ({count}); use --allow-degenerate to render anyway")
    msgs = []
    ok = W.check_degenerate(d, "fold", allow=True, warn=msgs.append)
    np.testing.assert_array_equal(ok, ~bad)
    assert len(msgs) == 1 and f"({count})" in msgs[0]
    with pytest.warns(RuntimeWarning, match="orientation-flipping"):
        W.check_degenerate(d, "fold", allow=True)
    # a mirror flips everything
    m = W.deform_surfels(W.FunctionWarp(lambda x, t: x * [-1, 1, 1]), p0, u0, v0)
    with pytest.raises(InputError, match=r"100\.00% of surfels \(1000\)"):
        W.check_degenerate(m, "mirror")
    # a good warp passes
    assert W.check_degenerate(W.deform_surfels(W.Identity(), p0, u0, v0), "identity").all()


def test_non_finite_points_are_reported():
    n = 200
    p0 = ball(n, 17)
    f = W.FunctionWarp(lambda x, t: np.where(x[:, :1] > 0.5, np.nan, x), jac=lambda x, t: np.broadcast_to(np.eye(3), (len(x), 3, 3)).copy())
    d = W.deform_surfels(f, p0, p0 * 0 + [0.01, 0, 0], p0 * 0 + [0, 0.01, 0])
    k = int((p0[:, 0] > 0.5).sum())
    with pytest.raises(InputError, match=rf"non-finite deformed points at {100 * k / n:.2f}% of surfels \({k}\)"):
        W.check_degenerate(d, "nan")
    msgs = []
    ok = W.check_degenerate(d, "nan", allow=True, warn=msgs.append)
    assert ok.sum() == n - k and "non-finite" in msgs[0]


def test_scene_deformed_accepts_warps(doll):
    s = doll.deformed(W.parse_warp("bend:angle=60"), 0.0)
    s.validate()
    assert not np.allclose(s.vertices, doll.vertices)


# --------------------------------------------------------------------------------------------
# The doll
# --------------------------------------------------------------------------------------------


def test_doll_torso_profile_matches_the_scene(doll):
    # the rig's body profile and arms (srf.capture.doll) are those of the mesh
    z = doll_rig.BODY_Z + doll_rig.LIFT[2]
    body = doll.vertices[doll.part_vertex_mask("body")]
    inner = (body[:, 2] > z[0] + 1e-9) & (body[:, 2] < z[-1] - 1e-9)
    r, _ = doll_rig._torso_profile()
    np.testing.assert_allclose(np.hypot(body[inner, 0], body[inner, 1]), r(body[inner, 2]), atol=1e-12)
    shoulder, hand = (x + doll_rig.LIFT for x in doll_rig.arm("left"))
    arm = doll.vertices[doll.part_vertex_mask("arm_left")]
    assert np.abs(np.linalg.norm(arm - shoulder, axis=1).min() - 0.052) < 1e-9
    assert np.abs(np.linalg.norm(arm - hand, axis=1).min() - 0.04) < 1e-9
    bone = doll_rig.arm_bones("left")[0]
    np.testing.assert_array_equal(bone["head"], shoulder)
    np.testing.assert_array_equal(bone["tail"], hand)


@pytest.mark.parametrize("arm", ["left", "right"])
def test_doll_arm_lift(doll, arm):
    V = doll.vertices
    sign = 1.0 if arm == "left" else -1.0
    w = W.parse_warp(f"skin:rig=doll,arm={arm},angle=80")
    y = w(V)
    part = doll.part_vertex_mask(f"arm_{arm}")
    hand = part & (V[:, 2] < 0.0)
    # up and outward
    assert (y[hand, 2] - V[hand, 2]).min() > 0.25
    assert (sign * (y[hand, 1] - V[hand, 1])).min() > 0.15
    # the rest of the doll does not move at all: the dress under the arm and the belt beside it
    np.testing.assert_array_equal(y[~part], V[~part])
    # the belt does not run through the hanging arm: the arm's surface clears the belt's cord
    belt = V[doll.part_vertex_mask("braid_gold") & (np.abs(V[:, 2] - doll_rig.LIFT[2]) < 0.1)]
    from scipy.spatial import cKDTree

    gap = cKDTree(belt).query(V[part])[0].min()
    assert gap > doll_rig.TORSO_BAND + 0.005, gap
    bone = doll_rig.arm_bones(arm)[0]
    a = np.array(bone["head"])
    # the arm moves rigidly beyond 0.15 of its shoulder: rotation about +-X at the pivot
    far = part & (np.linalg.norm(V - a, axis=1) > 0.15)
    assert far.sum() > 0.5 * part.sum()  # the hand half of the arm
    R = W.rotation_matrix([sign, 0, 0], 80)
    piv = np.array(bone["joint"])
    np.testing.assert_allclose(y[far], (V[far] - piv) @ R.T + piv, atol=1e-6, rtol=0)


def test_doll_arm_lift_keeps_orientation(doll):
    V = doll.vertices
    for spec in ("skin:rig=doll,arm=left,angle=90", "skin:rig=doll,arm=both,angle=90"):
        d = np.linalg.det(W.parse_warp(spec).jacobian(V))
        assert d.min() > 0.2, spec
    # and between the vertices, on a dense sample of the arm and the dress, up to 120 degrees
    pts = np.concatenate([trimesh.sample.sample_surface(doll.part_mesh(p), 40000, seed=3)[0]
                          for p in ("arm_left", "body", "braid_gold")])
    d = np.linalg.det(W.parse_warp("skin:rig=doll,arm=left,angle=120").jacobian(pts))
    assert d.min() > 0.0
    # impostor surfels stray up to ~0.02 from the mesh: a shell around the arm and the dress
    arm_body = doll.part_vertex_mask("arm_left") | doll.part_vertex_mask("body")
    shell = np.concatenate([V[arm_body] + dl * doll.vertex_normals[arm_body] for dl in (-0.02, -0.01, 0.01, 0.02)])
    d = np.linalg.det(W.parse_warp("skin:rig=doll,arm=left,angle=90").jacobian(shell))
    assert d.min() > 0.0
    # keyframed lift: rest at t = 0, 90 degrees at t = 1
    k = W.parse_warp("skin:rig=doll,angle=0@0,90@1")
    np.testing.assert_allclose(k(V, 0.0), V, atol=1e-15, rtol=0)
    np.testing.assert_allclose(k(V, 1.0), W.parse_warp("skin:rig=doll,angle=90")(V), atol=1e-15)


@pytest.mark.parametrize("spec", [
    "bend", "bend:angle=60", "bend:angle=120", "twist", "twist:rate=60", "twist:angle=90", "taper",
    "taper:k=0.5", "stretch", "stretch:factor=2", "stretch:factor=4", "stretch:factor=2,axis=0/1/0",
    "sinusoid", "ffd", "rbf:z=0.58,dx=0.1",
])
def test_demo_warps_keep_the_doll_oriented(doll, spec):
    V = doll.vertices
    d = np.linalg.det(W.parse_warp(spec).jacobian(V))
    assert d.min() > 0.05, (spec, d.min())
    if spec == "twist:rate=60":  # 90 degrees over the doll's height
        assert (V[:, 2].max() - V[:, 2].min()) * 60 == pytest.approx(90, abs=1e-6)
