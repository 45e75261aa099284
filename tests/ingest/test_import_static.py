"""An imported capture of a stage scene scores like the scene acquired directly: every case of
``srf eval --suite static`` within 0.5 dB, for each layout (the captured case within the loss
of the export's second encoding, its render reproducing its codes within 3 dB of the direct's). The captures are exports of the
session's tiny stores (the openillumination one written by its test's writer), imported with the
scene named (``--scene``: the stage's truth, box, turntable layout and samples per pixel)."""

from __future__ import annotations

import pytest

from srf.build import build
from srf.eval.static import run_static_suite
from srf.render import RenderOptions
from srf.export import export_store
from srf.ingest.pipeline import import_capture
from srf.store import SrfStore
from tests.ingest.test_openillumination import write_openillumination

#: the issue's bound on each case
TOL_DB = 0.5


#: what the second encoding of an export may cost the captured case's codes against the truth
#: (the import encodes images that are decoded codes: their error energy about doubles, 3 dB;
#: measured 3.6 to 4.0 dB on the tiny doll since its arms hang further out, 2.6 to 3.0 before)
SECOND_ENCODING_DB = 4.5


def _suite(path) -> dict[str, float]:
    # linear light blending: the comparison is of the imported data. The cosine prior's gain
    # follows each hull's normals, and the import's hull is carved from its own 8-bit masks: on
    # the tiny doll the diligent-mv import then scores novel_light +1.11 dB and novel_both
    # +0.95 dB above the direct acquisition (the folder and nerf imports stay within 0.5 dB)
    out = {}
    for r in run_static_suite(path, env_gt_lights=512, options=RenderOptions(light_prior="none")):
        out[r["case"]] = r["psnr_db"]
        if r["case"] == "captured":
            out["codes_vs_truth"] = r["codes_vs_truth"]["psnr_db"]
            out["render_vs_codes"] = r["render_vs_codes"]["psnr_db"]
    return out


@pytest.fixture(scope="module")
def direct(tiny_store, near_store):
    return {"tiny": _suite(tiny_store), "near": _suite(near_store)}


@pytest.mark.parametrize("layout, source", [
    ("folder", "tiny"), ("diligent-mv", "tiny"), ("nerf", "near"), ("openillumination", "near"),
])
def test_import_scores_like_the_direct_acquisition(direct, tiny_store, near_store, tmp_path, layout, source):
    src = {"tiny": tiny_store, "near": near_store}[source]
    if layout == "openillumination":
        # 16-bit linear images and masks: the conventions alone (8-bit JPEGs: test_openillumination)
        cap = write_openillumination(src, tmp_path, exposure=1.0, images="png16")
    else:
        cap = tmp_path / "cap"
        export_store(src, cap, layout, image_type="png16" if layout == "diligent-mv" else "exr")
    # srf's folder exports record the scene themselves
    res = import_capture(cap, tmp_path / "imp.srf", scene=None if layout == "folder" else "doll")
    a = SrfStore.open(src, require=("impostor",))
    imp = SrfStore.open(res.path, require=("codes",)).attrs["import"]
    assert imp["scene"] == "doll" and imp["stage_preset"] == "tiny"
    build(str(res.path), spacing_px=a.settings["surfel_spacing_px"], hull_resolution=a.settings["hull_resolution"])
    got, ref = _suite(res.path), direct[source]
    assert got.keys() == ref.keys()
    off = {case: round(got[case] - ref[case], 3) for case in ref}
    # the captured case reproduces the codes (look-ups at pixels), so it scores what the
    # codes score: those of the import are a second encoding; its render reproduces them
    # as the direct acquisition's render reproduces its own
    assert -SECOND_ENCODING_DB < off.pop("codes_vs_truth") < TOL_DB, off
    assert -SECOND_ENCODING_DB < off.pop("captured") < TOL_DB, off
    # at 40 dB and above a few silhouette pixels of a hull carved from other (8-bit) masks
    # move the figure by dB: the import's render must reproduce its codes, not to 0.5 dB
    off.pop("render_vs_codes")
    assert got["render_vs_codes"] > ref["render_vs_codes"] - 3.0, (got, ref)
    assert all(abs(d) < TOL_DB for d in off.values()), off


def test_scene_needs_the_stage_frame(near_store, tmp_path):
    """--scene on a capture in other units is refused (its truth would lie in another frame);
    a subset of the views matches no preset, so the suite says what it misses."""
    import json

    from srf.errors import InputError, StoreError

    cap = tmp_path / "cap"
    export_store(near_store, cap, "nerf")
    p = cap / "transforms_train.json"
    doc = json.loads(p.read_text())
    for fr in doc["frames"]:  # millimetres: the lights 1000 times as far, 1e6 times as bright
        fr["transform_matrix"] = [row[:3] + [1000.0 * row[3]] for row in fr["transform_matrix"][:3]] + [[0, 0, 0, 1]]
        fr["pl_pos"] = [1000.0 * x for x in fr["pl_pos"]]
        fr["pl_intensity"] = [1e6 * x for x in fr["pl_intensity"]]
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="not in the stage's frame") as e:
        import_capture(cap, tmp_path / "mm.srf", scene="doll")
    assert "\n" not in str(e.value) and not (tmp_path / "mm.srf").exists()
    with pytest.raises(InputError, match="not a builtin scene"):
        import_capture(cap, tmp_path / "x.srf", scene="teapot")
    res = import_capture(cap, tmp_path / "mm2.srf")  # without --scene it imports
    assert SrfStore.open(res.path, require=("codes",)).attrs["scene"]["builtin"] is False
    export_store(near_store, tmp_path / "sub", "nerf", views="0:24:2")
    res = import_capture(tmp_path / "sub", tmp_path / "sub.srf", scene="doll")
    assert SrfStore.open(res.path, require=("codes",)).attrs["import"]["stage_preset"] is None
    build(str(res.path))
    with pytest.raises((InputError, StoreError), match="turntable"):
        run_static_suite(res.path)
