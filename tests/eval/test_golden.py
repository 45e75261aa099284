"""The static suite on the demo doll reproduces its recorded figures (a regression guard for
every stage of acquisition, build and rendering at once). Marked slow (about a minute): skip it
in a quick loop with ``pytest -m "not slow"``.

The figures in golden/static_demo.json are what ``srf eval out/demo/doll.srf --suite static``
prints; a change that moves them on purpose (a better codec, a new default) updates that file in
the same commit, with the before/after in its message."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from srf.eval.static import run_static_suite

GOLDEN = json.loads((Path(__file__).parent / "golden" / "static_demo.json").read_text())
# dB: the figures are deterministic on one machine (measured: bit-identical reruns); the margin
# covers floating-point differences between CPUs (SIMD widths in Embree and Numba's fastmath)
TOL_DB = 0.05


@pytest.mark.slow
def test_static_suite_on_the_demo_doll_reproduces_its_figures(demo_store):
    recs = {r["case"]: r for r in run_static_suite(demo_store)}
    assert set(recs) == set(GOLDEN["cases"])
    for case, want in GOLDEN["cases"].items():
        got = recs[case]
        assert abs(got["psnr_db"] - want["psnr_db"]) <= TOL_DB, (case, got["psnr_db"], want["psnr_db"])
        assert abs(got["ssim"] - want["ssim"]) <= 2e-3 and abs(got["flip"] - want["flip"]) <= 2e-3, case
        for sub in ("codes_vs_truth", "render_vs_codes"):
            if sub in want:
                assert abs(got[sub]["psnr_db"] - want[sub]) <= TOL_DB, (case, sub)
        if "mean_radiance_rel_diff" in want:
            assert abs(got["mean_radiance_rel_diff"] - want["mean_radiance_rel_diff"]) <= 5e-4
