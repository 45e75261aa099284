"""`srf animate --truth`: every frame scored against the light stage's render of the deformed
mesh; the report, plot and side-by-side video; reuse of truth frames on a rerun; bad input."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from srf.cli import app

runner = CliRunner()


TWIST = '''name = "twist"
angle = [[0.0, 60.0], [1.0, 60.0]]'''
STRETCH = '''name = "stretch"
axis = "z"
factor = 1.3'''


def scene_text(store, frames=(0, 3), warp=TWIST, env=True):
    env_block = '''
[environment]
map = "studio"
rotate = [[0.0, 0.0], [0.4, 90.0]]
scale = 0.1
''' if env else ""
    return f'''store = "{store}"
[output]
size = [48, 48]
fps = 8
frames = [{frames[0]}, {frames[1]}]
formats = ["png"]
exposure = 0.0
tone = "filmic"

[camera]
azimuth = [[0.0, 20.0], [1.0, 80.0]]
elevation = 15
distance = 3.4

[[light]]
position = [[0.0, [2.0, -1.2, 1.6]], [1.0, [1.2, 1.8, 1.6]]]
rgb = [9.0, 5.5, 3.0]

[[light]]
type = "directional"
direction = [0.0, 0.3, 1.0]
rgb = [0.4, 0.5, 0.9]
{env_block}
[[warp]]
{warp}
'''


@pytest.fixture(scope="module")
def truth_run(tiny_store, tmp_path_factory):
    d = tmp_path_factory.mktemp("truth")
    scene = d / "scene.toml"
    scene.write_text(scene_text(tiny_store))
    res = runner.invoke(app, ["animate", str(scene), "-o", str(d / "out"), "--truth", "--truth-env-lights", "64"])
    assert res.exit_code == 0, res.output
    return scene, d / "out", res.output


def test_report_plot_and_side_by_side(truth_run):
    import imageio_ffmpeg

    from srf.animate import _read_png

    scene, out, printed = truth_run
    rep = json.loads((out / "truth" / "truth.json").read_text())
    fr = rep["frames"]
    assert [r["frame"] for r in fr] == [0, 1, 2]
    for r in fr:
        # the tiny store (24 px captures) magnified to 48 px: far from perfect, far from noise
        assert 15.0 < r["psnr_db"] < 45.0 and 0.0 < r["flip"] < 0.4, r
        assert r["gt_s"] > 0 and r["mask_pixels"] > 100
        assert r["per_material"], r
    s = rep["summary"]
    assert s["flip_worst"] == max(r["flip"] for r in fr)
    assert s["psnr_db_worst"] == min(r["psnr_db"] for r in fr)
    assert s["flip_worst_over_median"] == pytest.approx(s["flip_worst"] / s["flip_median"])
    assert "worst" in printed and "x the median" in printed
    plot = _read_png(out / "truth" / "truth_plot.png")
    assert plot.shape[0] > 200 and plot.shape[1] > 400 and plot.std() > 10  # a drawn figure
    reader = imageio_ffmpeg.read_frames(rep["video"])
    meta = next(reader)
    assert tuple(meta["size"]) == (3 * 48 + 8, 48)
    assert sum(1 for _ in reader) == 3
    worst = _read_png(out / "truth" / "worst.png")
    assert worst.shape == (48, 3 * 48 + 8, 3)


def test_rerun_reuses_the_truth_frames(truth_run):
    from srf.animate import load_scene
    from srf.eval.animation import TruthSettings, animation_truth

    scene, out, _ = truth_run
    before = json.loads((out / "truth" / "truth.json").read_text())
    rep = animation_truth(scene, out, 0.0, TruthSettings(env_lights=64))
    assert all(r["gt_s"] == 0.0 for r in rep["frames"])  # read back, not rendered
    for a, b in zip(before["frames"], rep["frames"]):
        assert a["psnr_db"] == pytest.approx(b["psnr_db"], abs=1e-6)
        assert a["per_material"] == b["per_material"]
    # other truth settings: the frames are made again
    rep2 = animation_truth(scene, out, 0.0, TruthSettings(env_lights=32, every=2))
    assert [r["frame"] for r in rep2["frames"]] == [0, 2]
    assert all(r["gt_s"] > 0 for r in rep2["frames"])
    assert load_scene(scene).frames == range(0, 3)


def test_truth_is_the_deformed_mesh_srf_renders(tiny_store, tmp_path):
    """The truth follows the warp: srf's deformed render scores far better against it than the
    undeformed render does, and without a warp the two agree like a plain novel view."""
    from srf.animate import _renderer, load_scene, render_at
    from srf.eval.animation import truth_frame
    from srf.eval.protocol import scene_of
    from srf.metrics import compare

    scene = tmp_path / "s.toml"
    scene.write_text(scene_text(tiny_store, env=False, warp=STRETCH))
    anim = load_scene(scene)
    r = _renderer(anim)
    _, sc = scene_of(r.store)
    t = anim.time_of(1)
    truth, mask, material, _ = truth_frame(sc, anim, t, 2, r.store.settings, 16, 0)
    deformed = render_at(r, anim, t)
    rigid = r.render(anim.camera(t), anim.lights(t))
    good = compare(truth, deformed.rgb, mask).psnr_db
    bad = compare(truth, rigid.rgb, mask).psnr_db
    assert good > bad + 3.0, (good, bad)
    assert good > 18.0


def test_light_sets_per_kind(tiny_store):
    from srf.capture.stage import DirectionalLights, PointLights
    from srf.eval.animation import stage_light_sets
    from srf.render.envmap import EnvironmentMap
    from srf.render.lights import DirectionalLight, PointLight

    env = EnvironmentMap.builtin("studio", rotate_deg=30.0, scale=0.5)
    lights = [PointLight([2.0, 0.0, 1.0], [1.0, 2.0, 3.0]), DirectionalLight([0.0, 0.0, 1.0], [1.0, 1.0, 1.0]),
              PointLight([0.0, 2.0, 1.0], [1.0, 1.0, 1.0], attenuation=(1.0, 0.0, 1.0))]
    sets = stage_light_sets(lights, env, 40, 0)
    dirs = [s for s in sets if isinstance(s, DirectionalLights)]
    pts = [s for s in sets if isinstance(s, PointLights)]
    assert len(dirs) == 1 and len(dirs[0]) == 41 and len(pts) == 2
    # the environment's lights carry its whole (scaled) integral
    np.testing.assert_allclose(dirs[0].rgb[1:].sum(axis=0), env.integral(), rtol=1e-6)
    assert stage_light_sets([], None, 40, 0) == []


def test_bad_truth_input_exit_2(tiny_store, tmp_path, store_copy):
    import zarr

    scene = tmp_path / "s.toml"
    scene.write_text(scene_text(tiny_store))
    for opt in (["--truth-every", "0"], ["--truth-env-lights", "0"], ["--truth-spp", "99"]):
        out = tmp_path / f"o{opt[0]}"
        res = runner.invoke(app, ["animate", str(scene), "-o", str(out), "--truth", *opt])
        assert res.exit_code == 2, res.output
        assert len(res.output.strip().splitlines()) == 1 and opt[0] in res.output
        assert not (out / "frames").exists()
    # a store without a stage scene (an import of a real capture) has no truth
    zarr.open_group(str(store_copy), mode="r+").attrs["scene"] = {"name": "my_capture"}
    scene2 = tmp_path / "s2.toml"
    scene2.write_text(scene_text(store_copy))
    res = runner.invoke(app, ["animate", str(scene2), "-o", str(tmp_path / "o2"), "--truth"])
    assert res.exit_code == 2, res.output
    assert "ground truth" in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "o2" / "frames").exists()
