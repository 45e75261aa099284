"""srf import / srf export: fixtures in every format made from the virtual stage, round trips,
the traps of each layout, and bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from srf import codec
from srf.build import build
from srf.errors import InputError, StoreError
from srf.export import export_store
from srf.ingest.frame import Frame
from srf.ingest.pipeline import import_capture, parse_subset
from srf.ingest.folder import RECORD_FILE
from srf.render.lights import DirectionalLight, PointLight
from srf.render.renderer import Renderer
from srf.store import SrfStore, partial_path


@pytest.fixture(scope="module")
def tiny(tiny_store, tmp_path_factory):
    """The session's built tiny doll store (24 views x 12 lights x 64 px; never modified) and
    its export in both layouts."""
    d = tmp_path_factory.mktemp("ingest")
    path = tiny_store
    export_store(path, d / "folder", "folder", "exr")
    export_store(path, d / "dmv", "diligent-mv", "png16")
    return d, path


def _psnr(a, b, peak):
    mse = float(np.mean((np.asarray(a, np.float64) - b) ** 2))
    return 10 * np.log10(peak**2 / mse) if mse > 0 else np.inf


def _decoded(store: SrfStore, v: int) -> np.ndarray:
    return codec.decode_view(store.code(v), store.mask(v))


def _capture_rig(store: SrfStore):
    return Frame.from_attrs((store.attrs.get("import") or {}).get("frame")).rig_to_capture(store.rig)


def _render(store: SrfStore, v: int, light: int) -> np.ndarray:
    rig = store.rig
    return Renderer(store).render(rig.camera(v), [DirectionalLight(rig.light_dir[v, light])]).rgb


def _case_psnr(store: SrfStore, truth: SrfStore, v: int, light: int) -> float:
    """PSNR of a render of acquisition view v under acquisition light ``light`` against the
    truth store's decoded image (the captured case), on the object's pixels."""
    gt, m = _decoded(truth, v)[light], truth.mask(v) > 0
    got = _render(store, v, light)
    return _psnr(gt[m], got[m], float(np.percentile(gt[m], 99.5)))


#: the codec target of the round trips' imports: the import encodes decoded codes again, and at
#: the store's own target (40.5 dB) that second encoding alone moves the tiny doll's renders by
#: up to 1.5 dB; 55 dB keeps it below the 0.1 dB the round trip must hold
ROUND_TRIP_PSNR_DB = 55.0


def _light(store: SrfStore, v: int, j: int):
    rig = store.rig
    return PointLight(rig.light_pos[v, j], rig.light_rgb[v, j]) if rig.near else DirectionalLight(rig.light_dir[v, j])


def assert_renders_equal(a: SrfStore, b: SrfStore, pairs, tol_db: float = 0.1, pair_db: float = 0.2) -> None:
    """Renders of b (an import of a's export) of acquisition views under acquisition lights score
    against a's decoded images as a's own renders do: within tol_db on the mean over the pairs,
    pair_db each (five pixels move one pair of the near doll by 0.12 dB, whatever the codec
    target of the import: 55 or 60 dB)."""
    ra, rb = Renderer(a), Renderer(b)
    offs = []
    for v, j in pairs:
        gt, m = _decoded(a, v)[j], a.mask(v) > 0
        peak = float(np.percentile(gt[m], 99.5))
        pa = _psnr(gt[m], ra.render(a.rig.camera(v), [_light(a, v, j)]).rgb[m], peak)
        pb = _psnr(gt[m], rb.render(b.rig.camera(v), [_light(b, v, j)]).rgb[m], peak)
        offs.append(pb - pa)
    assert abs(np.mean(offs)) <= tol_db and np.max(np.abs(offs)) <= pair_db, (pairs, offs)


@pytest.mark.parametrize("layout", ["folder", "dmv"])
def test_round_trip(tiny, layout):
    """Export then import gives the same cameras and lights (in the capture's frame), the same
    images within codec tolerance, the store's box and build settings (capture.json, or the
    export record beside the diligent-mv files), so the hull of the same box, and renders that score
    against the original images within 0.1 dB of the original's."""
    d, path = tiny
    out = d / f"re-{layout}.srf"
    res = import_capture(d / layout, out, codec_psnr_db=ROUND_TRIP_PSNR_DB)
    assert res.format == ("folder" if layout == "folder" else "diligent-mv")
    build(str(out))  # the build settings come with the capture
    a = SrfStore.open(path, require=("impostor",))
    b = SrfStore.open(out, require=("impostor",))
    for key in ("surfel_spacing_px", "hull_resolution"):
        assert b.settings[key] == a.settings[key]
    assert b.attrs["scene"]["name"] == "doll" and b.attrs["scene"]["builtin"]
    np.testing.assert_allclose(b.attrs["bounds"], a.attrs["bounds"], atol=1e-9)
    ra, rb = a.rig, _capture_rig(b)
    np.testing.assert_allclose(rb.K, ra.K, atol=1e-9)
    np.testing.assert_allclose(rb.R, ra.R, atol=1e-9)
    np.testing.assert_allclose(rb.t, ra.t, atol=1e-7)
    np.testing.assert_allclose(rb.light_dir, ra.light_dir, atol=1e-7)  # diligent: camera-frame lights
    for v in (0, 7, 23):
        x, y = _decoded(a, v), _decoded(b, v)
        assert _psnr(x, y, float(np.percentile(x, 99.5))) > 45.0, v
    if layout == "folder":  # float masks: the same hull (diligent-mv's 8-bit masks move a few surfels)
        assert len(b.surfels().p0) == len(a.surfels().p0)
    assert_renders_equal(a, b, ((7, 3), (0, 0), (13, 5), (20, 9)))


def test_export_record(tiny, tmp_path):
    """The record beside a diligent-mv export applies while the files it was written with are
    unchanged; once the calibration is edited it is ignored with a warning (the box is found
    again); a malformed record is refused in one line."""
    import scipy.io

    d, path = tiny
    src = tmp_path / "dmv"
    shutil.copytree(d / "dmv", src)
    rec = next(src.rglob(RECORD_FILE))
    doc = json.loads(rec.read_text())
    assert doc["srf_export"] == 1 and doc["scene"] == "doll" and set(doc["files"]) == {"Calib_Results.mat"}
    res = import_capture(src, tmp_path / "a.srf")
    assert not any(RECORD_FILE in w for w in res.warnings)
    s = SrfStore.open(res.path, require=())
    assert s.attrs["scene"]["name"] == "doll" and s.attrs["import"]["scene"] == "doll"
    assert s.attrs["import"]["units"] == "scene units"  # not the layout's millimetres
    # the store's codec target (its images are decoded codes), unless --codec-psnr says otherwise
    assert doc["codec_psnr_db"] == SrfStore.open(path, require=()).settings["target_psnr_db"]
    assert s.settings["target_psnr_db"] == doc["codec_psnr_db"]
    matp = rec.parent / "Calib_Results.mat"
    mat = {k: v for k, v in scipy.io.loadmat(str(matp)).items() if not k.startswith("__")}
    scipy.io.savemat(str(matp), mat)  # the same calibration written again: other bytes
    res = import_capture(src, tmp_path / "b.srf")
    assert any(RECORD_FILE in w and "changed" in w for w in res.warnings), res.warnings
    assert SrfStore.open(res.path, require=()).attrs["scene"]["builtin"] is False
    rec.write_text(json.dumps({**doc, "bounds": [[0, 0, 0], [1, 1]]}))
    with pytest.raises(InputError, match=RECORD_FILE) as e:
        import_capture(src, tmp_path / "c.srf")
    assert "\n" not in str(e.value) and not (tmp_path / "c.srf").exists()


def test_odd_size_and_units(tiny, tmp_path):
    """A capture in millimetres, offset, of 70 x 66 pixels (the stage's 64 x 64 images with a
    black border: not a multiple of the tile), with no bounds given: the store pads to 80 x 80
    and records the size; the object's
    box found from cameras and masks scales and moves with the units; the store's frame puts it
    in the unit sphere; export writes the capture's units and size back."""
    from srf.files import read_exr, write_exr
    from srf.ingest import images as imgio

    d, path = tiny
    ref_src, src = tmp_path / "ref", tmp_path / "mm"
    shutil.copytree(d / "folder", src)
    doc = json.loads((src / "capture.json").read_text())
    del doc["bounds"]
    offset = np.array([120.0, -40.0, 300.0])
    for cam in doc["cameras"]:
        R, t = np.array(cam["R"]), np.array(cam["t"])
        # X_mm = 1000 X + offset: x_cam scales by 1000, t' = 1000 t - R offset
        cam["t"] = (1000.0 * t - R @ offset).tolist()
        cam["width"], cam["height"] = 70, 66
        for name in cam["images"] + [cam["mask"]]:
            write_exr(src / name, np.pad(read_exr(src / name)["RGB"], ((0, 2), (0, 6), (0, 0))))
    doc["units"] = "mm"
    (src / "capture.json").write_text(json.dumps(doc))
    shutil.copytree(d / "folder", ref_src)
    ref_doc = json.loads((ref_src / "capture.json").read_text())
    del ref_doc["bounds"]
    (ref_src / "capture.json").write_text(json.dumps(ref_doc))

    out = tmp_path / "mm.srf"
    import_capture(src, out)
    s = SrfStore.open(out, require=("acquire", "codes"))
    assert (s.width, s.height) == (80, 80)
    imp = s.attrs["import"]
    assert imp["image_size"] == [70, 66] and imp["units"] == "mm"
    ref = SrfStore.open(import_capture(ref_src, tmp_path / "ref.srf").path, require=()).attrs["import"]
    lo, hi = (np.asarray(b) for b in imp["bounds_capture"])
    rlo, rhi = (1000.0 * np.asarray(b) + offset for b in ref["bounds_capture"])
    # the same object in other units: the same box, to the coarse carve's voxel
    np.testing.assert_allclose(lo, rlo, atol=0.05 * float(np.max(rhi - rlo)))
    np.testing.assert_allclose(hi, rhi, atol=0.05 * float(np.max(rhi - rlo)))
    fr = Frame.from_attrs(imp["frame"])
    assert fr.scale == pytest.approx(2.0 / np.linalg.norm(hi - lo))
    slo, shi = (np.asarray(b) for b in s.attrs["bounds"])
    np.testing.assert_allclose(slo + shi, 0.0, atol=1e-9)
    assert np.linalg.norm(shi - slo) == pytest.approx(2.0)
    build(str(out))
    exp = tmp_path / "mm-export"
    export_store(out, exp)
    doc2 = json.loads((exp / "capture.json").read_text())
    assert (doc2["cameras"][0]["width"], doc2["cameras"][0]["height"]) == (70, 66)
    np.testing.assert_allclose(doc2["cameras"][3]["t"], doc["cameras"][3]["t"], atol=1e-6)
    assert doc2["units"] == "mm"
    assert imgio.read_image(exp / doc2["cameras"][0]["images"][0]).pixels.shape == (66, 70, 3)


def test_opengl_cameras(tiny, tmp_path):
    """camera_to_world in OpenGL axes imports as the same cameras as OpenCV R, t."""
    d, _ = tiny
    src = tmp_path / "gl"
    shutil.copytree(d / "folder", src)
    doc = json.loads((src / "capture.json").read_text())
    for cam in doc["cameras"]:
        R, t = np.array(cam.pop("R")), np.array(cam.pop("t"))
        c2w = np.eye(4)
        c2w[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])
        c2w[:3, 3] = -R.T @ t
        cam["camera_to_world"] = c2w.tolist()
    (src / "capture.json").write_text(json.dumps(doc))
    a = import_capture(d / "folder", tmp_path / "cv.srf")
    b = import_capture(src, tmp_path / "gl.srf")
    ra, rb = SrfStore.open(a.path, require=()).rig, SrfStore.open(b.path, require=()).rig
    np.testing.assert_allclose(rb.R, ra.R, atol=1e-9)
    np.testing.assert_allclose(rb.t, ra.t, atol=1e-9)


def test_diligent_pixel_centres(tiny):
    """Calib_Results.mat holds Bouguet's KK (pixel centres at integers): srf's principal point
    minus half a pixel."""
    import scipy.io

    d, path = tiny
    mat = scipy.io.loadmat(str(next((d / "dmv").rglob("Calib_Results.mat"))))
    K = SrfStore.open(path, require=()).rig.K[0]
    np.testing.assert_allclose(mat["KK"][:2, 2], K[:2, 2] - 0.5)
    np.testing.assert_allclose(mat["KK"][:2, :2], K[:2, :2])


def test_diligent_rotations(tiny, tmp_path):
    """Calibrated rotations a little off orthonormal are re-orthonormalized with a warning;
    far off, refused."""
    import scipy.io

    d, _ = tiny
    src = tmp_path / "dmv"
    shutil.copytree(d / "dmv", src)
    matp = next(src.rglob("Calib_Results.mat"))
    mat = scipy.io.loadmat(str(matp))
    mat = {k: v for k, v in mat.items() if not k.startswith("__")}
    mat["Rc_3"] = mat["Rc_3"] + 1e-3 * np.arange(9).reshape(3, 3)
    scipy.io.savemat(str(matp), mat)
    res = import_capture(src, tmp_path / "w.srf")
    assert any("view 3" in w and "re-orthonormalized" in w for w in res.warnings)
    mat["Rc_3"] = mat["Rc_3"] + 0.2
    scipy.io.savemat(str(matp), mat)
    with pytest.raises(InputError, match="not orthonormal"):
        import_capture(src, tmp_path / "x.srf")
    assert not (tmp_path / "x.srf").exists()


def test_resume(tiny, tmp_path):
    """An interrupted import leaves a partial store that does not open; rerunning resumes it
    and gives the same store as an uninterrupted import."""
    d, _ = tiny
    out = tmp_path / "r.srf"
    r1 = import_capture(d / "folder", out, max_views=5)
    assert r1.path == partial_path(out) and not out.exists()
    with pytest.raises(StoreError):
        SrfStore.open(r1.path)
    r2 = import_capture(d / "folder", out)
    assert r2.resumed and r2.views_written == 24 - 5 and out.exists()
    whole = import_capture(d / "folder", tmp_path / "w.srf")
    a, b = SrfStore.open(out, require=("codes",)), SrfStore.open(whole.path, require=("codes",))
    np.testing.assert_array_equal(a.rig.t, b.rig.t)
    np.testing.assert_array_equal(a.read("codes/coef", 9), b.read("codes/coef", 9))
    # other options do not resume silently
    import_capture(d / "folder", tmp_path / "o.srf", max_views=2)
    with pytest.raises(StoreError, match="other settings"):
        import_capture(d / "folder", tmp_path / "o.srf", lights="0:6")


def test_subsets(tiny, tmp_path):
    d, _ = tiny
    res = import_capture(d / "dmv", tmp_path / "s.srf", views="0:24:3", lights="1,4,7")
    s = SrfStore.open(res.path, require=("codes",))
    assert (s.n_views, s.n_lights) == (8, 3)
    assert s.attrs["import"]["views"] == list(range(0, 24, 3))
    np.testing.assert_array_equal(parse_subset("::-1", 4, "views"), [3, 2, 1, 0])
    for bad in ("a:b", "0,0", "30", "5:5", "0:4:0"):
        with pytest.raises(InputError):
            parse_subset(bad, 24, "views")


def _break(src, what):
    """Damage a copy of the folder fixture in one way."""
    doc = json.loads((src / "capture.json").read_text())
    cam = doc["cameras"][2]
    if what == "missing image":
        (src / cam["images"][4]).unlink()
    elif what == "truncated image":
        p = src / cam["images"][4]
        p.write_bytes(p.read_bytes()[:200])
    elif what == "other size":
        from srf.files import read_exr, write_exr

        write_exr(src / cam["images"][4], read_exr(src / cam["images"][4])["RGB"][:32])
    elif what == "nan K":
        cam["K"][0][0] = float("nan")
    elif what == "singular R":
        cam["R"] = [[0, 0, 0], [0, 0, 0], [0, 0, 0]]
    elif what == "empty mask":
        from srf.files import write_exr

        write_exr(src / cam["mask"], np.zeros((64, 64, 3), np.float32))
    elif what == "zero intensity":
        doc["lights"][3]["rgb"] = [1.0, 0.0, 1.0]
    elif what == "extra image":
        cam["images"].append(cam["images"][0])
    elif what == "distortion 6":
        cam["distortion"] = [0.01, 0, 0, 0, 0, 0]
    elif what == "unknown key":
        cam["focal"] = 3
    elif what == "bad json":
        (src / "capture.json").write_text("{")
        return
    (src / "capture.json").write_text(json.dumps(doc).replace("NaN", "NaN"))


@pytest.mark.parametrize("what", ["missing image", "truncated image", "other size", "nan K", "singular R",
                                  "empty mask", "zero intensity", "extra image", "unknown key", "bad json",
                                  "distortion 6"])
def test_bad_folder(tiny, tmp_path, what):
    """Bad input: one line naming the problem, and nothing at the output that opens."""
    d, _ = tiny
    src = tmp_path / "bad"
    shutil.copytree(d / "folder", src)
    _break(src, what)
    out = tmp_path / "bad.srf"
    with pytest.raises(InputError) as e:
        import_capture(src, out)
    assert "\n" not in str(e.value)
    assert not out.exists()
    if partial_path(out).exists():
        with pytest.raises(StoreError):
            SrfStore.open(partial_path(out))


def test_unknown_layout(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(InputError, match="unknown capture layout"):
        import_capture(tmp_path / "x", tmp_path / "x.srf")
    with pytest.raises(InputError, match="no such capture"):
        import_capture(tmp_path / "nope", tmp_path / "x.srf")


def test_export_refuses(tiny, tmp_path):
    d, path = tiny
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "f").write_text("x")
    with pytest.raises(InputError, match="not an empty folder"):
        export_store(path, tmp_path / "full")
    with pytest.raises(InputError, match="16-bit PNG"):
        export_store(path, tmp_path / "e", "diligent-mv", "exr")
    with pytest.raises(InputError, match="unknown export format"):
        export_store(path, tmp_path / "e", "colmap")


def test_overwrite_keeps_the_old_store_until_the_new_one_is_complete(tiny, tmp_path):
    """--overwrite with an import that is refused (an empty mask, found in pass 1) leaves the
    old store as it was."""
    from srf.files import write_exr

    d, _ = tiny
    out = tmp_path / "keep.srf"
    import_capture(d / "folder", out, views="0:6")
    src = tmp_path / "bad"
    shutil.copytree(d / "folder", src)
    doc = json.loads((src / "capture.json").read_text())
    write_exr(src / doc["cameras"][10]["mask"], np.zeros((64, 64, 3), np.float32))
    del doc["bounds"]
    (src / "capture.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="view 10: the mask is empty"):
        import_capture(src, out, overwrite=True, views="5:24")
    assert SrfStore.open(out, require=("codes",)).n_views == 6
    (tmp_path / "notastore").mkdir()
    with pytest.raises(StoreError, match="not an SRF store"):
        import_capture(d / "folder", tmp_path / "notastore", overwrite=True)


def test_export_into_the_working_directory(tiny, tmp_path, monkeypatch):
    d, path = tiny
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    export_store(path, ".", views="0:3")
    assert (tmp_path / "here" / "capture.json").is_file()
    assert len(json.loads((tmp_path / "here" / "capture.json").read_text())["cameras"]) == 3
