"""Deferred, cache-coherent execution of shading operations (design §12, paper V-C).

:func:`execute`

1. **merges** the operations of one (surfel, camera, x, y) that differ only in the light into
   one operation with several light entries (the codec is linear in the light weights, so the
   light sum happens in code space before one decode; entries of the same light are summed);
2. splits each operation's bilinear footprint into **fragments**, one per store chunk (pixel
   tile of one view) its corners touch, and **sorts** the fragments by chunk (a counting sort);
3. runs the chunk accesses through a **cache** of decoded chunks with a fixed byte budget
   (:class:`srf.render.cache.ChunkCache`: slots sized by each chunk's ranks, first in first
   out): in sorted order every needed chunk is read once per frame, whatever the budget;
   misses are read in batches through a
   :class:`srf.render.source.ChunkSource` and decoded on load;
4. **executes** the fragments against resident chunks, then divides and **accumulates** into
   per-surfel radiance (float64, race-free); only then are surfels splatted
   (``srf.render.splat``).

Sampling (design §10, §12): R[c, j] is sampled bilinearly at continuous image coordinates
(pixel (i, j) has its center at (j + 0.5, i + 0.5)); the images are premultiplied by coverage m,
so an operation's value is ``sum_q b_q R_q / sum_q b_q m_q`` over its in-image corners q with
bilinear weights b (masked pixels drop out, the weights renormalize); an operation whose
coverage sum is at most ``min_coverage`` contributes nothing.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from srf._kernels import shading as _k
from srf.errors import InputError
from srf.render.cache import DEFAULT_CACHE_BYTES, ChunkCache
from srf.render.ops import MergedOps, ShadingOps
from srf.render.source import ChunkGeometry, ChunkSource

__all__ = ["MIN_COVERAGE", "ExecStats", "execute"]

#: An operation whose coverage-weighted bilinear sum (sum_q b_q m_q) is at most this is dropped.
MIN_COVERAGE = 1e-3
#: Most chunks one batch asks a source for (bounds a batch's staging memory).
MAX_BATCH_READS = 1024
# Below these sizes a batch runs on one thread: a parallel launch costs ~0.1 to 1 ms (more on a
# loaded machine), about the work of a few thousand fragments or a few chunk decodes.
_SERIAL_FRAGMENTS = 4096
_SERIAL_CHUNKS = 4

_POPCOUNT4 = np.array([bin(i).count("1") for i in range(16)], np.int64)


@dataclass
class ExecStats:
    """What one :func:`execute` did.

    ops: operations given; merged_ops: operations executed after merging (= ops unmerged);
    fragments: (operation, chunk) look-ups; taps: bilinear corners used; light_terms: light
    entries summed over the fragments (each a light sum's row, before reuse); empty_ops: executed
    operations with coverage <= min_coverage (contributed nothing); chunks_needed: distinct
    chunks touched; chunk_reads / bytes_read: chunks read from the source and their *stored*
    (uncompressed) size (``ChunkGeometry.chunk_bytes`` each); cache_hits: look-ups served by a
    resident chunk (fragments - chunk_reads); naive_*: the same for the unsorted, unmerged
    operation order with the same budget and starting cache (a simulation of the cache for
    order="sorted", the executed figures for order="naive"; -1 when not simulated);
    cache_resident: chunks resident after the frame; slot_bytes: the largest slot;
    needed_bytes / loaded_bytes: the slots of the chunks needed / loaded; batches:
    load-then-execute rounds; source_calls: the source's calls (zarr calls, or batches of
    direct reads); seconds: wall time, split into plan (merge, fragments, sort, cache
    simulation), read (source), decode, exec (fragments) and reduce.
    """

    ops: int = 0
    merged_ops: int = 0
    fragments: int = 0
    taps: int = 0
    light_terms: int = 0
    empty_ops: int = 0
    chunks_needed: int = 0
    chunk_reads: int = 0
    bytes_read: int = 0
    cache_hits: int = 0
    #: surfels whose every operation was empty (no captured pixel under any of their cameras'
    #: samples: they project outside the masks), when ``renormalize``; indices (k,) i8
    unsampled: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    #: per surfel (n_surfels,) f4, when asked (``coverage``): the captured coverage at its
    #: operations, their cameras' mask samples weighted by the operations' weights (the
    #: luminance of their entries' RGB weights: camera ULR weight times light weights); 0 for
    #: a surfel without operations
    coverage: np.ndarray | None = field(default=None, repr=False)
    naive_chunk_reads: int = -1
    naive_bytes_read: int = -1
    naive_cache_hits: int = -1
    cache_resident: int = 0
    slot_bytes: int = 0
    needed_bytes: int = 0
    loaded_bytes: int = 0
    batches: int = 0
    source_calls: int = 0
    seconds: float = 0.0
    seconds_plan: float = 0.0
    seconds_read: float = 0.0
    seconds_decode: float = 0.0
    seconds_exec: float = 0.0
    seconds_reduce: float = 0.0

    @property
    def read_ms_per_chunk(self) -> float:
        return 1e3 * self.seconds_read / self.chunk_reads if self.chunk_reads else math.nan


class _Impl:
    """The kernels execute uses (Numba, or their reference twins for tests)."""

    def __init__(self, ref: bool):
        suf = "_ref" if ref else ""
        for name in ("op_fragments", "compact_fragments", "counting_sort", "merge_ops", "arena_access",
                     "decode_chunks", "exec_fragments", "reduce_ops", "op_coverage"):
            setattr(self, name, getattr(_k, name + suf))
        # one-thread variants (the same per-item code) for batches too small for a parallel launch
        self.decode_chunks_serial = _k.decode_chunks_ref if ref else _k.decode_chunks_serial
        self.exec_fragments_serial = _k.exec_fragments_ref if ref else _k.exec_fragments_serial


_IMPLS = {"numba": _Impl(False), "ref": _Impl(True)}


def _fragments(impl, geom: ChunkGeometry, cam, x, y, chunks_only: bool = False):
    """Fragments of ops in op order: chunk (F,) i4, mask (F,) u1, op (F,) i8, start (M + 1,) i8
    (the chunks alone with chunks_only)."""
    ch, mk, cnt = impl.op_fragments(cam, x, y, geom.height, geom.width, geom.tile, geom.nty, geom.ntx)
    if chunks_only:
        return ch[ch >= 0]
    return impl.compact_fragments(ch, mk, cnt)


def _resident_first(cache: "ChunkCache", pos_frag, access, run_start):
    """Reorder a sorted access sequence so that the chunks already resident come first.

    In plain chunk order, a frame evicts chunks the last frame left resident before it reaches
    them (the oldest go first); visiting them first makes each a hit. Still every needed chunk
    is accessed once. Returns (pos_frag, access, run_start) reordered."""
    res = cache.off[access] >= 0
    if not res.any() or res.all():
        return pos_frag, access, run_start
    ro = np.concatenate([np.flatnonzero(res), np.flatnonzero(~res)])
    length = np.diff(run_start)[ro]
    new_start = np.zeros(len(ro) + 1, np.int64)
    np.cumsum(length, out=new_start[1:])
    # position p of new run r takes old position run_start[ro[r]] + (p - new_start[r])
    src = np.repeat(run_start[ro] - new_start[:-1], length) + np.arange(new_start[-1], dtype=np.int64)
    return pos_frag[src], access[ro], new_start


def _runs(seq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Runs of equal chunk ids in an access sequence: (chunk of each run, run starts (A + 1,))."""
    if len(seq) == 0:
        return np.zeros(0, np.int32), np.zeros(1, np.int64)
    brk = np.flatnonzero(seq[1:] != seq[:-1]) + 1
    starts = np.concatenate([[0], brk, [len(seq)]]).astype(np.int64)
    return np.ascontiguousarray(seq[starts[:-1]]), starts


def renormalize_empty(rad, ok, op_surfel, ent_start, ent_w, op_ent=None, op_w=None) -> np.ndarray:
    """Divide each surfel's radiance ``rad`` (n, 3) f8, in place, by the share of its weight
    carried by operations that sampled something (``ok`` (G,) bool, from the reduction): an
    operation's weight is the sum of its entries' RGB weights ``ent_w`` times its ``op_w``
    (together its camera's ULR weight times the light weights), so with one light set for all
    cameras the share is exactly the sampled cameras' weight. Only surfels with an empty
    operation are touched. Returns the surfels (k,) i8 whose operations were all empty (their
    radiance stays 0)."""
    hit = np.unique(op_surfel[np.flatnonzero(~ok)])
    if not len(hit):
        return np.zeros(0, np.int64)
    flag = np.zeros(len(rad), bool)
    flag[hit] = True
    sel = np.flatnonzero(flag[op_surfel])  # every operation of those surfels
    grp = sel if op_ent is None else np.asarray(op_ent, np.int64)[sel]
    # their weights: the sums of their entries (a few per op; not a pass over all entries)
    n_ent = ent_start[grp + 1] - ent_start[grp]
    ent = np.repeat(ent_start[grp] - np.cumsum(n_ent) + n_ent, n_ent) + np.arange(int(n_ent.sum()))
    mass = np.zeros((len(sel), 3))
    np.add.at(mass, np.repeat(np.arange(len(sel)), n_ent), ent_w[ent].astype(np.float64))
    if op_w is not None:
        mass *= np.asarray(op_w, np.float64)[sel][:, None]
    where = np.searchsorted(hit, op_surfel[sel])
    w_all = np.zeros((len(hit), 3))
    w_ok = np.zeros((len(hit), 3))
    np.add.at(w_all, where, mass)
    np.add.at(w_ok, where, mass * ok[sel][:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(w_ok > 0, w_all / w_ok, 1.0)
    rad[hit] *= scale
    return hit[(w_all.sum(axis=1) > 0) & (w_ok.sum(axis=1) == 0)].astype(np.int64)


def execute(ops: ShadingOps, source: ChunkSource, n_surfels: int,
            cache_bytes: int | None = DEFAULT_CACHE_BYTES, order: str = "sorted", *,
            merge: bool = True, cache: ChunkCache | None = None, simulate_naive: bool = True,
            min_coverage: float = MIN_COVERAGE, impl: str = "numba",
            renormalize: bool = False, coverage: bool = False,
            check_entries: bool = True) -> tuple[np.ndarray, ExecStats]:
    """Execute shading operations; returns per-surfel radiance (n_surfels, 3) f32 and stats.

    ops: the frame's operations, ShadingOps or already merged :class:`MergedOps` (indices
    checked against the store); source: where chunks come
    from (:class:`CodeChunkSource`); n_surfels: length of the radiance array. order="sorted"
    merges operations of one (surfel, camera, position) (``merge``), sorts the fragments by chunk
    and executes them chunk by chunk; order="naive" executes the operations in the given order
    (no merging, no sorting): the baseline. cache: a :class:`ChunkCache` to use (and keep warm
    across frames) instead of a fresh one of ``cache_bytes`` (None: unlimited). simulate_naive:
    also simulate the naive order's cache traffic for the statistics (about 50 ms per million
    operations). min_coverage: see the module docstring. impl="ref" runs the reference twins of
    the kernels (tests). renormalize: a surfel whose operations are partly empty (a camera
    sample that falls outside that camera's mask) is divided by the share of its weight that
    did sample (:func:`renormalize_empty`; ULR's treatment of invalid samples), and a surfel
    whose operations are all empty is listed in ``stats.unsampled`` (the renderer does not
    splat it: black otherwise). coverage: also give each surfel's captured coverage
    (``stats.coverage``). check_entries=False: merged ops whose light entries the renderer
    built skip their scan (:meth:`MergedOps.check`; a pass over all entries each frame).
    """
    t_start = time.perf_counter()
    if not isinstance(ops, (ShadingOps, MergedOps)):
        raise InputError(f"execute: ops must be ShadingOps or MergedOps, got {type(ops).__name__}")
    premerged = isinstance(ops, MergedOps)
    if order not in ("sorted", "naive"):
        raise InputError(f"execute: order must be 'sorted' or 'naive', got {order!r}")
    if impl not in _IMPLS:
        raise InputError(f"execute: impl must be one of {sorted(_IMPLS)}, got {impl!r}")
    if isinstance(n_surfels, bool) or not isinstance(n_surfels, (int, np.integer)) or n_surfels < 0:
        raise InputError(f"execute: n_surfels must be a non-negative integer, got {n_surfels!r}")
    if not (np.isfinite(min_coverage) and min_coverage >= 0):
        raise InputError(f"execute: min_coverage must be finite and >= 0, got {min_coverage!r}")
    kern = _IMPLS[impl]
    geom = source.geometry
    if premerged:  # before len(): it indexes by ent_of
        ops.check(int(n_surfels), geom.n_views, geom.n_lights, entries=check_entries)
    else:
        ops.check(int(n_surfels), geom.n_views, geom.n_lights)
    st = ExecStats(ops=len(ops), slot_bytes=geom.slot_bytes)
    if cache is None:
        widths = source.row_widths() if hasattr(source, "row_widths") else None
        cache = ChunkCache(geom, cache_bytes, widths=widths)
    elif cache.geometry != geom:
        raise InputError("execute: the cache was made for another store layout")
    calls0 = getattr(getattr(source, "stats", None), "calls", 0)

    # 1. operations to execute: merged in code space, or as given
    op_ent = op_w = None
    if premerged:
        op_surfel, op_cam, op_x, op_y = ops.surfel, ops.cam, ops.x, ops.y
        ent_start, ent_light, ent_w = ops.ent_start, ops.ent_light, ops.ent_w
        op_ent, op_w = ops.op_ent, ops.op_w
    elif order == "sorted" and merge and len(ops):
        first, ent_start, ent_light, ent_w = kern.merge_ops(
            ops.surfel, ops.cam, ops.x, ops.y, ops.light, ops.rgb, int(n_surfels), geom.n_views, geom.n_lights)
        op_surfel, op_cam, op_x, op_y = ops.surfel[first], ops.cam[first], ops.x[first], ops.y[first]
    else:
        op_surfel, op_cam, op_x, op_y = ops.surfel, ops.cam, ops.x, ops.y
        ent_start, ent_light, ent_w = np.arange(len(ops) + 1, dtype=np.int64), ops.light, ops.rgb
    st.merged_ops = len(op_surfel)
    # the execution kernel prefetches entries by flat index: C order
    ent_start, ent_light, ent_w = (np.ascontiguousarray(a) for a in (ent_start, ent_light, ent_w))
    if op_ent is None:
        op_ent = np.arange(len(op_surfel), dtype=np.int64)
    op_w_or_1 = np.ones(len(op_surfel), np.float32) if op_w is None else np.ascontiguousarray(op_w, np.float32)

    # 2. fragments and their order
    frag_chunk, frag_mask, frag_op, frag_start = _fragments(kern, geom, op_cam, op_x, op_y)
    F = len(frag_chunk)
    st.fragments = F
    st.taps = int(_POPCOUNT4[frag_mask].sum())
    # light entries over all fragments: the light sums' work before reuse
    st.light_terms = int(np.diff(ent_start)[op_ent[frag_op]].sum()) if F else 0
    if order == "sorted":
        pos_frag, bins = kern.counting_sort(frag_chunk, geom.n_chunks)
        nz = np.flatnonzero(np.diff(bins))
        access = nz.astype(np.int32)
        run_start = np.concatenate([bins[nz], [F]]).astype(np.int64)
        if not cache.unlimited:
            pos_frag, access, run_start = _resident_first(cache, pos_frag, access, run_start)
    else:
        pos_frag = np.arange(F, dtype=np.int64)
        access, run_start = _runs(frag_chunk)
    needed = access if order == "sorted" else np.unique(frag_chunk)
    st.chunks_needed = len(needed)
    new = needed[cache.off[needed] < 0]
    if cache.unlimited:
        cache.grow(int(cache.sizes[new].sum()))
    st.needed_bytes = int(cache.sizes[needed].sum())
    st.loaded_bytes = int(cache.sizes[new].sum())

    # 3. cache traffic: the naive order's (simulated, from the same starting state), then ours
    if order == "sorted" and simulate_naive:
        # premerged ops: the naive order visits a surfel's cameras once per light, in turn; those
        # repeats hit in any cache of kc x 4 chunks, so the sequence of the merged ops (surfel
        # order, no sort) has the same misses
        nchunk = _fragments(kern, geom, ops.cam, ops.x, ops.y, chunks_only=True)
        naccess, _ = _runs(nchunk)
        _, nmiss, _ = kern.arena_access(naccess, cache.sizes, *cache.state_copy(), len(naccess) + 1)
        st.naive_chunk_reads = int(np.count_nonzero(nmiss))
        st.naive_bytes_read = st.naive_chunk_reads * geom.chunk_bytes
        st.naive_cache_hits = len(nchunk) - st.naive_chunk_reads
    run_off, run_miss, bstart = kern.arena_access(access, cache.sizes, *cache.state(), MAX_BATCH_READS)
    st.chunk_reads = int(np.count_nonzero(run_miss))
    st.bytes_read = st.chunk_reads * geom.chunk_bytes
    st.cache_hits = F - st.chunk_reads
    if order == "naive":
        st.naive_chunk_reads, st.naive_bytes_read, st.naive_cache_hits = st.chunk_reads, st.bytes_read, st.cache_hits
    st.batches = len(bstart) - 1
    st.cache_resident = cache.resident
    pos_off = np.repeat(run_off, np.diff(run_start))
    t_plan = time.perf_counter()
    st.seconds_plan = t_plan - t_start

    # 4. load and execute, batch by batch
    num = np.zeros((F, 3), np.float64)
    den = np.zeros(F, np.float64)
    nthreads = numba.get_num_threads()
    try:
        for b in range(st.batches):
            a0, a1 = int(bstart[b]), int(bstart[b + 1])
            load = np.flatnonzero(run_miss[a0:a1]) + a0
            if len(load):
                t0 = time.perf_counter()
                ch = source.read_many(access[load], reuse=True)
                t1 = time.perf_counter()
                decode = kern.decode_chunks if len(load) >= _SERIAL_CHUNKS else kern.decode_chunks_serial
                decode(ch.coef, ch.basis, ch.scale, ch.color, ch.rank, ch.wide, ch.mask,
                       np.ascontiguousarray(access[load]), np.ascontiguousarray(run_off[load]), *cache.slots)
                t2 = time.perf_counter()
                st.seconds_read += t1 - t0
                st.seconds_decode += t2 - t1
            t2 = time.perf_counter()
            p0, p1 = int(run_start[a0]), int(run_start[a1])
            run = kern.exec_fragments if p1 - p0 >= _SERIAL_FRAGMENTS else kern.exec_fragments_serial
            run(p0, p1, max(1, min(p1 - p0, 8 * nthreads)), pos_frag, pos_off, frag_op, frag_chunk, frag_mask,
                op_x, op_y, op_ent, ent_start, ent_light, ent_w, *cache.slots, geom.tile, geom.nc, geom.n_lights,
                geom.nty, geom.ntx, num, den)
            st.seconds_exec += time.perf_counter() - t2
    except BaseException:
        cache.clear()  # its state already reflects loads that did not happen
        raise

    # 5. divide and accumulate into surfels
    t0 = time.perf_counter()
    rad, st.empty_ops, op_ok, op_den = kern.reduce_ops(frag_start, num, den, op_surfel, op_w_or_1, int(n_surfels),
                                                       float(min_coverage))
    if renormalize and st.empty_ops:
        st.unsampled = renormalize_empty(rad, op_ok, op_surfel, ent_start, ent_w, op_ent, op_w)
    if coverage:
        st.coverage = kern.op_coverage(op_den, op_surfel, ent_start, np.ascontiguousarray(ent_w, np.float32),
                                       np.ascontiguousarray(op_ent, np.int64), op_w_or_1, int(n_surfels))
    t1 = time.perf_counter()
    st.seconds_reduce = t1 - t0
    st.source_calls = getattr(getattr(source, "stats", None), "calls", 0) - calls0
    st.seconds = t1 - t_start
    return rad.astype(np.float32), st
