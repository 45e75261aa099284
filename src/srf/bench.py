"""`srf bench`: frame time, stage times, memory and cache traffic with fixed settings.

Settings (documented in the README, changed only with the benchmark's version): the builtin
``doll`` scene at the ``doll`` preset (432 views x 60 lights x 512x512; generated once into the
cache directory, regenerated only when the store format or the code layout changes), output
512x512, five point lights in a ring above the object, the paper's sinusoidal warp (animated:
the phase advances with the frame), a camera orbiting the object over ``frames`` frames.

Figures:

- ``compile_s``: the first frame of the orbit by a renderer of its own with a 16 MB cache
  (Numba kernels compiled or loaded from the cache: the kernels a user's first frame needs;
  a tiny frame would compile the brute-force searches that small query counts use instead);
  ``numba_compile_s`` / ``numba_compiles``: the seconds and number of Numba compilations in
  the whole run (Numba's compile events, nested ones counted in their caller): with an empty
  Numba cache, the cold compile of everything the benchmark's frames use (some kernels, such as
  the parallel execution of large batches, compile only in the first full frame); 0 when
  everything loads from the cache;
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
- ``peak_rss_mb``: the process's peak resident memory (getrusage), against the budget + 1 GB;
- ``memory_gbs``: this machine's memory bandwidth, a STREAM triad (``srf._kernels.stream``) on
  all Numba threads, run in the same command; ``traffic*``: per frame, the bytes the read,
  decode and execute stages must move at least (a model: the chunks read, the slots written,
  every needed slot and fragment record touched once) over their time, in GB/s and as a
  fraction of ``memory_gbs`` (how far from the memory roofline each sits), with the execute
  stage's arithmetic (multiply-adds of its taps and light sums at the resident chunks' mean
  row widths, light sums counted before their reuse: an upper bound);
- ``pixel_scaling`` (``pixel_sizes``): the orbit's medians at other output sizes (256 to 1024).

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
    """The cached store's name: it changes with the store format, the code layout and the
    preset's codec target, so a change of any regenerates it."""
    from srf.codec import LAYOUT
    from srf.rig import get_preset
    from srf.settings import AcquireSettings
    from srf.store import SRF_FORMAT

    db = AcquireSettings.from_preset(get_preset(preset)).target_psnr_db
    return f"{scene}-{preset}-f{SRF_FORMAT}-{LAYOUT}-{db:g}dB.srf"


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
    if (s.stage("impostor") or {}).get("complete"):
        from srf.impostor.surfels import in_spatial_order

        if not in_spatial_order(s.read("impostor/p0"), float(s.group["impostor"].attrs["spacing"])):
            # an impostor from before surfels were stored along a space-filling curve renders
            # slower than a new one: rebuilt, the same surfels in that order
            SrfStore.open(path, mode="r+").clear_stage("impostor")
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
           "ms_gbuffer", "ms_execute", "ms_read", "ms_decode", "ms_splat")


class _CompileTimer:
    """Seconds and count of Numba's compilations while installed (outermost events only: a
    kernel's callees compile inside its own event)."""

    def __init__(self):
        from numba.core import event

        timer = self

        class _Listener(event.Listener):
            def on_start(self, ev):
                if timer.depth == 0:
                    timer.t0 = time.perf_counter()
                timer.depth += 1

            def on_end(self, ev):
                timer.depth -= 1
                if timer.depth == 0:
                    timer.seconds += time.perf_counter() - timer.t0
                    timer.count += 1

        self.depth, self.seconds, self.count, self.t0 = 0, 0.0, 0, 0.0
        self._listener = _Listener()
        self._event = event

    def __enter__(self):
        self._event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc):
        self._event.unregister("numba:compile", self._listener)
        return False


def run_bench(store_path, frames: int = 8, size: tuple[int, int] = (512, 512), cache_mb: float | None = None,
              views: tuple[int, ...] | None = None, cold: bool = True, progress=None,
              shade_at: str | None = None) -> dict:
    """Run the benchmark on the store at ``store_path``; returns the figures (JSON-ready).

    frames >= 1 frames of the orbit; size (W, H); cache_mb the cold runs' budget; views: blend
    over these acquisition views only (the scaling table); shade_at: where the field is looked
    up (``RenderOptions.shade_at``; None: the default). ``progress(what, done, total)``.
    """
    with _CompileTimer() as ct:
        out = _run_bench(store_path, frames, size, cache_mb, views, cold, progress, shade_at)
    out["numba_compile_s"], out["numba_compiles"] = ct.seconds, ct.count
    return out


def _run_bench(store_path, frames, size, cache_mb, views, cold, progress, shade_at) -> dict:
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

    # compile (or load from Numba's cache) every kernel of the frame path: the first frame
    t0 = time.perf_counter()
    r_small = Renderer(store, RenderOptions(cache_mb=16, views=views, shade_at=shade_at))
    r_small.render(cams[0], lights, deformed=r_small.deform(warp, 0.0))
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
        out[f"frame_stats{key}"] = {k: v for k, v in last.items() if isinstance(v, (int, float, str))}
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
    out["mean_rank_rows"], out["mean_rank_max"] = _mean_ranks(rw.cache)
    out["peak_rss_mb"] = _rss_mb()
    del rw
    out["memory_gbs"] = memory_bandwidth_gbs()
    for key in ("", "_unbounded"):
        out["traffic" + key] = _traffic(out, key, geom)
    return out


def memory_bandwidth_gbs(n: int = 1 << 24, repeats: int = 5) -> float:
    """The best of ``repeats`` STREAM triads over (n,) float64 arrays (3 x 128 MB by default),
    in GB/s (1e9 bytes), on all Numba threads."""
    from srf._kernels.stream import triad

    a, b, c = np.zeros(n), np.ones(n), np.full(n, 2.0)
    triad(a, b, c, 3.0)  # compile or load, and map the pages
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        triad(a, b, c, 3.0)
        best = min(best, time.perf_counter() - t0)
    return 24.0 * n / best / 1e9


def _mean_ranks(cache) -> tuple[float, float]:
    """Means over the resident chunks of K0 + K1 + K2 and of max(K0, K1, K2), their row widths:
    the coefficients an execution tap multiplies, and a light sum's basis row, at most."""
    w = cache.widths[cache.resident_chunks()]
    w = w[w.sum(axis=1) > 0]
    if not len(w):
        return 0.0, 0.0
    return float(w.sum(axis=1).mean()), float(w.max(axis=1).mean())


# bytes of one fragment's records the execution reads and writes: position, slot, op, chunk,
# mask, the op's x, y and entry group, num (3 f8) and den (f8)
_FRAGMENT_BYTES = 8 + 4 + 4 + 4 + 1 + 8 + 8 + 32


def _traffic(out: dict, key: str, geom) -> dict:
    """The traffic model of the read, decode and execute stages of the orbit's median frame."""
    st = out["stages_ms" + key]
    last = out["frame_stats" + key]
    reads = last.get("chunk_reads", 0)
    bw = out["memory_gbs"]
    exec_ms = max(st["ms_execute"] - st.get("ms_read", 0.0) - st.get("ms_decode", 0.0), 1e-6)
    stages = {
        "read": (reads * geom.chunk_bytes, st.get("ms_read", 0.0)),
        "decode": (reads * geom.chunk_bytes + last.get("loaded_bytes", 0), st.get("ms_decode", 0.0)),
        "execute": (last.get("needed_bytes", 0) + last.get("fragments", 0) * _FRAGMENT_BYTES, exec_ms),
    }
    res = {}
    for name, (nbytes, ms) in stages.items():
        gbs = nbytes / (ms * 1e6) if ms > 0 else 0.0
        res[name] = {"mb": nbytes / 2**20, "ms": ms, "gbs": gbs, "of_memory_bandwidth": gbs / bw}
    # taps: a row of every colour (mean widths sum) per channel; light sums: a basis row of
    # the widest colour row per light entry and channel, counted before their reuse
    kc = out["mean_rank_max"]
    madds = 3.0 * last.get("taps", 0) * out["mean_rank_rows"] + 3.0 * last.get("light_terms", 0) * kc
    res["execute"]["gmadds_per_s"] = madds / (exec_ms * 1e6)
    res["execute"]["madds_per_byte"] = madds / max(stages["execute"][0], 1)
    return res


def run_pixel_scaling(store_path, sizes=(256, 512, 1024), **kw) -> list[dict]:
    """The orbit at each output size (square), at the budget and unbounded: a row per size
    with its medians and the pixels shaded (``run_bench``'s keyword arguments, without cold
    runs)."""
    rows = []
    for n in sizes:
        r = run_bench(store_path, size=(n, n), cold=False, **kw)
        rows.append({"size": n, "frame_ms_median": r["frame_ms_median"],
                     "frame_ms_median_unbounded": r["frame_ms_median_unbounded"],
                     "pixels_shaded": r["frame_stats_unbounded"].get("pixels_shaded", 0),
                     "stages_ms_unbounded": r["stages_ms_unbounded"]})
    return rows


def format_report(r: dict) -> str:
    """A readable summary of :func:`run_bench`'s figures."""
    mb = 2.0**20
    lines = [
        f"store {r['store']}: {r['surfels']:,} surfels, {r['views']} views x {r['lights']} lights, "
        f"codes {r['codes_mb']:.0f} MB uncompressed",
        f"output {r['size'][0]}x{r['size'][1]}, {r['point_lights']} point lights, warp {r['warp']}, "
        f"look-ups at {r.get('shade_at', 'surfel')}s, {r['frames']} orbit frames; {r['machine']['cpu']} ({r['machine']['cores']} cores)",
        f"first frame (kernels compiled or loaded): {r['compile_s']:.2f} s; Numba compiled {r.get('numba_compiles', 0)} "
        f"kernels in {r.get('numba_compile_s', 0.0):.1f} s during the run (0 with a warm Numba cache)",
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
    if "memory_gbs" in r:
        lines.append(f"memory bandwidth (STREAM triad, {r['machine']['numba_threads']} threads): "
                     f"{r['memory_gbs']:.1f} GB/s; modelled traffic of the median frame "
                     f"(coefficients per tap {r['mean_rank_rows']:.1f}, per light-sum row {r['mean_rank_max']:.1f}):")
        for key, what in (("", f"at {r['cache_budget_mb']:.0f} MB"), ("_unbounded", "unbounded")):
            t = r["traffic" + key]
            lines.append(f"  {what}: " + ", ".join(
                f"{n} {v['mb']:.0f} MB in {v['ms']:.0f} ms ({v['gbs']:.1f} GB/s, "
                f"{100 * v['of_memory_bandwidth']:.0f} %)" for n, v in t.items())
                + f"; execute {t['execute']['gmadds_per_s']:.2f} G multiply-adds/s")
    if r.get("pixel_scaling"):
        rows = r["pixel_scaling"]
        base = next((x for x in rows if x["size"] == 512), rows[0])
        lines.append("output pixels: size, pixels shaded, median at the budget / unbounded (x the "
                     f"{base['size']} figure)")
        for x in rows:
            lines.append(f"  {x['size']}x{x['size']}: {x['pixels_shaded']:,} px, {x['frame_ms_median']:.0f} ms "
                         f"({x['frame_ms_median'] / base['frame_ms_median']:.2f}x) / "
                         f"{x['frame_ms_median_unbounded']:.0f} ms "
                         f"({x['frame_ms_median_unbounded'] / base['frame_ms_median_unbounded']:.2f}x)")
    if r.get("store_made_in_this_run"):
        lines.append("  (this run also acquired and built the store, which the peak memory figures include: "
                     "rerun srf bench for the benchmark's own)")
    return "\n".join(lines)
