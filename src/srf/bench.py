"""`srf bench`: frame time, stage times, memory and cache traffic with fixed settings.

Settings (documented in the README, changed only with the benchmark's version): the builtin
``doll`` scene at the ``doll`` preset (432 views x 60 lights x 512x512; generated once into the
cache directory, regenerated only when the store format or the code layout changes), output
512x512, five point lights in a ring above the object, the paper's sinusoidal warp (animated:
the phase advances with the frame), a camera orbiting the object over ``frames`` frames.

Figures:

- ``compile_s``: the first, tiny render (Numba kernels compiled or loaded from the cache);
- ``frame_ms_median``: the orbit at the ``cache_mb`` budget (the renderer's default 256 MB
  unless given) after a warm-up pass over it: what a user's animation gets; median and spread
  (10th, 90th percentiles) of the frame time (deformation + render), the median of each stage
  (without the naive order's simulated cache traffic, a statistic of the cold runs);
- ``frame_ms_median_unbounded``: the same with a cache large enough for every chunk the orbit
  needs (``warm_cache_mb``), every look-up a hit;
- cold frame: a fresh renderer with a ``cache_mb`` budget renders the orbit's first frame (and
  then the whole orbit): its time, chunk reads and bytes read, beside the bytes the naive
  (unsorted) order would read from the same cache state. The renderer's setup (opening the
  store, reserving the cache's memory) is timed apart (``cold_setup_ms``). Chunks come from
  the store's files through the OS page cache as it stands: after the first run the doll
  store's 190 MB are there; a first run after a reboot adds the disk's time;
- ``peak_rss_mb``: the process's peak resident memory (getrusage), against the budget + 1 GB.

Speed is measured, never asserted (tests run :func:`run_bench` on a small store only to check
that it produces every figure).
"""

from __future__ import annotations

import os
import platform
import resource
import time
from pathlib import Path

import numpy as np

from srf.errors import InputError

BENCH_VERSION = 2
LIGHTS = 5
WARP = "sinusoid:speed=0.5"


def cache_dir() -> Path:
    """Where generated benchmark stores live: $SRF_CACHE_DIR, else ~/.cache/srf/bench."""
    return Path(os.environ.get("SRF_CACHE_DIR") or Path.home() / ".cache" / "srf" / "bench")


def store_name(scene: str, preset: str) -> str:
    """The cached store's name: it changes with the store format and the code layout, so a
    format change regenerates it."""
    from srf.codec import LAYOUT
    from srf.store import SRF_FORMAT

    return f"{scene}-{preset}-f{SRF_FORMAT}-{LAYOUT}.srf"


def ensure_store(scene: str = "doll", preset: str = "doll", progress=None) -> Path:
    """The cached benchmark store, acquired and built on first use (the doll preset: about 50
    minutes on 2 cores; the acquisition resumes if interrupted). ``progress(what, done,
    total)`` follows both stages."""
    from srf.acquire import acquire
    from srf.build import build
    from srf.store import SrfStore

    path = cache_dir() / store_name(scene, preset)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        # acquire reports (done, total); build and this function (what, done, total)
        step = None if progress is None else (lambda d, t: progress(f"acquire {scene}/{preset}", d, t))
        acquire(path, scene=scene, preset=preset, progress=step)
    s = SrfStore.open(path, require=("acquire",))
    if not all((s.stage(n) or {}).get("complete") for n in ("codes", "impostor")):
        build(str(path), progress=progress)
    return path


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _lights(center, radius):
    from srf.render.lights import PointLight

    out = []
    for i in range(LIGHTS):
        a = 2 * np.pi * i / LIGHTS
        pos = np.asarray(center) + radius * np.array([np.cos(a), np.sin(a), 0.7])
        rgb = 0.6 + 0.4 * np.array([np.cos(a), np.cos(a + 2.1), np.cos(a + 4.2)])
        out.append(PointLight(pos, rgb * radius * radius))
    return out


def _machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numba

    return {"cpu": cpu, "cores": os.cpu_count(), "numba_threads": numba.get_num_threads(),
            "python": platform.python_version()}


_STAGES = ("ms_deform", "ms_cull", "ms_lookup", "ms_camera_weights", "ms_light_weights", "ms_ops",
           "ms_gbuffer", "ms_execute", "ms_splat")


def run_bench(store_path, frames: int = 8, size: tuple[int, int] = (512, 512), cache_mb: float | None = None,
              views: tuple[int, ...] | None = None, cold: bool = True, progress=None,
              shade_at: str | None = None) -> dict:
    """Run the benchmark on the store at ``store_path``; returns the figures (JSON-ready).

    frames >= 1 frames of the orbit; size (W, H); cache_mb the cold runs' budget; views: blend
    over these acquisition views only (the scaling table); shade_at: where the field is looked
    up (``RenderOptions.shade_at``; None: the default). ``progress(what, done, total)``.
    """
    from srf import warps
    from srf.render import Renderer, RenderOptions
    from srf.render.source import CodeChunkSource
    from srf.rig import Camera
    from srf.store import SrfStore

    if frames < 1:
        raise InputError(f"frames must be at least 1, got {frames}")
    if cache_mb is None:  # the renderer's default budget
        cache_mb = RenderOptions().cache_mb
    if shade_at is None:
        shade_at = RenderOptions().shade_at
    RenderOptions(shade_at=shade_at)  # an unknown value: InputError before any work
    store = SrfStore.open(store_path, require=("acquire", "codes", "impostor"))
    tt = (store.rig.meta or {}).get("turntable", {})
    dist, fov = float(tt.get("distance", 3.2)), float(tt.get("fov_deg", 32.0))
    W, H = size
    cams = [Camera.orbit(30.0 + 360.0 * i / frames, 20.0, dist, fov, W, H) for i in range(frames)]
    lights = _lights((0.0, 0.0, 0.0), 2.5)
    warp = warps.parse_warp(WARP)
    fps = 24.0

    geom = CodeChunkSource(store).geometry
    # the code arrays as read (int8 coefficients and bases, ...), before any compression on disk
    codes_mb = geom.n_chunks * geom.chunk_bytes / 2**20

    def frame(r, i):
        t0 = time.perf_counter()
        d = r.deform(warp, i / fps)
        t1 = time.perf_counter()
        f = r.render(cams[i], lights, deformed=d)
        f.stats["ms_deform"] = 1e3 * (t1 - t0)
        f.stats["ms_frame"] = 1e3 * (time.perf_counter() - t0)
        return f.stats

    # compile (or load from Numba's cache) every kernel of the frame path on a tiny frame
    t0 = time.perf_counter()
    r_small = Renderer(store, RenderOptions(cache_mb=16, views=views, shade_at=shade_at))
    tiny = Camera.orbit(30.0, 20.0, dist, fov, 16, 16)
    r_small.render(tiny, lights, deformed=r_small.deform(warp, 0.0))
    compile_s = time.perf_counter() - t0
    del r_small

    out: dict = {"bench_version": BENCH_VERSION, "store": str(store_path),
                 "scene": (store.attrs.get("scene") or {}).get("name"), "preset": store.attrs.get("preset"),
                 "surfels": store.n_surfels, "views": store.n_views if views is None else len(views),
                 "store_views": store.n_views, "lights": store.n_lights, "size": [W, H],
                 "frames": frames, "point_lights": LIGHTS, "warp": WARP, "shade_at": shade_at, "compile_s": compile_s,
                 "codes_mb": codes_mb, "cache_budget_mb": float(cache_mb), "machine": _machine()}

    if cold:
        # cold: a fresh renderer and an empty cache of the budget, the first frame, then the orbit
        t0 = time.perf_counter()
        rc = Renderer(store, RenderOptions(cache_mb=cache_mb, views=views, shade_at=shade_at))
        out["cold_setup_ms"] = 1e3 * (time.perf_counter() - t0)  # includes reserving the cache
        out["direct_reads"] = bool(getattr(rc.source, "direct", False))
        st = frame(rc, 0)
        out["cold_frame_ms"] = st["ms_frame"]
        out["cold_stages_ms"] = {k: st[k] for k in _STAGES if k in st}
        out["cold_chunk_reads"] = st["chunk_reads"]
        out["bytes_read_sorted"] = st["bytes_read"]
        out["bytes_read_naive"] = st["naive_bytes_read"]
        reads, naive = st["bytes_read"], st["naive_bytes_read"]
        hits = [st["cache_hits"]]
        for i in range(1, frames):
            s2 = frame(rc, i)
            reads += s2["bytes_read"]
            naive += s2["naive_bytes_read"]
            hits.append(s2["cache_hits"])
            if progress:
                progress("cold orbit", i + 1, frames)
        out["orbit_bytes_read_sorted"] = reads
        out["orbit_bytes_read_naive"] = naive
        out["naive_over_sorted"] = naive / reads if reads else None
        out["peak_rss_cold_mb"] = _rss_mb()
        out["rss_within_budget_plus_1gb"] = bool(out["peak_rss_cold_mb"] <= cache_mb + 1024)
        del rc

    def orbit(r, what):
        """A pass over the orbit that fills the cache as it can, then the measured pass."""
        for i in range(frames):
            frame(r, i)
            if progress:
                progress(f"{what} warm-up", i + 1, frames)
        per = []
        for i in range(frames):
            per.append(frame(r, i))
            if progress:
                progress(what, i + 1, frames)
        return per

    def figures(per, key):
        ms = np.array([p["ms_frame"] for p in per])
        out[f"frame_ms_median{key}"] = float(np.median(ms))
        out[f"frame_ms_p10{key}"], out[f"frame_ms_p90{key}"] = (float(x) for x in np.percentile(ms, [10, 90]))
        out[f"frame_ms_all{key}"] = [float(x) for x in ms]
        out[f"stages_ms{key}"] = {k: float(np.median([p.get(k, 0.0) for p in per])) for k in _STAGES}
        last = per[-1]
        pre = "warm" + key
        for k in ("surfels_active", "shading_ops", "merged_ops", "chunks_needed", "chunk_reads", "cache_hits"):
            out[f"{pre}_{k}"] = int(last.get(k, 0))
        total = last.get("chunk_reads", 0) + last.get("cache_hits", 0)
        out[f"{pre}_cache_hit_rate"] = float(last.get("cache_hits", 0) / total) if total else None

    # the orbit at the budget a user renders with (cache_mb; the default 256 MB): frames read
    # what the cache cannot keep from the last pass
    rb = Renderer(store, RenderOptions(cache_mb=cache_mb, views=views, naive_stats=False, shade_at=shade_at))
    figures(orbit(rb, "orbit"), "")
    del rb
    # and with an unbounded cache (it grows to what the orbit touches): every chunk resident
    # (the naive order's traffic is a what-if statistic of the cold runs, not simulated here)
    rw = Renderer(store, RenderOptions(cache_mb=float("inf"), views=views, naive_stats=False, shade_at=shade_at))
    figures(orbit(rw, "unbounded orbit"), "_unbounded")
    out["warm_cache_mb"] = rw.cache.nbytes / 2**20
    out["peak_rss_mb"] = _rss_mb()
    return out


def format_report(r: dict) -> str:
    """A readable summary of :func:`run_bench`'s figures."""
    mb = 2.0**20
    lines = [
        f"store {r['store']}: {r['surfels']:,} surfels, {r['views']} views x {r['lights']} lights, "
        f"codes {r['codes_mb']:.0f} MB uncompressed",
        f"output {r['size'][0]}x{r['size'][1]}, {r['point_lights']} point lights, warp {r['warp']}, "
        f"look-ups at {r.get('shade_at', 'surfel')}s, {r['frames']} orbit frames; {r['machine']['cpu']} ({r['machine']['cores']} cores)",
        f"compile (first tiny frame): {r['compile_s']:.2f} s",
        f"orbit frame at the {r['cache_budget_mb']:.0f} MB cache budget: median {r['frame_ms_median']:.0f} ms "
        f"(p10 {r['frame_ms_p10']:.0f}, p90 {r['frame_ms_p90']:.0f}); cache hit rate "
        f"{100 * (r['warm_cache_hit_rate'] or 0):.1f} %, {r['warm_chunk_reads']} chunk reads in its last frame",
        "  stages (median ms): " + ", ".join(f"{k[3:]} {v:.0f}" for k, v in r["stages_ms"].items()),
        f"warm frame, unbounded cache ({r['warm_cache_mb']:.0f} MB): median {r['frame_ms_median_unbounded']:.0f} ms "
        f"(p10 {r['frame_ms_p10_unbounded']:.0f}, p90 {r['frame_ms_p90_unbounded']:.0f})",
        "  stages (median ms): " + ", ".join(f"{k[3:]} {v:.0f}" for k, v in r["stages_ms_unbounded"].items()),
    ]
    if "cold_frame_ms" in r:
        lines += [
            f"cold frame ({r['cache_budget_mb']:.0f} MB cache, chunks read "
            f"{'directly' if r.get('direct_reads') else 'through zarr'}): {r['cold_frame_ms']:.0f} ms "
            f"(renderer setup {r.get('cold_setup_ms', 0):.0f} ms before it), "
            f"{r['cold_chunk_reads']} chunk reads, {r['bytes_read_sorted'] / mb:.1f} MB read "
            f"(naive order {r['bytes_read_naive'] / mb:.1f} MB)",
            "  stages (ms): " + ", ".join(f"{k[3:]} {v:.0f}" for k, v in r["cold_stages_ms"].items()),
            f"orbit at {r['cache_budget_mb']:.0f} MB: sorted {r['orbit_bytes_read_sorted'] / mb:.1f} MB, "
            f"naive {r['orbit_bytes_read_naive'] / mb:.1f} MB"
            + (f" ({r['naive_over_sorted']:.1f}x)" if r.get("naive_over_sorted") else ""),
        ]
    if "peak_rss_cold_mb" in r:
        ok = "within" if r["rss_within_budget_plus_1gb"] else "ABOVE"
        lines.append(f"peak resident memory after the cold orbit {r['peak_rss_cold_mb']:.0f} MB "
                     f"({ok} the {r['cache_budget_mb']:.0f} MB budget + 1 GB)")
    lines.append(f"peak resident memory {r['peak_rss_mb']:.0f} MB (warm cache {r['warm_cache_mb']:.0f} MB)")
    if r.get("store_made_in_this_run"):
        lines.append("  (this run also acquired and built the store, which the peak memory figures include: "
                     "rerun srf bench for the benchmark's own)")
    return "\n".join(lines)
