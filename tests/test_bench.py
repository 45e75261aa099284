"""`srf bench` produces every figure it documents (speed is measured, never asserted)."""

import json

import numpy as np
from typer.testing import CliRunner

from srf.bench import cache_dir, format_report, run_bench, store_name
from srf.cli import app

KEYS = ("frame_ms_median", "stages_ms", "compile_s", "numba_compile_s", "numba_compiles", "peak_rss_mb", "cache_budget_mb",
        "bytes_read_sorted", "bytes_read_naive", "surfels", "views", "lights")


def test_run_bench_reports_every_figure(tiny_store):
    from srf.render.cache import ChunkCache
    from srf.render.source import CodeChunkSource
    from srf.store import SrfStore

    src = CodeChunkSource(SrfStore.open(tiny_store))
    largest = ChunkCache(src.geometry, None, widths=src.row_widths()).largest
    r = run_bench(tiny_store, frames=2, size=(48, 48), cache_mb=3 * largest / 2**20)
    for k in KEYS:
        assert k in r, k
    for key in ("", "_unbounded"):
        assert r["frames"] == 2 and len(r["frame_ms_all" + key]) == 2
        assert r["frame_ms_p10" + key] <= r["frame_ms_median" + key] <= r["frame_ms_p90" + key]
        assert set(r["stages_ms" + key]) >= {"ms_deform", "ms_camera_weights", "ms_light_weights", "ms_ops",
                                             "ms_execute", "ms_splat"}
        assert all(np.isfinite(v) for v in r["stages_ms" + key].values())
    # a cache of three of the tiny store's largest slots: the cold frame reads, and so does the
    # orbit at that budget (its frames need more chunks than it holds); the unbounded orbit only hits
    assert r["bytes_read_sorted"] > 0 and r["bytes_read_naive"] >= r["bytes_read_sorted"]
    assert r["warm_chunk_reads"] > 0 and r["warm_cache_hit_rate"] < 1.0
    assert r["warm_unbounded_chunk_reads"] == 0 and r["warm_unbounded_cache_hit_rate"] == 1.0
    # the roofline figures: a bandwidth, and the modelled traffic of stages that ran
    assert 0.1 < r["memory_gbs"] < 1e4 and r["mean_rank_rows"] >= 1
    for key in ("", "_unbounded"):
        t = r["traffic" + key]
        assert t["execute"]["mb"] > 0 and t["execute"]["gbs"] > 0 and t["execute"]["gmadds_per_s"] > 0
    assert r["traffic"]["read"]["mb"] > 0 and r["traffic_unbounded"]["read"]["mb"] == 0
    json.dumps(r)
    assert "memory bandwidth" in format_report(r)


def test_compile_timer_counts_real_compilations_only():
    import numba

    from srf.bench import _CompileTimer

    @numba.njit
    def inner(x):
        return x + 1.0

    @numba.njit
    def outer(x):
        return inner(x) * 2.0

    with _CompileTimer() as ct:
        assert outer(1.0) == 4.0
    assert ct.count == 1 and ct.seconds > 0  # inner compiled inside outer's event
    with _CompileTimer() as ct2:
        outer(2.0)  # compiled already: no event
    assert ct2.count == 0 and ct2.seconds == 0.0


def test_stream_triad_twins():
    from srf._kernels.stream import triad, triad_ref

    rng = np.random.default_rng(3)
    b, c = rng.normal(size=1001), rng.normal(size=1001)
    a1, a2 = np.zeros(1001), np.zeros(1001)
    triad(a1, b, c, 2.5)
    triad_ref(a2, b, c, 2.5)
    np.testing.assert_allclose(a1, a2, rtol=1e-15)
    np.testing.assert_allclose(a1, b + 2.5 * c)


def test_bench_views_subset_and_cli(tiny_store, tmp_path):
    out = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--store", str(tiny_store), "--frames", "1", "--size",
                                   "32x32", "--views", "8", "--json", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["views"] == 8 and d["store_views"] == 24
    # the scaling table in output pixels
    res = CliRunner().invoke(app, ["bench", "--store", str(tiny_store), "--frames", "1", "--size", "32x32",
                                   "--no-cold", "--pixel-sizes", "16,32", "--json", str(out)])
    assert res.exit_code == 0, res.output
    rows = json.loads(out.read_text())["pixel_scaling"]
    assert [x["size"] for x in rows] == [16, 32] and rows[0]["pixels_shaded"] < rows[1]["pixels_shaded"]
    assert "16x16" in res.output
    res = CliRunner().invoke(app, ["bench", "--store", str(tiny_store), "--pixel-sizes", "16,big"])
    assert res.exit_code == 2 and "pixel-sizes" in res.output
    res = CliRunner().invoke(app, ["bench", "--store", str(tiny_store), "--cache-mb", "0"])
    assert res.exit_code == 2 and "cache-mb" in res.output


def test_cached_store_name_follows_the_format(monkeypatch, tmp_path):
    import srf.store

    monkeypatch.setenv("SRF_CACHE_DIR", str(tmp_path))
    assert cache_dir() == tmp_path
    a = store_name("doll", "doll")
    monkeypatch.setattr(srf.store, "SRF_FORMAT", 99)
    b = store_name("doll", "doll")
    assert b != a
    # a new default codec target of the preset makes a new store too
    import dataclasses

    import srf.rig

    p = srf.rig.PRESETS["doll"]
    monkeypatch.setitem(srf.rig.PRESETS, "doll", dataclasses.replace(p, codec_psnr_db=45.0))
    assert store_name("doll", "doll") not in (a, b) and "45dB" in store_name("doll", "doll")


def test_bench_on_a_fresh_machine_acquires_its_store(monkeypatch, tmp_path):
    # nothing cached: `srf bench --preset tiny` acquires and builds the store through the same
    # code path as the doll preset (progress bars of both stages), then measures it
    monkeypatch.setenv("SRF_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "b.json"
    res = CliRunner().invoke(app, ["bench", "--preset", "tiny", "--frames", "1", "--size", "32x32",
                                   "--no-cold", "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert "Traceback" not in res.output and "warm frame" in res.output
    assert "also acquired and built the store" in res.output
    d = json.loads(out.read_text())
    assert d["preset"] == "tiny" and d["store"] == str(tmp_path / "cache" / store_name("doll", "tiny"))
    # the second run finds the cached store
    res = CliRunner().invoke(app, ["bench", "--preset", "tiny", "--frames", "1", "--size", "32x32",
                                   "--no-cold"])
    assert res.exit_code == 0, res.output
    assert "also acquired" not in res.output


def test_a_cached_store_in_the_former_surfel_order_gets_its_impostor_rebuilt(monkeypatch, tmp_path, tiny_store):
    # a store built before surfels were stored in Morton order (here: shuffled) has its impostor
    # rebuilt, in that order, the codes kept
    import shutil

    import zarr

    from srf.bench import ensure_store
    from srf.impostor.surfels import in_spatial_order
    from srf.store import SrfStore

    monkeypatch.setenv("SRF_CACHE_DIR", str(tmp_path))
    path = tmp_path / store_name("doll", "tiny")
    shutil.copytree(tiny_store, path)
    s = SrfStore.open(path)
    p0 = s.read("impostor/p0")
    spacing = float(s.group["impostor"].attrs["spacing"])
    assert in_spatial_order(p0, spacing)
    g = zarr.open_group(str(path), mode="r+")
    perm = np.random.default_rng(0).permutation(len(p0))
    for name in ("p0", "u0", "v0", "r0", "vis"):
        g[f"impostor/{name}"][:] = g[f"impostor/{name}"][:][perm]
    assert not in_spatial_order(SrfStore.open(path).read("impostor/p0"), spacing)
    codes_before = SrfStore.open(path).stage("codes")
    ensure_store("doll", "tiny")
    s = SrfStore.open(path, require=("acquire", "codes", "impostor"))
    q0 = s.read("impostor/p0")
    assert in_spatial_order(q0, spacing) and len(q0) == len(p0)
    np.testing.assert_array_equal(np.sort(q0, axis=0), np.sort(p0, axis=0))  # the same surfels
    assert s.stage("codes") == codes_before
