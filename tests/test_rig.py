"""Rig: camera conventions, presets, JSON round trip and validation."""

import json

import numpy as np
import pytest

from srf.errors import RigError
from srf.rig import PRESETS, Camera, Rig, TurntableSpec, direction_from_angles, get_preset


def test_look_at_projects_target_to_image_center_and_follows_opencv_axes():
    cam = Camera.look_at([3.0, 0.0, 0.0], [0, 0, 0], fov_deg=40, width=64, height=48)
    xy, z = cam.project(np.zeros((1, 3)))
    assert np.allclose(xy, [[32.0, 24.0]]) and np.isclose(z[0], 3.0)
    # world +Z (up) must appear toward row 0 (camera y points down)
    xy_up, _ = cam.project(np.array([[0.0, 0.0, 0.5]]))
    assert xy_up[0, 1] < 24.0
    # looking along -X with Z up, world +Y is to the right (camera x = forward x up)
    xy_r, _ = cam.project(np.array([[0.0, 0.5, 0.0]]))
    assert xy_r[0, 0] > 32.0
    assert np.allclose(cam.center, [3, 0, 0])
    assert np.isclose(np.linalg.det(cam.R), 1.0)


def test_pixel_rays_pass_through_pixel_centers():
    cam = Camera.orbit(30, 20, 4.0, fov_deg=30, width=16, height=16)
    o, d = cam.pixel_rays(1)
    assert o.shape == (16, 16, 1, 3)
    # a point along the ray of pixel (row 3, col 5) projects to (5.5, 3.5)
    X = o[3, 5, 0] + 2.5 * d[3, 5, 0]
    xy, _ = cam.project(X[None])
    assert np.allclose(xy[0], [5.5, 3.5], atol=1e-9)
    o2, d2 = cam.pixel_rays(2)
    assert d2.shape == (16, 16, 4, 3)
    assert np.allclose(np.linalg.norm(d2, axis=-1), 1)


@pytest.mark.parametrize("name", list(PRESETS))
def test_presets_have_the_documented_sizes(name):
    p = PRESETS[name]
    tt = p.turntable
    V = len(tt.camera_elevations_deg) * tt.steps
    L = len(tt.light_elevations_deg) * tt.light_rotations
    expected = {"tiny": (24, 12, 64), "demo": (150, 30, 256), "doll": (432, 60, 512), "mug": (36, 18, 128)}[name]
    assert (V, L, tt.width) == expected
    if name != "doll":  # the doll rig is big; constructing it is covered by its shape formula
        rig = p.rig()
        assert (rig.n_views, rig.n_lights, rig.width, rig.height) == (V, L, tt.width, tt.height)
        assert rig.shared_lights
        # lights at and below the horizon exist
        assert rig.light_dir[0, :, 2].min() < 0
        # every camera sees the unit sphere entirely (its projection fits inside the image)
        for v in range(0, rig.n_views, 7):
            cam = rig.camera(v)
            C = cam.center
            assert np.linalg.norm(C) > 1.5
            ang = np.degrees(np.arcsin(1.0 / np.linalg.norm(C)))
            half_fov = np.degrees(np.arctan(0.5 * cam.width / cam.K[0, 0]))
            assert ang < half_fov


def test_json_round_trip(tmp_path):
    rig = get_preset("tiny").rig()
    f = tmp_path / "rig.json"
    rig.to_json(f)
    back = Rig.from_json(f)
    for n in ("K", "R", "t", "size", "light_dir", "light_rgb"):
        assert np.allclose(getattr(back, n), getattr(rig, n))
    assert back.meta == rig.meta


def test_json_turntable_form(tmp_path):
    f = tmp_path / "tt.json"
    f.write_text(json.dumps({"srf_rig": 1, "turntable": {"steps": 4, "width": 32, "height": 32}}))
    rig = Rig.from_json(f)
    assert rig.n_views == 4 * 3 and rig.width == 32


def _rig_dict():
    return get_preset("tiny").rig().to_dict()


def test_non_orthonormal_rotation_is_rejected():
    d = _rig_dict()
    d["cameras"][2]["R"][0][0] += 0.1
    with pytest.raises(RigError, match="camera 2: rotation R is not orthonormal"):
        Rig.from_dict(d)


def test_reflection_is_rejected():
    d = _rig_dict()
    d["cameras"][1]["R"] = (-np.array(d["cameras"][1]["R"])).tolist()
    with pytest.raises(RigError, match="determinant"):
        Rig.from_dict(d)


def test_negative_focal_length_is_rejected():
    d = _rig_dict()
    d["cameras"][0]["K"][0][0] = -50.0
    with pytest.raises(RigError, match="focal length must be positive"):
        Rig.from_dict(d)


def test_malformed_json_is_one_line_error(tmp_path):
    f = tmp_path / "bad.json"
    f.write_text("{not json")
    with pytest.raises(RigError) as ei:
        Rig.from_json(f)
    assert "\n" not in str(ei.value)
    with pytest.raises(RigError, match="cameras"):
        Rig.from_dict({"srf_rig": 1, "cameras": []})
    with pytest.raises(RigError, match="format"):
        Rig.from_dict({"cameras": []})


def test_unknown_preset():
    with pytest.raises(RigError, match="unknown preset 'huge'"):
        get_preset("huge")


def test_direction_from_angles():
    assert np.allclose(direction_from_angles(0, 0), [1, 0, 0])
    assert np.allclose(direction_from_angles(90, 0), [0, 1, 0])
    assert np.allclose(direction_from_angles(0, 90), [0, 0, 1], atol=1e-12)


def test_turntable_spec_checks():
    with pytest.raises(RigError):
        Rig.turntable(TurntableSpec(steps=0))
    with pytest.raises(RigError):
        Rig.turntable(TurntableSpec(distance=0.5))
