"""Scene files and `srf animate`: validation with key and line, keyframed timelines, frames,
video, resume after SIGKILL, and a two-process Dask cluster equal to the serial render."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from srf.animate import animate, line_of, load_scene
from srf.cli import app
from srf.errors import InputError

runner = CliRunner()


def scene_text(store, frames=(0, 4), extra="", formats='["png", "mp4"]', size="[64, 64]"):
    return f'''store = "{store}"
[output]
size = {size}
fps = 8
frames = [{frames[0]}, {frames[1]}]
formats = {formats}
exposure = 1.0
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
{extra}
[[warp]]
name = "sinusoid"
amplitude = [[0.0, 0.0], [0.5, 0.07]]
speed = 1.0
'''


def write(tmp_path, text, name="scene.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ---------------------------------------------------------------------------- validation


@pytest.mark.parametrize("patch,key,marker", [
    (("fps = 8", "fps = 8\nspeed = 3"), "output.speed", "speed = 3"),
    (("fps = 8", 'fps = "fast"'), "output.fps", "fps ="),
    (("elevation = 15", "elevation = [[1.0, 10.0], [0.5, 20.0]]"), "camera.elevation", "elevation ="),
    (('rgb = [0.4, 0.5, 0.9]', 'rgb = [0.4, 0.5]'), "light[1].rgb", "rgb = [0.4, 0.5]"),
    (('type = "directional"', 'type = "spot"'), "light[1].type", 'type = "spot"'),
    (("exposure = 1.0", "exposure = nan"), "output.exposure", "exposure ="),
    (("exposure = 1.0", "exposure = 1e6"), "output.exposure", "exposure ="),
    (('tone = "filmic"\n', 'tone = "filmic"\n\n[render]\nk_cameras = 0\n'), "render.k_cameras", "k_cameras ="),
])
def test_scene_errors_name_the_key_and_the_line(tmp_path, patch, key, marker):
    text = scene_text("/nowhere.srf").replace(*patch, 1)
    line = 1 + [i for i, t in enumerate(text.splitlines()) if t.startswith(marker)][0]
    with pytest.raises(InputError) as e:
        load_scene(write(tmp_path, text))
    msg = str(e.value)
    assert key in msg and f"scene.toml:{line}:" in msg
    assert "\n" not in msg


def test_warp_errors_name_the_warp_and_key(tmp_path):
    text = scene_text("/nowhere.srf").replace("speed = 1.0", "speed = 1.0\nwobble = 2")
    with pytest.raises(InputError, match="wobble"):
        load_scene(write(tmp_path, text))
    text = scene_text("/nowhere.srf").replace("[[0.0, 0.0], [0.5, 0.07]]", "[[0.5, 0.0], [0.2, 0.07]]")
    with pytest.raises(InputError, match="out of order"):
        load_scene(write(tmp_path, text))


def test_unlit_scene_and_bad_toml(tmp_path):
    with pytest.raises(InputError, match="not valid TOML"):
        load_scene(write(tmp_path, "store = \n"))
    with pytest.raises(InputError, match="nothing lights"):
        load_scene(write(tmp_path, 'store = "x.srf"\n'))
    with pytest.raises(InputError, match="no such scene file"):
        load_scene(tmp_path / "missing.toml")


def test_line_of_tracks_tables_and_arrays():
    text = "a = 1\n[output]\nfps = 2\n[[light]]\nrgb = 1\n[[light]]\nrgb = 2\n"
    assert line_of(text, ("output", "fps")) == 3
    assert line_of(text, ("light", 1, "rgb")) == 7
    assert line_of(text, ("light", 1, "position")) == 6  # missing key: the table's header
    assert line_of(text, ("a",)) == 1


def test_timeline_is_keyframed_and_continuous(tmp_path):
    anim = load_scene(write(tmp_path, scene_text("/nowhere.srf")))
    assert list(anim.frames) == [0, 1, 2, 3]
    c0, c1 = anim.camera(0.0), anim.camera(1.0)
    # orbit azimuth 20 -> 80 degrees at distance 3.4 around the origin
    assert np.isclose(np.linalg.norm(c0.center), 3.4) and np.isclose(np.linalg.norm(c1.center), 3.4)
    az = np.degrees(np.arctan2(c1.center[1], c1.center[0]))
    assert np.isclose(az, 80.0)
    a, b = anim.lights(0.5), anim.lights(0.5 + 1e-6)
    assert np.allclose(a[0].position, b[0].position, atol=1e-5)
    assert np.allclose(a[0].position, [1.6, 0.3, 1.6])
    assert anim.warp.at(0.25)["amplitude"] == pytest.approx(0.035)


# ---------------------------------------------------------------------------- rendering


def _frames(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((d / "frames").glob("*.png"))}


@pytest.fixture(scope="module")
def serial(demo_store, tmp_path_factory):
    d = tmp_path_factory.mktemp("anim")
    scene = write(d, scene_text(demo_store))
    res = animate(scene, d / "out")
    return scene, d / "out", res


def test_animate_writes_frames_video_and_sheet(serial):
    scene, out, res = serial
    assert res.frames == 4 and res.rendered == 4
    frames = _frames(out)
    assert len(frames) == 4
    assert len(set(frames.values())) == 4  # the camera moves: every frame differs
    assert res.video is not None and res.video.stat().st_size > 1000
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(res.video))
    meta = next(reader)
    assert tuple(meta["size"]) == (64, 64)
    assert sum(1 for _ in reader) == 4
    assert res.contact_sheet.exists()
    # a rerun finds everything done
    again = animate(scene, out)
    assert again.rendered == 0 and again.skipped == 4
    assert _frames(out) == frames


def test_other_scene_in_the_output_folder_is_refused(serial, tmp_path):
    scene, out, _ = serial
    other = write(tmp_path, scene_text(load_scene(scene).store_path, frames=(0, 3)))
    with pytest.raises(InputError, match="another scene"):
        animate(other, out)


def test_frames_of_an_earlier_build_of_the_store_are_not_reused(store_copy, tmp_path):
    """A store acquired or built again (here: its creation stamp changed) makes the frames
    rendered from it stale: a rerun refuses them, and --overwrite renders them all again."""
    import zarr

    from srf.animate import _RENDERERS

    scene = write(tmp_path, scene_text(store_copy, frames=(0, 2), formats='["png"]', size="[32, 32]"))
    out = tmp_path / "out"
    assert animate(scene, out).rendered == 2
    assert animate(scene, out).skipped == 2
    zarr.open_group(str(store_copy), mode="r+").attrs["created"] = "2027-01-01T00:00:00+00:00"
    _RENDERERS.clear()  # a new process would open the store afresh
    with pytest.raises(InputError, match="another build of the store"):
        animate(scene, out)
    assert animate(scene, out, overwrite=True).rendered == 2


@pytest.mark.slow
def test_sigkill_then_rerun_gives_the_same_frames(serial, tmp_path):
    scene, out_ref, _ = serial
    out = tmp_path / "killed"
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, "-m", "srf.cli", "animate", str(scene), "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "frames" / "frame_00001.png").exists():
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list((out / "frames").glob("*.png")))
    assert 1 <= done < 4, "the kill should land part-way"
    assert not list(out.glob("*.mp4"))
    res = animate(scene, out)
    assert res.skipped == done and res.rendered == 4 - done
    assert _frames(out) == _frames(out_ref)


@pytest.mark.slow
def test_two_process_cluster_equals_serial(serial, tmp_path):
    scene, out_ref, _ = serial
    res = animate(scene, tmp_path / "dask", workers=2)
    assert res.rendered == 4
    assert _frames(tmp_path / "dask") == _frames(out_ref)


# ---------------------------------------------------------------------------- CLI errors


def test_cli_bad_inputs_exit_2(serial, tmp_path):
    scene, _, _ = serial
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cases = [
        (["animate", str(scene), "-o", str(blocker / "sub")], "is not a folder"),
        (["animate", str(scene), "-o", str(blocker)], "it is a file, not a folder"),
        (["animate", str(write(tmp_path, scene_text(tmp_path / "none.srf"), "s2.toml")), "-o",
          str(tmp_path / "o2")], "no such store"),
        (["animate", str(write(tmp_path, scene_text("http://127.0.0.1:9/x.srf"), "s3.toml")), "-o",
          str(tmp_path / "o3")], "127.0.0.1:9"),
        (["animate", str(scene), "-o", str(tmp_path / "o4"), "--scheduler", "tcp://127.0.0.1:9"],
         "127.0.0.1:9"),
    ]
    for args, what in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert what in r.output
        assert "Traceback" not in r.output
    # nothing half-written where the run was refused
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o4").exists()


@pytest.mark.parametrize("name", ["demo.toml", "fig17_doll.toml"])
def test_examples_load_and_never_fold_the_doll(name, demo_store):
    """The shipped examples validate, and their warp stacks keep every surfel of the demo doll
    orientation-preserving at every 4th frame (make demo would stop otherwise)."""
    from srf import warps
    from srf.store import SrfStore

    anim = load_scene(Path(__file__).resolve().parents[1] / "examples" / name)
    sf = SrfStore.open(demo_store).surfels()
    for i in list(anim.frames)[::4]:
        d = warps.deform_surfels(anim.warp, sf.p0, sf.u0, sf.v0, anim.time_of(i))
        assert warps.check_degenerate(d, name).all()


def test_mug_example_loads_and_never_folds_the_mug():
    """examples/mug.toml validates, and its warps keep the builtin mug (its surface points with
    their tangent frames) orientation-preserving at every 4th frame."""
    from srf import warps
    from srf.capture.scenes import builtin_scene

    anim = load_scene(Path(__file__).resolve().parents[1] / "examples" / "mug.toml")
    mug = builtin_scene("mug")
    n, t = mug.vertex_normals, mug.vertex_tangents
    u0 = 0.01 * t
    v0 = 0.01 * np.cross(n, t)
    for i in list(anim.frames)[::4]:
        d = warps.deform_surfels(anim.warp, mug.vertices, u0, v0, anim.time_of(i))
        assert warps.check_degenerate(d, "mug.toml").all()


@pytest.mark.parametrize("sheet", [True, False])
def test_exr_frames_alone(demo_store, tmp_path, sheet):
    # formats = ["exr"]: EXR frames, and PNG frames only where the contact sheet needs them
    text = scene_text(demo_store, frames=(0, 2), formats='["exr"]').replace(
        'tone = "filmic"', f'tone = "filmic"\ncontact_sheet = {str(sheet).lower()}')
    res = animate(write(tmp_path, text), tmp_path / "out")
    names = sorted(p.name for p in (tmp_path / "out" / "frames").iterdir())
    want = ["frame_00000.exr", "frame_00001.exr"]
    if sheet:
        want += ["frame_00000.png", "frame_00001.png"]
    assert names == sorted(want)
    assert res.video is None and (res.contact_sheet is not None) == sheet
