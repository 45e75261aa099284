"""The nerf layout (NeRF-style OLAT transforms with point lights): export of a near-light stage
capture, import back (OpenGL camera-to-world, extensionless file paths, alpha masks, splits),
and its refusals."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from srf import codec
from srf.build import build
from srf.errors import InputError
from srf.export import export_store
from srf.ingest.frame import Frame
from srf.ingest.pipeline import import_capture
from srf.store import SrfStore
from tests.ingest.test_import import ROUND_TRIP_PSNR_DB, assert_renders_equal


@pytest.fixture(scope="module")
def near(tmp_path_factory, near_store):
    """A folder holding the session's near-light doll (n.srf, a link) and its nerf export."""
    d = tmp_path_factory.mktemp("nerf")
    (d / "n.srf").symlink_to(near_store, target_is_directory=True)
    export_store(d / "n.srf", d / "nerf", "nerf")
    return d


def _psnr(gt, x, m):
    peak = float(np.percentile(gt[m], 99.5))
    return 10 * np.log10(peak**2 / float(np.mean((gt[m] - x[m]) ** 2)))


def test_round_trip(near):
    """Export to nerf and import back: the same cameras and point lights, images within codec
    tolerance, masks from the alpha channel, the store's box and build settings from the export
    record, and renders under acquisition point lights that score against the original images
    within 0.1 dB of the original's."""
    d = near
    doc = json.loads((d / "nerf" / "transforms_train.json").read_text())
    assert "camera_angle_x" in doc and len(doc["frames"]) == 24 * 12
    assert not doc["frames"][0]["file_path"].endswith(".exr")  # NeRF paths omit the extension
    res = import_capture(d / "nerf", d / "back.srf", codec_psnr_db=ROUND_TRIP_PSNR_DB)
    assert res.format == "nerf"
    a = SrfStore.open(d / "n.srf", require=("impostor",))
    build(str(res.path))
    b = SrfStore.open(res.path, require=("impostor",))
    assert b.attrs["import"]["masks"] == "alpha"
    for key in ("surfel_spacing_px", "hull_resolution"):
        assert b.settings[key] == a.settings[key]
    rb = Frame.from_attrs(b.attrs["import"]["frame"]).rig_to_capture(b.rig)
    np.testing.assert_allclose(rb.K, a.rig.K, atol=1e-9)
    np.testing.assert_allclose(rb.R, a.rig.R, atol=1e-9)
    np.testing.assert_allclose(rb.t, a.rig.t, atol=1e-7)
    np.testing.assert_allclose(rb.light_pos, a.rig.light_pos, atol=1e-7)
    for v in (0, 11):
        np.testing.assert_allclose(b.mask(v), a.mask(v), atol=1e-3)
        x, y = codec.decode_view(a.code(v), a.mask(v)), codec.decode_view(b.code(v), b.mask(v))
        assert _psnr(x, y, np.ones(x.shape, bool)) > 45.0
    assert_renders_equal(a, b, ((7, 3), (0, 0), (13, 5), (20, 9)))


def test_splits_and_intrinsics(near, tmp_path):
    """Frames spread over train/test files with per-frame intrinsics import as one capture;
    each view records its split."""
    src = tmp_path / "split"
    shutil.copytree(near / "nerf", src)
    doc = json.loads((src / "transforms_train.json").read_text())
    ang = doc.pop("camera_angle_x")
    f = 0.5 * doc["w"] / np.tan(0.5 * ang)
    for fr in doc["frames"]:
        fr.update({"fl_x": f, "fl_y": f, "cx": 0.5 * doc["w"], "cy": 0.5 * doc["h"]})
    train = [fr for fr in doc["frames"] if not fr["file_path"].startswith("images/view_000")]
    test = [fr for fr in doc["frames"] if fr["file_path"].startswith("images/view_000")]
    (src / "transforms_train.json").write_text(json.dumps({**doc, "frames": train}))
    (src / "transforms_test.json").write_text(json.dumps({**doc, "frames": test}))
    res = import_capture(src, tmp_path / "s.srf", views="0:24:6")
    s = SrfStore.open(res.path, require=("codes",))
    splits = s.attrs["import"]["splits"]
    assert splits.count("test") == 1 and splits.count("train") == 23


@pytest.mark.parametrize("what, match", [
    ("uneven lights", "different numbers of lights"),
    ("no pose", "missing transform_matrix"),
    ("no light", "missing pl_pos"),
    ("bad intensity", "pl_intensity"),
    ("no image", "no image"),
    ("no intrinsics", "no intrinsics"),
    ("light inside", "inside the object"),
    ("faint lights", "beyond what a store holds"),
])
def test_refusals(near, tmp_path, what, match):
    src = tmp_path / "bad"
    shutil.copytree(near / "nerf", src)
    p = src / "transforms_train.json"
    doc = json.loads(p.read_text())
    fr = doc["frames"][0]
    if what == "uneven lights":
        doc["frames"] = doc["frames"][1:]
    elif what == "no pose":
        del fr["transform_matrix"]
    elif what == "no light":
        del fr["pl_pos"]
    elif what == "bad intensity":
        fr["pl_intensity"] = [1.0, -1.0, 1.0]
    elif what == "no image":
        fr["file_path"] = "images/nothing"
    elif what == "no intrinsics":
        del doc["camera_angle_x"]
    elif what == "faint lights":  # intensities in the wrong units: reflectance beyond float16
        for g in doc["frames"]:
            g["pl_intensity"] = [1e-9, 1e-9, 1e-9]
    elif what == "light inside":
        for g in doc["frames"]:
            if g["pl_intensity"] == fr["pl_intensity"] and g["pl_pos"] == fr["pl_pos"]:
                g["pl_pos"] = [0.01, 0.02, 0.03]
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=match) as e:
        import_capture(src, tmp_path / "x.srf")
    assert "\n" not in str(e.value)
    assert not (tmp_path / "x.srf").exists() and not (tmp_path / "x.srf.partial").exists()


def test_export_needs_point_lights(tiny_store, tmp_path):
    with pytest.raises(InputError, match="point lights"):
        export_store(tiny_store, tmp_path / "e", "nerf")
    assert not (tmp_path / "e").exists()
