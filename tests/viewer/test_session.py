"""The viewer's session: edits are scene-file edits, keys follow the scene files' rules, refusals
leave the session as it was, and the exported TOML renders the viewer's frame exactly."""

import math

import numpy as np
import pytest

from srf.animate import load_scene, render_at
from srf.errors import InputError
from srf.render import Renderer
from srf.store import SrfStore
from srf.viewer.session import Session, add_key, doc_from_scene_file, fit_size, is_keys, set_key, value_at


def test_key_helpers():
    assert is_keys([[0.0, 1.0], [1.0, 2.0]]) and is_keys([[0.0, [1, 2, 3]]])
    assert not is_keys([1.0, 2.0, 3.0]) and not is_keys(3.0) and not is_keys([])
    assert value_at([[0.0, 0.0], [2.0, 10.0]], 0.5) == pytest.approx(2.5)
    assert value_at([[0.0, [0, 0, 0]], [1.0, [2, 4, 6]]], 0.5) == pytest.approx([1, 2, 3])
    assert value_at(7.0, 3.0) == 7.0
    # auto-key: replace the key at t, insert elsewhere (in time order); a constant is replaced
    assert set_key([[0.0, 1.0], [2.0, 3.0]], 2.0, 5.0) == [[0.0, 1.0], [2.0, 5.0]]
    assert set_key([[0.0, 1.0], [2.0, 3.0]], 1.0, 9.0) == [[0.0, 1.0], [1.0, 9.0], [2.0, 3.0]]
    assert set_key(4.0, 1.0, 9.0) == 9.0
    assert add_key(4.0, 1.5) == [[1.5, 4.0]]
    assert add_key([[0.0, 0.0], [2.0, 10.0]], 1.0) == [[0.0, 0.0], [1.0, 5.0], [2.0, 10.0]]


def test_fit_size():
    assert fit_size(512, 1.0) == (512, 512)
    assert fit_size(512, 1100 / 700) == (512, 326)
    W, H = fit_size(512, 0.5)
    assert (W, H) == (256, 512) and W % 2 == 0 == H % 2


@pytest.fixture(scope="module")
def renderer(tiny_store):
    return Renderer(SrfStore.open(str(tiny_store)))


def test_default_scene_is_the_orbit_as_a_look_at(tiny_store):
    s = Session(str(tiny_store), resolution=64)
    assert s.doc["camera"]["type"] == "look_at"
    from srf.rig import Camera

    c = s.anim.camera(0.0)
    ref = Camera.orbit(35.0, 18.0, 3.2, 32.0, 64, 64)
    assert np.allclose(c.R, ref.R) and np.allclose(c.t, ref.t) and np.allclose(c.K, ref.K)


def test_refused_edits_leave_the_session(tiny_store):
    s = Session(str(tiny_store), resolution=64)
    v0, doc0 = s.version, repr(s.doc)
    for bad in (lambda: s.set_value(("light", 0, "rgb"), [-1.0, 0.0, 0.0]),
                lambda: s.set_value(("render", "lookup"), "magic"),
                lambda: s.set_value(("render", "k_cameras"), 99),
                lambda: s.set_value(("output", "exposure"), 1e9),
                lambda: s.set_environment("/etc/passwd"),  # the page never names a file
                lambda: s.add_warp("nope"),
                lambda: s.remove_light(5),
                lambda: s.set_time(-1.0)):
        with pytest.raises(InputError):
            bad()
    assert s.version == v0 and repr(s.doc) == doc0
    s.add_warp("twist")
    with pytest.raises(InputError, match="twist"):
        s.set_value(("warp", 0, "axis"), [0.0, 0.0, 0.0])
    s.set_value(("warp", 0, "angle"), 30.0)
    assert s.doc["warp"] == [{"name": "twist", "angle": 30.0}]


def test_keys_and_export_render_the_viewer_frame(tiny_store, renderer, tmp_path):
    """Stage a two-key clip, export it, load it as srf animate does: the frames at the keys and
    between them are the viewer's (the same Animation, bit for bit)."""
    s = Session(str(tiny_store), resolution=64)
    s.set_environment("studio")
    s.add_warp("bend")
    s.add_key()  # t = 0: everything keyed
    s.set_time(2.0)
    e, tg, u, f = s.camera_pose()
    s.set_camera([e[0], -e[1], e[2] + 0.5], tg, u, f)  # auto-keyed at t = 2
    s.set_value(("warp", 0, "angle"), 40.0)
    s.set_value(("light", 0, "intensity"), 0.3)
    s.set_value(("environment", "rotate"), 90.0)
    assert s.key_times() == [0.0, 2.0]
    assert s.doc["warp"][0]["angle"] == [[0.0, 0.0], [2.0, 40.0]]
    s.set_value(("render", "viz"), None)
    path = tmp_path / "staged.toml"
    path.write_text(s.to_toml())
    anim = load_scene(path)
    assert anim.digest == s.anim.digest
    for t in (0.0, 1.0, 2.0):
        s.set_time(t)
        a = render_at(renderer, s.anim, t)
        b = render_at(renderer, anim, t)
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.alpha, b.alpha)
    # the clip moves: the frames at 0 and 2 differ
    f0, f2 = render_at(renderer, anim, 0.0), render_at(renderer, anim, 2.0)
    assert np.abs(f0.rgb - f2.rgb).max() > 0.01
    # clearing keys leaves constants at t
    s.set_time(1.0)
    s.clear_keys()
    assert s.key_times() == [] and s.doc["warp"][0]["angle"] == pytest.approx(20.0)


def test_keyframed_orbit_from_a_file(tiny_store, tmp_path):
    """A scene file's keyframed orbit stays as it is until the view moves; then its poses at its
    key times become look-at keys (and the new pose a key at t)."""
    p = tmp_path / "orbit.toml"
    p.write_text(f'store = "{tiny_store}"\n[output]\nsize = [64, 64]\nduration = 2.0\n'
                 '[camera]\nazimuth = [[0.0, 0.0], [2.0, 90.0]]\n[[light]]\nposition = [2.0, 0.0, 1.0]\n')
    doc, base = doc_from_scene_file(p)
    s = Session(str(tiny_store), doc, base_dir=base, resolution=64)
    assert s.doc["camera"]["azimuth"] == [[0.0, 0.0], [2.0, 90.0]]  # untouched
    s.set_time(2.0)
    e, tg, u, f = s.camera_pose()
    assert np.allclose(e, [0.0, 3.2 * math.cos(math.radians(15)), 3.2 * math.sin(math.radians(15))], atol=1e-9)
    # the echo of the pose the viewer pushed changes nothing
    assert not s.set_camera(e, tg, u, f)
    s.set_time(1.0)
    e1, tg1, u1, f1 = s.camera_pose()
    assert s.set_camera([e1[0] * 1.1, e1[1] * 1.1, e1[2]], tg1, u1, f1)
    cam = s.doc["camera"]
    assert cam["type"] == "look_at" and [k for k, _ in cam["eye"]] == [0.0, 1.0, 2.0]
    s.set_time(2.0)
    assert np.allclose(s.camera_pose()[0], e, atol=1e-9)  # the file's pose at its key


def test_environment_choices(tiny_store, tmp_path):
    s = Session(str(tiny_store), env_files={"mine.exr": "/abs/mine.exr"}, resolution=64)
    assert list(s.env_choices) == ["studio", "sunset", "mine.exr"]
    s.set_environment("sunset")
    assert s.doc["environment"]["map"] == "sunset" and s.environment_name() == "sunset"
    s.set_environment("none")
    assert "environment" not in s.doc


def test_fov_and_letterbox_math():
    from srf.viewer.app import _hfov_deg, _letterbox, _vfov_rad

    for canvas in (0.6, 1.0, 1.57):
        for frame in (None, 1.0, 2.0):
            v = _vfov_rad(40.0, canvas, frame)
            assert _hfov_deg(v, canvas, frame) == pytest.approx(40.0)
    # a square frame in a wide canvas spans its height: the page's vertical fov is the frame's
    assert _vfov_rad(40.0, 1.6, 1.0) == pytest.approx(math.radians(40.0))
    img = np.full((10, 10, 3), 200, np.uint8)
    wide = _letterbox(img, 2.0)
    assert wide.shape == (10, 20, 3) and wide[:, 5:15].min() == 200 and wide[:, :5].max() == 0
    tall = _letterbox(img, 0.5)
    assert tall.shape == (20, 10, 3) and tall[5:15].min() == 200


def test_a_scene_file_keeps_its_frame_size(tiny_store, tmp_path):
    p = tmp_path / "sq.toml"
    p.write_text(f'store = "{tiny_store}"\n[output]\nsize = [64, 64]\n[[light]]\nposition = [2.0, 0.0, 1.0]\n')
    doc, base = doc_from_scene_file(p)
    s = Session(str(tiny_store), doc, base_dir=base, resolution=64)
    e, tg, u, f = s.camera_pose()
    assert not s.set_camera(e, tg, u, f, aspect=1.6)  # the page's canvas: the frame stays 64x64
    assert s.anim.size == (64, 64)
    d = Session(str(tiny_store), resolution=64)  # the default scene follows the canvas
    e, tg, u, f = d.camera_pose()
    assert d.set_camera(e, tg, u, f, aspect=2.0) and d.anim.size == (64, 32)
    assert d.doc["camera"]["type"] == "look_at"
