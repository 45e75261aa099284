"""The static accuracy suite (srf.evaluate): cases, records, report, figures."""

import json
import math

import numpy as np
import pytest

from srf.errors import InputError, StoreError
from srf.eval.static import (CASES, TARGETS, error_map, format_table, resize_camera, run_static_suite,
                          static_cases, summary, write_report)
from srf.rig import Camera, get_preset


@pytest.fixture(scope="module")
def tiny_records(tiny_store, tmp_path_factory):
    figs = tmp_path_factory.mktemp("figs")
    recs = run_static_suite(tiny_store, env_gt_lights=512, figure_dir=figs)
    return recs, figs


def test_suite_runs_every_case_with_finite_metrics(tiny_records):
    recs, _ = tiny_records
    assert [r["case"] for r in recs] == list(CASES)
    for r in recs:
        assert math.isfinite(r["psnr_db"]) and r["psnr_db"] > 10, r["case"]
        assert 0 < r["ssim"] <= 1 and 0 <= r["flip"] < 1, r["case"]
        assert r["mask_pixels"] > 200 and r["exposure_k"] > 0
        assert r["camera"]["width"] == 64 and r["camera"]["height"] == 64
        assert r["stats"]["surfels_active"] > 0 and r["timing"]["render_s"] >= 0
        assert r["targets"] == TARGETS[r["case"]] and isinstance(r["meets_targets"], bool)
        assert r["per_material"] and all(v["pixels"] > 0 for v in r["per_material"].values())


def test_captured_beats_novel_cases(tiny_records):
    recs = {r["case"]: r for r in tiny_records[0]}
    cap = recs["captured"]
    for name in ("novel_view", "novel_light", "novel_both", "point_lights", "env"):
        assert cap["psnr_db"] > recs[name]["psnr_db"], name
        assert cap["flip"] < recs[name]["flip"], name


def test_env_paths_agree(tiny_records):
    r = {r["case"]: r for r in tiny_records[0]}["env_paths"]
    assert r["stats"]["env_path"] == "sample"
    assert r["gt_stats"]["reference_stats"]["env_path"] == "project"
    # the targets hold on tiny: within 2 % in mean radiance and above 30 dB
    assert r["mean_radiance_rel_diff"] < 0.02
    assert r["psnr_db"] > 30
    mp, ms = np.array(r["mean_radiance_project"]), np.array(r["mean_radiance_sample"])
    assert np.all(mp > 0) and np.allclose(ms, mp, rtol=0.05)


def test_figures_are_written(tiny_records):
    from PIL import Image

    recs, figs = tiny_records
    for r in recs:
        im = Image.open(figs / f"{r['case']}.png")
        assert im.size == (3 * 64 + 2 * 2, 64)
        a = np.asarray(im)
        # the ground-truth and render panels show the object; the error map is not blank
        assert a[:, :64].max() > 100 and a[:, 66:130].max() > 100 and a[:, 132:].max() > 0


def test_report_json(tiny_records, tmp_path):
    recs, _ = tiny_records
    path = write_report(recs, tmp_path / "out" / "eval.json")
    doc = json.loads(path.read_text())
    assert doc["suite"] == "static" and len(doc["records"]) == len(CASES)
    assert doc["summary"]["cases"]["captured"]["psnr_db"] == pytest.approx(recs[0]["psnr_db"])
    assert not (tmp_path / "out" / "eval.json.tmp").exists()
    # non-finite numbers become null (strict JSON), numpy values become plain numbers
    bad = [{"case": "captured", "psnr_db": float("inf"), "ssim": np.float32(1.0), "flip": float("nan"),
            "arr": np.arange(3), "meets_targets": None}]
    doc = json.loads(write_report(bad, tmp_path / "bad.json").read_text())
    assert doc["records"][0]["psnr_db"] is None and doc["records"][0]["flip"] is None
    assert doc["records"][0]["ssim"] == 1.0 and doc["records"][0]["arr"] == [0, 1, 2]
    assert "captured" in format_table(recs)
    assert "MISSED" in format_table([dict(recs[0], meets_targets=False)])
    cap = recs[0]
    assert f"render vs codes {cap['render_vs_codes']['psnr_db']:.2f} dB" in format_table(recs)
    assert doc_has_split(json.loads(path.read_text())["records"][0])


def doc_has_split(rec: dict) -> bool:
    return all(isinstance(rec[k]["psnr_db"], float) for k in ("codes_vs_truth", "render_vs_codes"))


def test_summary_and_targets():
    recs = [{"case": "captured", "psnr_db": 40.0, "ssim": 0.99, "flip": 0.01, "meets_targets": True},
            {"case": "env", "psnr_db": 20.0, "ssim": 0.9, "flip": 0.2, "meets_targets": False}]
    s = summary(recs)
    assert s["cases"]["env"]["meets_targets"] is False and s["all_met"] is False
    assert summary(recs[:1])["all_met"] is True


def test_case_geometry_on_demo_rig():
    rig = get_preset("demo").rig()
    cases = {c.name: c for c in static_cases(rig)}
    cap, nv = cases["captured"], cases["novel_view"]
    # captured: an acquisition camera and an acquisition light
    v = cap.cam.view
    assert np.allclose(cap.cam.camera.K, rig.K[v]) and np.allclose(cap.cam.camera.R, rig.R[v])
    assert v == round(cap.cam.azimuth_deg / 12) * 5 + [-10, 10, 30, 50, 70].index(cap.cam.elevation_deg)
    j = cap.light_info[0]["acquisition_light"]
    assert np.allclose(cap.lights[0].direction, rig.light_dir[v, j])
    # the light faces the camera side (a lit, frontal-ish pair)
    assert cap.lights[0].direction @ cap.cam.camera.center > 0
    # novel view: half a step and half an arc away, same distance, no acquisition camera there
    assert nv.cam.view is None
    assert abs(nv.cam.azimuth_deg - cap.cam.azimuth_deg) == pytest.approx(6.0)
    assert abs(nv.cam.elevation_deg - cap.cam.elevation_deg) == pytest.approx(10.0)
    assert np.linalg.norm(nv.cam.camera.center) == pytest.approx(4.0)
    d = np.linalg.norm(rig.centers - nv.cam.camera.center, axis=1)
    assert d.min() > 0.4
    # its four neighbours are equally far
    assert np.sort(d)[3] == pytest.approx(np.sort(d)[0], rel=0.2)
    # novel light: between acquisition lights, not on one
    nl = cases["novel_light"].lights[0].direction
    ang = np.degrees(np.arccos(np.clip(rig.light_dir[0] @ nl, -1, 1)))
    assert ang.min() > 10
    assert cases["novel_light"].cam is cap.cam and cases["novel_both"].cam is nv.cam
    # point lights at 2 to 3 units, distinct colors
    pts = cases["point_lights"].lights
    assert len(pts) == 3
    assert all(2.0 <= np.linalg.norm(p.position) <= 3.0 for p in pts)
    assert len({tuple(np.round(p.rgb / p.rgb.max(), 2)) for p in pts}) == 3


def test_resize_camera_matches_orbit():
    a = Camera.orbit(30.0, 20.0, 4.0, 32.0, 128, 128)
    b = resize_camera(a, 64, 48)
    c = Camera.orbit(30.0, 20.0, 4.0, 32.0, 64, 48)
    # same pose and horizontal field of view; pixel centers of b project where c puts them
    assert np.allclose(b.R, c.R) and np.allclose(b.t, c.t)
    X = np.array([[0.1, 0.2, 0.3], [-0.4, 0.1, 0.0]])
    xa, _ = a.project(X)
    xb, _ = b.project(X)
    assert np.allclose(xb, xa * [64 / 128, 48 / 128])
    assert np.allclose(b.K[0], c.K[0])


def test_bad_input(tiny_store, store_copy):
    with pytest.raises(InputError, match="unknown case"):
        run_static_suite(tiny_store, cases=["captured", "nope"])
    with pytest.raises(InputError, match="size"):
        run_static_suite(tiny_store, cases=["captured"], size=(4, 4))
    meta_path = store_copy / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"]["scene"] = {"name": "scan", "builtin": False}
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="builtin scene"):
        run_static_suite(store_copy, cases=["captured"])


def test_subset_and_size(tiny_store):
    recs = run_static_suite(tiny_store, cases=["novel_view", "captured"], size=(48, 32))
    assert [r["case"] for r in recs] == ["novel_view", "captured"]
    assert recs[1]["camera"]["width"] == 48 and recs[1]["camera"]["height"] == 32
    assert all(math.isfinite(r["psnr_db"]) for r in recs)
    assert "codes_vs_truth" not in recs[1]  # not the acquisition size: no acquisition image


def test_error_map():
    g = np.zeros((4, 4, 3), np.float32)
    t = g.copy()
    t[1, 1] = 0.5
    m = np.ones((4, 4))
    m[3, 3] = 0
    t[3, 3] = 1.0
    e = error_map(g, t, m)
    assert e.shape == (4, 4, 3)
    assert e[1, 1].sum() > e[0, 0].sum() + 1.0  # a large error is bright
    assert np.all(e[3, 3] == 0)  # outside the mask: black


def test_deform_suite_on_the_tiny_store(tiny_store, tmp_path):
    """The deform suite's records, conditions and reports (figures on the demo preset are in
    the README; here the tiny preset checks the machinery and the rigid law)."""
    import json

    from srf.eval import deform as ed

    recs = ed.run_deform_suite(tiny_store, warps=["rigid", "twist"], methods=["rotation", "none"],
                               figure_dir=tmp_path)
    got = {(r["warp"], r["material"], r["lookup"]) for r in recs}
    assert ("rigid", "all", "rotation") in got and ("twist", "specular", "undeformed") in got
    T = {(r["warp"], r["material"], r["lookup"]): r for r in recs}
    # rigid motion commutes with rendering: the look-up gives the undeformed figure
    assert abs(T["rigid", "all", "rotation"]["psnr_db"] - T["rigid", "all", "undeformed"]["psnr_db"]) < 0.5
    assert T["rigid", "all", "none"]["psnr_db"] < T["rigid", "all", "rotation"]["psnr_db"]
    cond = ed.conditions(recs)
    assert {c["check"] for c in cond} >= {"rotation within 0.5 dB of undeformed", "rotation beats none"}
    ed.write_report(recs, tmp_path / "d.json", tmp_path / "d.md")
    doc = json.loads((tmp_path / "d.json").read_text())
    assert doc["suite"] == "deform" and len(doc["records"]) == len(recs)
    assert "| tiny" not in (tmp_path / "d.md").read_text() and "| doll | rigid |" in (tmp_path / "d.md").read_text()
    assert (tmp_path / "deform_doll_twist.png").exists()
    with pytest.raises(InputError, match="unknown warp case"):
        ed.run_deform_suite(tiny_store, warps=["wobble"])


def test_classes_a_warp_leaves_in_place_are_not_compared():
    """The arm lift moves the skin of the arm and no vertex of the belt, the braids, the dress or
    the base: those classes are not applicable there, whatever the renders' noise."""
    from srf import warps as W
    from srf.capture.scenes import builtin_scene
    from srf.eval import deform as ed

    doll = builtin_scene("doll")
    moved = ed.classes_moved(doll, doll.deformed(W.parse_warp("skin:rig=doll,arm=left,angle=80"), 0.0))
    assert moved == {"wood": False, "fabric": False, "plastic": True, "specular": False, "anisotropic": False}
    assert all(ed.classes_moved(doll, doll.deformed(W.parse_warp("bend:angle=75"), 0.0)).values())
    rec = {"scene": "doll", "warp": "arm_lift", "material": "specular", "flip": 0.2}
    recs = [dict(rec, lookup="rotation", psnr_db=18.0, class_moved=False),
            dict(rec, lookup="none", psnr_db=18.3, class_moved=False)]
    assert [c["met"] for c in ed.conditions(recs)] == [None]
    recs = [dict(r, class_moved=True) for r in recs]
    assert [c["met"] for c in ed.conditions(recs)] == [False]


def test_captured_record_splits_codec_and_registration(tiny_records, tiny_store):
    """The captured case scores the acquisition image decoded from the codes against the truth
    and the render against that image; the first matches the store's raw image decoded the
    same way, and the three distances obey the triangle inequality (all three images are compared
    with the same mask and exposure)."""
    from srf import codec
    from srf.metrics import compare, exposure_of
    from srf.store import SrfStore

    recs = {r["case"]: r for r in tiny_records[0]}
    cap = recs["captured"]
    assert all("codes_vs_truth" not in r for n, r in recs.items() if n != "captured")
    cv, rv = cap["codes_vs_truth"], cap["render_vs_codes"]
    assert set(cv) == set(rv) == {"psnr_db", "ssim", "flip"}
    st = SrfStore.open(tiny_store)
    v, j = cap["camera"]["view"], cap["lights"][0]["acquisition_light"]
    rgb = st.rig.light_rgb[v, j].astype(np.float32)
    raw = st.images(v)[j].astype(np.float32) * rgb  # the stage renders exactly this (same spp)
    dec = codec.decode_view(st.code(v))[j] * rgb
    mask = st.mask(v).astype(np.float32)
    k = exposure_of(raw, mask)
    assert compare(raw, dec, mask, k=k).psnr_db == pytest.approx(cv["psnr_db"], abs=0.5)
    rms = {n: 10.0 ** (-p / 20.0) for n, p in
           (("all", cap["psnr_db"]), ("codec", cv["psnr_db"]), ("render", rv["psnr_db"]))}
    assert abs(rms["codec"] - rms["render"]) - 1e-9 <= rms["all"] <= rms["codec"] + rms["render"] + 1e-9


def test_captured_case_of_a_near_capture_is_its_lamp(near_store):
    """On a capture lit by near point lights the captured case is an acquisition image: its
    lamp (a point light at the acquisition light's position), not a directional light along
    its direction (a novel light there: the codes then scored 14.5 dB against the truth, and
    the render 15.5 dB against them). The codes reproduce the stage's image to the codec's
    accuracy, and the render the codes (look-ups at pixels)."""
    from srf.store import SrfStore

    rec = run_static_suite(near_store, cases=["captured"])[0]
    st = SrfStore.open(near_store)
    li = rec["lights"][0]
    assert li["kind"] == "point"
    np.testing.assert_allclose(li["position"], st.rig.light_pos[rec["camera"]["view"], li["acquisition_light"]])
    assert rec["codes_vs_truth"]["psnr_db"] > 24.0
    # 41.96 dB on the doll before its arms hung further out; since, 30.79: at 64 px a few pixels
    # of the gap between the arm and the dress are sampled by no camera (pixels_unsampled)
    assert rec["render_vs_codes"]["psnr_db"] > 29.0
    assert rec["psnr_db"] > 24.0


def test_cli_light_prior_reaches_the_suite(tiny_store, tmp_path):
    """`srf eval --light-prior none|cosine` renders the suite with that prior (the two differ on
    a new light, not on an acquisition light); a bad value is one line and exit 2."""
    from typer.testing import CliRunner

    from srf.cli import app

    got = {}
    for prior in ("none", "cosine"):
        out = tmp_path / f"{prior}.json"
        res = CliRunner().invoke(app, ["eval", str(tiny_store), "--suite", "static", "--case", "captured",
                                       "--case", "novel_light", "--light-prior", prior, "--json", str(out)])
        assert res.exit_code == 0, res.output
        recs = {r["case"]: r for r in json.loads(out.read_text())["records"]}
        assert recs["novel_light"]["options"]["light_prior"] == prior
        got[prior] = recs
    assert got["none"]["captured"]["psnr_db"] == pytest.approx(got["cosine"]["captured"]["psnr_db"], abs=1e-6)
    assert abs(got["none"]["novel_light"]["psnr_db"] - got["cosine"]["novel_light"]["psnr_db"]) > 0.1
    res = CliRunner().invoke(app, ["eval", str(tiny_store), "--suite", "static", "--light-prior", "quadratic"])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1 and "light_prior" in res.output
