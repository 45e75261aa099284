"""Point and directional lights: falloff, attenuation, normalization, the --light syntax, and
malformed inputs."""

from __future__ import annotations

import numpy as np
import pytest

from srf.render.lights import DirectionalLight, PointLight, parse_light
from tests.helpers import one_line_error

# --------------------------------------------------------------------------------------------
# point and directional lights
# --------------------------------------------------------------------------------------------


def test_point_light_inverse_square_falloff_and_direction():
    q = np.array([0.5, -1.0, 2.0])
    light = PointLight(q, rgb=(2.0, 3.0, 4.0))
    rng = np.random.default_rng(1)
    p = rng.normal(size=(50, 3))
    l, e = light.directions_at(p)
    assert l.dtype == np.float32 and e.shape == (50, 3)
    d = np.linalg.norm(q - p, axis=1)
    np.testing.assert_allclose(np.linalg.norm(l, axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(l, (q - p) / d[:, None], atol=1e-6)
    np.testing.assert_allclose(e, np.outer(1.0 / d**2, [2.0, 3.0, 4.0]), rtol=1e-6)
    # doubling the distance along a ray quarters the intensity
    far = q + 2.0 * (p - q)
    _, e2 = light.directions_at(far)
    np.testing.assert_allclose(e2, e / 4.0, rtol=1e-5)


def test_point_light_attenuation_coefficients():
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [3.0, 0.0, 0.0]])
    q = np.array([0.0, 0.0, 3.0])
    d = np.linalg.norm(q - p, axis=1)
    for att in [(1.0, 0.0, 0.0), (0.5, 0.2, 0.1), (0.0, 1.0, 0.0)]:
        _, e = PointLight(q, 1.0, att).directions_at(p)
        np.testing.assert_allclose(e[:, 0], 1.0 / (att[0] + att[1] * d + att[2] * d * d), rtol=1e-6)
    # a point at the light itself: no direction, no light
    l, e = PointLight(q).directions_at(q[None])
    assert np.all(l == 0) and np.all(e == 0)


def test_directional_light_is_constant_and_normalized():
    light = DirectionalLight((0.0, 3.0, 4.0), rgb=(1.0, 2.0, 3.0))
    np.testing.assert_allclose(light.direction, [0.0, 0.6, 0.8])
    l, e = light.directions_at(np.zeros((7, 3)))
    assert l.shape == e.shape == (7, 3)
    np.testing.assert_allclose(l, np.tile([0.0, 0.6, 0.8], (7, 1)), rtol=1e-6)
    np.testing.assert_allclose(e, np.tile([1.0, 2.0, 3.0], (7, 1)))
    assert not light.direction.flags.writeable


@pytest.mark.parametrize(
    "ctor",
    [
        lambda: PointLight((0, 0)),
        lambda: PointLight((0, 0, np.nan)),
        lambda: PointLight((0, 0, 1), rgb=(-1, 0, 0)),
        lambda: PointLight((0, 0, 1), attenuation=(0, 0, 0)),
        lambda: DirectionalLight((0, 0, 0)),
    ],
)
def test_bad_lights_raise(ctor):
    one_line_error(ctor)


# --------------------------------------------------------------------------------------------
# light specs
# --------------------------------------------------------------------------------------------


def test_parse_light_specs():
    p = parse_light("point:pos=1,0.5,2:rgb=10,8,6:atten=0,0,1")
    assert isinstance(p, PointLight)
    np.testing.assert_allclose(p.position, [1, 0.5, 2])
    np.testing.assert_allclose(p.rgb, [10, 8, 6])
    np.testing.assert_allclose(p.attenuation, [0, 0, 1])
    q = parse_light(" point:pos=0,0,3:atten=1,0,0 ")
    np.testing.assert_allclose(q.rgb, [1, 1, 1])
    np.testing.assert_allclose(q.attenuation, [1, 0, 0])
    d = parse_light("dir:dir=0,0,2:rgb=5")
    assert isinstance(d, DirectionalLight)
    np.testing.assert_allclose(d.direction, [0, 0, 1])
    np.testing.assert_allclose(d.rgb, [5, 5, 5])
    assert isinstance(parse_light("directional:dir=1,0,0"), DirectionalLight)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("", "unknown light kind"),
        ("spot:pos=0,0,1", "unknown light kind"),
        ("point", "missing pos"),
        ("point:rgb=1,1,1", "missing pos"),
        ("point:pos=1,2", "3 numbers"),
        ("point:pos=1,2,x", "comma-separated numbers"),
        ("point:pos=1,2,3:rgb", "not key=value"),
        ("point:pos=1,2,3:color=1,1,1", "unknown key 'color'"),
        ("point:pos=1,2,3:pos=1,2,3", "given twice"),
        ("point:pos=1,2,nan", "finite"),
        ("point:pos=1,2,3:rgb=-1,0,0", "non-negative"),
        ("point:pos=1,2,3:atten=0,0,0", "attenuation"),
        ("dir:dir=0,0,0", "nonzero"),
        ("dir:pos=0,0,1", "unknown key 'pos'"),
        ("dir:dir=0,0,1:rgb=1,1", "3 numbers"),
        ("point:pos=1,2,3::rgb=1,1,1", "not key=value"),
        ("point:pos=1,,3", "comma-separated numbers"),
    ],
)
def test_parse_light_rejects_malformed(spec, match):
    msg = one_line_error(parse_light, spec, match=match)
    assert "light spec" in msg




def test_lights_inside_the_object(tiny_store):
    """A point light inside the doll (its dress, its head) is found; lights outside it, beside
    it and directional lights are not; only the kept surfels count."""
    from srf.render.lights import DirectionalLight, PointLight, lights_inside
    from srf.store import SrfStore

    sf = SrfStore.open(tiny_store).surfels()
    p, u, v = sf.p0, sf.u0, sf.v0
    lights = [PointLight([0.0, 0.0, -0.2], [1, 1, 1]),    # in the dress
              PointLight([0.0, 0.0, 0.58], [1, 1, 1]),    # in the head
              PointLight([0.0, 0.0, 2.5], [1, 1, 1]),     # above
              PointLight([0.0, 0.45, -0.2], [1, 1, 1]),   # beside the dress, inside the bounding box
              DirectionalLight([0.0, 0.0, 1.0], [1, 1, 1])]
    assert lights_inside(lights, p, u, v) == [0, 1]
    assert lights_inside(lights, p, u, v, np.ones(len(p), bool)) == [0, 1]
    assert lights_inside(lights, p, u, v, np.zeros(len(p), bool)) == []
    assert lights_inside([], p, u, v) == [] and lights_inside(lights, p[:0], u[:0], v[:0]) == []


def test_animate_warns_of_a_light_inside_the_object(tiny_store, tmp_path):
    from typer.testing import CliRunner

    from srf.cli import app

    scene = tmp_path / "s.toml"
    scene.write_text(f'''store = "{tiny_store}"
[output]
size = [32, 32]
fps = 4
frames = [0, 5]
formats = ["png"]
exposure = 0.0

[camera]
azimuth = 30
elevation = 10
distance = 3.4

[[light]]                        # straight through the doll at t = 0.5 s (frame 2)
position = [[0.0, [-2.0, 0.0, 0.0]], [1.0, [2.0, 0.0, 0.0]]]
rgb = [4.0, 4.0, 4.0]
''')
    res = CliRunner().invoke(app, ["animate", str(scene), "-o", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert "point light is inside the object in 1 frame(s) (frames 2)" in res.output.replace("\n", " ")


def test_nearest_facing_away_twin():
    """The kernel behind lights_inside against its NumPy twin: random surfels and points (some
    outside their box), with and without a keep mask, and with none kept."""
    from srf._kernels.frame import nearest_facing_away, nearest_facing_away_ref

    rng = np.random.default_rng(7)
    N, m = 4000, 64
    p = rng.normal(size=(N, 3)).astype(np.float32)
    u = rng.normal(size=(N, 3)).astype(np.float32)
    v = rng.normal(size=(N, 3)).astype(np.float32)
    q = rng.normal(size=(m, 3)).astype(np.float32)
    q[:4] *= 100.0  # outside the surfels' box: no search, False
    got = []
    for kept in (np.zeros(0, bool), rng.random(N) < 0.3, np.zeros(N, bool)):
        a, b = nearest_facing_away(p, u, v, kept, q), nearest_facing_away_ref(p, u, v, kept, q)
        np.testing.assert_array_equal(a, b)
        got.append(int(a.sum()))
        assert not a[:4].any()
    assert 0 < got[0] < m and 0 < got[1] < m and got[2] == 0  # random normals: both answers occur
