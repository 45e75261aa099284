"""Tests of srf.shading: shading operations, chunk cache and deferred execution (design §12)."""

from __future__ import annotations

import numpy as np
import pytest

from srf import codec
from srf.render import cache as rcache
from srf.render import execute as ex
from srf.render import ops as rops
from srf.render import source as rsource
from srf._kernels import shading as kern
from srf.errors import InputError
from srf.store import SrfStore

# --------------------------------------------------------------------------------------------
# fixtures and helpers
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def store(tiny_store) -> SrfStore:
    return SrfStore.open(tiny_store, require=("codes",))


@pytest.fixture(scope="module")
def source(store) -> rsource.CodeChunkSource:
    """Codes preloaded into memory: the same chunks as through zarr (tested), faster reads."""
    return rsource.CodeChunkSource(store, preload=True)


@pytest.fixture(scope="module")
def decoded(store):
    """decode_view of every view (V, L, H, W, 3) and the masks (V, H, W)."""
    D = np.stack([codec.decode_view(store.code(v)) for v in range(store.n_views)])
    return D, store.masks()


class CountingSource:
    """Wraps a source and records every chunk id it is asked for."""

    def __init__(self, inner):
        self.inner = inner
        self.geometry = inner.geometry
        self.requested: list[int] = []

    def read_many(self, chunks, reuse=False):
        self.requested.extend(int(c) for c in chunks)
        return self.inner.read_many(chunks, reuse=reuse)

    def row_widths(self):
        return self.inner.row_widths()


def object_pixels(masks, rng, n, interior=False):
    """n random (view, row, col) object pixels (mask > 0, or == 1 when interior)."""
    v, i, j = np.nonzero(masks == 1 if interior else masks > 0)
    k = rng.integers(0, len(v), n)
    return v[k], i[k], j[k]


def random_ops(store, rng, n, n_surfels=50, spread=1.5, merge_groups=False) -> rops.ShadingOps:
    """n ops near object pixels: a random object pixel center moved by up to `spread` pixels;
    with merge_groups, runs of ops share (surfel, camera, position) and differ in the light."""
    v, i, j = object_pixels(store.masks(), rng, n)
    x = j + 0.5 + rng.uniform(-spread, spread, n)
    y = i + 0.5 + rng.uniform(-spread, spread, n)
    surfel = rng.integers(0, n_surfels, n)
    if merge_groups:
        g = np.repeat(np.arange(n), rng.integers(1, 6, n))[:n]  # runs of 1..5 ops
        v, x, y, surfel = v[g], x[g], y[g], surfel[g]
    return rops.ShadingOps(surfel=surfel, cam=v, light=rng.integers(0, store.n_lights, n), x=x, y=y,
                              rgb=rng.uniform(0.1, 1.0, (n, 3)))


def bilinear_numpy(D, masks, ops, n_surfels, min_cov=ex.MIN_COVERAGE):
    """Independent reference: mask-renormalized bilinear samples of the decoded images."""
    H, W = masks.shape[1:]
    xs = ops.x.astype(np.float64) - 0.5
    ys = ops.y.astype(np.float64) - 0.5
    j0, i0 = np.floor(xs).astype(int), np.floor(ys).astype(int)
    fx, fy = xs - j0, ys - i0
    num = np.zeros((len(ops), 3))
    den = np.zeros(len(ops))
    for di in (0, 1):
        for dj in (0, 1):
            i, j = i0 + di, j0 + dj
            b = (fy if di else 1 - fy) * (fx if dj else 1 - fx)
            ok = (i >= 0) & (i < H) & (j >= 0) & (j < W)
            ic, jc = np.clip(i, 0, H - 1), np.clip(j, 0, W - 1)
            b = np.where(ok, b, 0.0)
            num += b[:, None] * D[ops.cam, ops.light, ic, jc]
            den += b * masks[ops.cam, ic, jc]
    val = np.where(den[:, None] > min_cov, num / np.where(den > 0, den, 1.0)[:, None], 0.0)
    out = np.zeros((n_surfels, 3))
    np.add.at(out, ops.surfel, ops.rgb * val)
    return out


# --------------------------------------------------------------------------------------------
# collect_ops
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("per_camera", [False, True])
def test_collect_ops_drops_zero_weights_and_keeps_total(per_camera):
    rng = np.random.default_rng(3)
    N, kc, kl = 400, 4, 3
    cams = rng.integers(0, 20, (N, kc)).astype(np.int32)
    cams[rng.random((N, kc)) < 0.2] = -1
    cam_w = rng.random((N, kc)).astype(np.float32)
    cam_w[rng.random((N, kc)) < 0.2] = 0.0
    xy = rng.uniform(0, 64, (N, kc, 2)).astype(np.float32)
    lshape = (N, kc, kl) if per_camera else (N, kl)
    lights = rng.integers(0, 12, lshape).astype(np.int32)
    lights[rng.random(lshape) < 0.2] = -1
    light_w = rng.random(lshape).astype(np.float32)
    light_w[rng.random(lshape) < 0.2] = 0.0
    rgb = rng.uniform(0, 2, (N, 3)).astype(np.float32)
    rgb[:10] = 0.0
    ops = rops.collect_ops(np.arange(N), cams, cam_w, xy, lights, light_w, rgb)

    L = lights if per_camera else np.broadcast_to(lights[:, None], (N, kc, kl))
    LW = light_w if per_camera else np.broadcast_to(light_w[:, None], (N, kc, kl))
    w = cam_w[:, :, None].astype(np.float64) * LW
    valid = (cams[:, :, None] >= 0) & (L >= 0)
    total = (rgb[:, None, None, :] * np.where(valid, w, 0.0)[..., None]).sum(axis=(0, 1, 2))
    np.testing.assert_allclose(ops.rgb.sum(axis=0, dtype=np.float64), total, rtol=1e-5)
    assert np.all(np.any(ops.rgb != 0, axis=1)), "zero-weight operations must be dropped"
    expected = valid & (w != 0) & np.any(rgb != 0, axis=1)[:, None, None]
    assert len(ops) == int(expected.sum())
    assert ops.cam.min() >= 0 and ops.light.min() >= 0
    # each op carries its query's camera position and the product of the weights
    n, c, j = np.nonzero(expected)
    np.testing.assert_array_equal(ops.surfel, n)
    np.testing.assert_array_equal(ops.cam, cams[n, c])
    np.testing.assert_array_equal(ops.light, L[n, c, j])
    np.testing.assert_array_equal(ops.x, xy[n, c, 0])
    np.testing.assert_allclose(ops.rgb, rgb[n] * w[n, c, j][:, None], rtol=1e-6)


def test_collect_ops_rejects_bad_shapes():
    with pytest.raises(InputError):
        rops.collect_ops(np.arange(3), np.zeros((3, 2), int), np.ones((3, 2)), np.zeros((3, 2, 2)),
                            np.zeros((3, 3), int), np.ones((3, 2)), np.ones((3, 3)))
    with pytest.raises(InputError):
        rops.ShadingOps(np.arange(3), np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(3), np.ones((3, 3)))


# --------------------------------------------------------------------------------------------
# sampling laws
# --------------------------------------------------------------------------------------------


def test_pixel_center_returns_the_decoded_pixel(store, source, decoded):
    D, masks = decoded
    rng = np.random.default_rng(0)
    n = 400
    v, i, j = object_pixels(masks, rng, n)
    light = rng.integers(0, store.n_lights, n)
    ops = rops.ShadingOps(surfel=np.arange(n), cam=v, light=light, x=j + 0.5, y=i + 0.5, rgb=np.ones((n, 3)))
    rad, st = ex.execute(ops, source, n)
    assert st.taps == n and st.fragments == n, "a pixel center has one tap"
    want = D[v, light, i, j] / masks[v, i, j][:, None]  # un-premultiplied
    np.testing.assert_allclose(rad, want, rtol=1e-5, atol=1e-6)
    # ... and that is the raw image within the codec's error (interior pixels: no division)
    vi, ii, ji = object_pixels(masks, rng, n, interior=True)
    ops = rops.ShadingOps(surfel=np.arange(n), cam=vi, light=light, x=ji + 0.5, y=ii + 0.5, rgb=np.ones((n, 3)))
    rad, _ = ex.execute(ops, source, n)
    raw = np.stack([store.images(int(u))[light[k], ii[k], ji[k]] for k, u in enumerate(vi)])
    peak = np.percentile(raw, 99.5)
    psnr = 10 * np.log10(peak**2 / np.mean((rad - raw) ** 2))
    assert psnr > 36.0, psnr  # the codec keeps 40 dB over object pixels


def test_bilinear_matches_numpy_with_mask_renormalization(store, source, decoded):
    D, masks = decoded
    rng = np.random.default_rng(1)
    ops = random_ops(store, rng, 3000, n_surfels=200, spread=2.0)
    # some positions at and beyond the image border (out-of-image taps drop out)
    k = np.arange(40)
    ops.x[k] = rng.uniform(-0.8, 0.9, 40)
    ops.y[k + 40] = store.height + rng.uniform(-0.9, 0.8, 40)
    rad, st = ex.execute(ops, source, 200)
    want = bilinear_numpy(D, masks, ops, 200)
    np.testing.assert_allclose(rad, want, rtol=2e-5, atol=1e-5 * np.abs(want).max())
    assert 0 < st.empty_ops < len(ops)  # background look-ups contribute nothing
    assert st.fragments > st.merged_ops, "some footprints straddle chunks"


def test_linearity_and_merging(store, source):
    rng = np.random.default_rng(2)
    ops = random_ops(store, rng, 2000, n_surfels=100, merge_groups=True)
    w1 = ops.rgb
    w2 = rng.uniform(0, 1, w1.shape).astype(np.float32)
    both = rops.ShadingOps.concat([ops, rops.ShadingOps(ops.surfel, ops.cam, ops.light, ops.x, ops.y, w2)])
    summed = rops.ShadingOps(ops.surfel, ops.cam, ops.light, ops.x, ops.y, w1 + w2)
    r_both, st_both = ex.execute(both, source, 100)
    r_sum, _ = ex.execute(summed, source, 100)
    r_plain, st_plain = ex.execute(both, source, 100, merge=False)
    scale = np.abs(r_sum).max()
    np.testing.assert_allclose(r_both, r_sum, atol=1e-5 * scale)
    np.testing.assert_allclose(r_plain, r_sum, atol=1e-5 * scale)
    assert st_plain.merged_ops == len(both)
    assert st_both.merged_ops < len(ops), "ops of one (surfel, camera, position) merge"
    # scaling all weights scales the radiance
    r1, _ = ex.execute(ops, source, 100)
    half = ops.take(slice(None))
    half.rgb *= 0.5
    np.testing.assert_allclose(ex.execute(half, source, 100)[0], 0.5 * r1, rtol=1e-5, atol=1e-7)


# --------------------------------------------------------------------------------------------
# ordering and the cache
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("slots", [1, 3, None])
def test_sorted_reads_each_needed_chunk_once(store, source, slots):
    rng = np.random.default_rng(4)
    ops = random_ops(store, rng, 1500, n_surfels=80)
    g = source.geometry
    budget = None if slots is None else slots * g.slot_bytes
    cs = CountingSource(source)
    rad, st = ex.execute(ops, cs, 80, cache_bytes=budget)
    assert st.chunks_needed > 20
    assert st.chunk_reads == st.chunks_needed
    assert sorted(cs.requested) == sorted(set(cs.requested)) and len(cs.requested) == st.chunks_needed
    assert st.bytes_read == st.chunk_reads * g.chunk_bytes
    assert st.cache_hits + st.chunk_reads == st.fragments
    if slots is not None and slots < 4:
        assert st.naive_chunk_reads > 2 * st.chunks_needed, "the unsorted order thrashes a small cache"
    else:
        assert st.naive_chunk_reads == st.chunks_needed  # everything fits: compulsory misses only


def test_naive_order_gives_the_same_radiance_and_its_simulated_reads(store, source):
    rng = np.random.default_rng(5)
    ops = random_ops(store, rng, 400, n_surfels=40, merge_groups=True)
    g = source.geometry
    for slots in (2, None):
        budget = None if slots is None else slots * g.slot_bytes
        r_sorted, st_sorted = ex.execute(ops, source, 40, cache_bytes=budget)
        cs = CountingSource(source)
        r_naive, st_naive = ex.execute(ops, cs, 40, cache_bytes=budget, order="naive")
        np.testing.assert_allclose(r_naive, r_sorted, rtol=1e-5, atol=1e-6 * np.abs(r_sorted).max())
        # the simulation of the naive order predicted exactly what executing it read
        assert st_naive.chunk_reads == st_sorted.naive_chunk_reads == len(cs.requested)
        assert st_naive.merged_ops == len(ops)
    assert st_sorted.chunk_reads == st_sorted.chunks_needed


def test_warm_cache_reads_nothing(store, source):
    rng = np.random.default_rng(6)
    ops = random_ops(store, rng, 1000)
    cache = rcache.ChunkCache(source.geometry, None, widths=source.row_widths())  # unlimited: grows
    n0 = cache.nbytes
    r1, s1 = ex.execute(ops, source, 50, cache=cache)
    assert s1.needed_bytes > n0 and cache.nbytes >= s1.needed_bytes and cache.resident == s1.chunks_needed
    r2, s2 = ex.execute(ops, source, 50, cache=cache)
    assert s1.chunk_reads == s1.chunks_needed and s2.chunk_reads == 0 and s2.naive_chunk_reads == 0
    # growing again keeps the resident chunks
    more = random_ops(store, np.random.default_rng(60), 1000)
    r4, s4 = ex.execute(rops.ShadingOps.concat([ops, more]), source, 50, cache=cache)
    assert 0 < s4.chunk_reads < s4.chunks_needed and s4.chunk_reads == s4.naive_chunk_reads
    np.testing.assert_allclose(r4, r1 + ex.execute(more, source, 50)[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(r1, r2)
    # a small cache kept across frames: still correct, the resident chunks are hits
    small = rcache.ChunkCache(source.geometry, 4 * source.geometry.slot_bytes)
    ex.execute(ops, source, 50, cache=small)
    assert small.resident == 4
    r3, s3 = ex.execute(ops, source, 50, cache=small)
    np.testing.assert_allclose(r3, r1, rtol=1e-6, atol=1e-7)
    assert s3.chunk_reads <= s3.chunks_needed and s3.cache_hits + s3.chunk_reads == s3.fragments


@pytest.mark.parametrize("slots", [3, 10, 40])
def test_resident_chunks_go_first_and_hit(store, source, slots):
    """A budgeted cache kept across frames: the chunks the last frame left resident are visited
    first, so the frame reads exactly the needed chunks that were not resident, each once, and
    renders what a fresh cache renders."""
    g = source.geometry
    cache = rcache.ChunkCache(g, slots * g.slot_bytes)
    a = random_ops(store, np.random.default_rng(61), 800)
    b = random_ops(store, np.random.default_rng(62), 800)
    ex.execute(a, source, 50, cache=cache)
    resident = set(cache.resident_chunks().tolist())
    assert len(resident) == slots
    cs = CountingSource(source)
    both = rops.ShadingOps.concat([a, b])
    r, st = ex.execute(both, cs, 50, cache=cache)
    needed = set(int(c) for c in ex._fragments(ex._IMPLS["numba"], g, both.cam, both.x, both.y,
                                                    chunks_only=True))
    assert len(needed & resident) > 0 and len(needed - resident) > slots
    assert st.chunk_reads == len(needed - resident) and set(cs.requested) == needed - resident
    assert len(cs.requested) == len(set(cs.requested))
    r_fresh, st_fresh = ex.execute(both, source, 50, cache_bytes=slots * g.slot_bytes)
    assert st_fresh.chunk_reads == len(needed)
    np.testing.assert_allclose(r, r_fresh, rtol=1e-6, atol=1e-7 * np.abs(r_fresh).max())


def test_zarr_source_reads_the_stored_code(store, source):
    zs = rsource.CodeChunkSource(store)
    g = zs.geometry
    assert g.k_eff <= g.k_max and g.n_chunks == store.n_views * (store.height // store.tile) ** 2
    rng = np.random.default_rng(7)
    ids = rng.choice(g.n_chunks, 12, replace=False)
    a, b = zs.read_many(ids), source.read_many(ids)
    for name in ("coef", "basis", "scale", "color", "rank", "wide", "mask"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    v, ty, tx = (int(u) for u in g.split_id(ids[0]))
    one = zs.read(v, ty, tx)
    code = store.code(v)
    T, t, Ke = g.tile, g.code_tile, g.k_eff
    sy, sx = slice(ty * T, ty * T + T), slice(tx * T, tx * T + T)
    cy, cx = slice(ty * T // t, (ty + 1) * T // t), slice(tx * T // t, (tx + 1) * T // t)
    np.testing.assert_array_equal(one.coef[0], code.coef[sy, sx, :, :Ke])
    assert not code.coef[..., Ke:].any(), "slots beyond the largest rank are empty"
    np.testing.assert_array_equal(one.basis[0], code.basis[cy, cx, :Ke])
    np.testing.assert_array_equal(one.color[0], code.color[cy, cx].astype(np.float32))
    np.testing.assert_array_equal(one.mask[0], store.mask(v)[sy, sx])
    assert one.nbytes == g.chunk_bytes
    # through zarr, end to end: the same radiance as from memory
    ops = random_ops(store, rng, 300)
    np.testing.assert_array_equal(ex.execute(ops, zs, 50)[0], ex.execute(ops, source, 50)[0])


def test_inputs_are_validated(store, source):
    g = source.geometry
    ops = random_ops(store, np.random.default_rng(8), 10)
    with pytest.raises(InputError):
        ex.execute(ops, source, 50, cache_bytes=rcache.ChunkCache(g, None, widths=source.row_widths()).largest - 1)
    with pytest.raises(InputError):
        ex.execute(ops, source, 5)  # surfel indices beyond n_surfels
    bad = ops.take(slice(None))
    bad.light[0] = g.n_lights
    with pytest.raises(InputError):
        ex.execute(bad, source, 50)
    bad = ops.take(slice(None))
    bad.x[0] = np.nan
    with pytest.raises(InputError):
        ex.execute(bad, source, 50)
    rad, st = ex.execute(rops.ShadingOps.empty(), source, 7)
    assert rad.shape == (7, 3) and not rad.any() and st.chunk_reads == 0


# --------------------------------------------------------------------------------------------
# Numba kernels == their reference twins
# --------------------------------------------------------------------------------------------


def test_execute_numba_equals_reference_twins(store, source):
    rng = np.random.default_rng(9)
    ops = random_ops(store, rng, 1500, n_surfels=60, merge_groups=True)
    budget = 5 * source.geometry.slot_bytes
    for order in ("sorted", "naive"):
        r_n, s_n = ex.execute(ops, source, 60, cache_bytes=budget, order=order)
        r_r, s_r = ex.execute(ops, source, 60, cache_bytes=budget, order=order, impl="ref")
        np.testing.assert_allclose(r_n, r_r, rtol=1e-5, atol=1e-6 * np.abs(r_r).max())
        for f in ("merged_ops", "fragments", "taps", "empty_ops", "chunks_needed", "chunk_reads",
                  "naive_chunk_reads", "batches"):
            assert getattr(s_n, f) == getattr(s_r, f), f


def test_op_fragments_twin():
    rng = np.random.default_rng(10)
    M, H, W, T = 3000, 64, 48, 16
    cam = rng.integers(0, 5, M).astype(np.int32)
    x = rng.uniform(-2, W + 2, M).astype(np.float32)
    y = rng.uniform(-2, H + 2, M).astype(np.float32)
    x[:300] = np.round(x[:300]) + 0.5  # pixel centers (zero-weight corners drop out)
    y[100:400] = np.floor(y[100:400] / T) * T  # on chunk borders
    args = (cam, x, y, H, W, T, H // T, W // T)
    a, b = kern.op_fragments(*args), kern.op_fragments_ref(*args)
    for u, w in zip(a, b):
        np.testing.assert_array_equal(u, w)
    assert set(np.unique(a[2])) == {0, 1, 2, 4}
    assert np.all(a[2][:100][(x[:100] > 1) & (x[:100] < W - 1) & (y[:100] > 1) & (y[:100] < H - 1)] <= 2)
    # the compaction: each op's fragments in order, the padding dropped, op ids and offsets
    c, d = kern.compact_fragments(*a), kern.compact_fragments_ref(*a)
    for u, w in zip(c, d):
        assert u.dtype == w.dtype
        np.testing.assert_array_equal(u, w)
    ch, mk, op, start = c
    assert len(ch) == int(a[2].sum()) and np.all(ch >= 0) and np.all(mk > 0)
    m = int(np.flatnonzero(a[2] == 4)[0])
    np.testing.assert_array_equal(ch[start[m]:start[m + 1]], a[0][m])
    assert np.all(op[start[m]:start[m + 1]] == m)


def test_sort_merge_arena_twins():
    rng = np.random.default_rng(11)
    keys = rng.integers(0, 37, 5000).astype(np.int32)
    for u, w in zip(kern.counting_sort(keys, 37), kern.counting_sort_ref(keys, 37)):
        np.testing.assert_array_equal(u, w)

    M = 4000
    surfel = rng.integers(0, 50, M).astype(np.int32)
    cam = rng.integers(0, 6, M).astype(np.int32)
    pos = rng.integers(0, 3, M)  # few distinct positions per (surfel, camera): groups form
    x = (surfel * 7 + cam + pos).astype(np.float32)
    y = (surfel + pos * 3).astype(np.float32)
    light = rng.integers(0, 9, M).astype(np.int32)
    rgb = rng.uniform(0, 1, (M, 3)).astype(np.float32)
    a = kern.merge_ops(surfel, cam, x, y, light, rgb, 50, 6, 9)
    b = kern.merge_ops_ref(surfel, cam, x, y, light, rgb, 50, 6, 9)
    for u, w in zip(a[:3], b[:3]):
        np.testing.assert_array_equal(u, w)
    np.testing.assert_allclose(a[3], b[3], rtol=1e-6)
    assert len(a[0]) < M and len(a[2]) < M
    np.testing.assert_allclose(a[3].sum(axis=0), rgb.sum(axis=0, dtype=np.float64), rtol=1e-5)

    # the arena: slots of varied sizes, caches from smaller than a frame to all of it, cold and
    # warm (wrapped around with chunks resident), batches of few and many reads
    n_chunks = 40
    sizes = (rng.integers(1, 9, n_chunks) * 16).astype(np.int64)
    warm = rng.integers(0, n_chunks, 200).astype(np.int32)
    access = rng.integers(0, n_chunks, 3000).astype(np.int32)
    for cap in (128, 304, 1024, int(sizes.sum())):
        for warmed in (False, True):
            st0 = (np.full(n_chunks, -1, np.int64), np.zeros(n_chunks, np.int32), np.array([0, 0, 0, cap], np.int64))
            if warmed:
                kern.arena_access(warm, sizes, *st0, 7)
            for max_reads in (1, 5, 1000):
                sa, sb = tuple(x.copy() for x in st0), tuple(x.copy() for x in st0)
                pa, ma, ba = kern.arena_access(access, sizes, *sa, max_reads)
                pb, mb, bb = kern.arena_access_ref(access, sizes, *sb, max_reads)
                for u, w in zip((pa, ma, ba, sa[0], sa[2]), (pb, mb, bb, sb[0], sb[2])):
                    np.testing.assert_array_equal(u, w)
                front, count = int(sa[2][1]), int(sa[2][2])
                live = (front + np.arange(count)) % n_chunks
                np.testing.assert_array_equal(sa[1][live], sb[1][live])
                _check_arena(access, sizes, cap, pa, ma, ba, sa, max_reads, st0[0])
                if cap == sizes.sum():  # everything fits: compulsory misses only
                    assert ma.sum() == len(set(access.tolist()) - set(np.flatnonzero(st0[0] >= 0).tolist()))


def _check_arena(access, sizes, cap, pos, miss, starts, state, max_reads, off0):
    """What the arena promises: slots inside it; within a batch every chunk it accesses is
    resident at once (disjoint slots), at most max_reads loads; a hit is where the chunk was."""
    off, ring, st = state
    assert starts[0] == 0 and starts[-1] == len(access) and np.all(np.diff(starts) > 0)
    assert np.all(pos >= 0) and np.all(pos + sizes[access] <= cap) and np.all(pos % 16 == 0)
    where = {int(c): int(off0[c]) for c in np.flatnonzero(off0 >= 0)}
    for b in range(len(starts) - 1):
        ext = {}
        for a in range(starts[b], starts[b + 1]):
            c = int(access[a])
            if not miss[a]:
                assert where[c] == pos[a]
            where[c] = int(pos[a])
            ext[c] = (int(pos[a]), int(pos[a] + sizes[c]))
        iv = sorted(ext.values())
        assert all(x[1] <= y[0] for x, y in zip(iv, iv[1:])), "a batch overwrote one of its own chunks"
        assert miss[starts[b]:starts[b + 1]].sum() <= max_reads
    res = np.flatnonzero(off >= 0)
    assert len(res) == st[2]
    iv = sorted((int(off[c]), int(off[c] + sizes[c])) for c in res)
    assert all(x[1] <= y[0] for x, y in zip(iv, iv[1:])) and (not iv or iv[-1][1] <= cap)


def test_decode_and_exec_twins(store, source):
    g = source.geometry
    rng = np.random.default_rng(12)
    T = g.tile
    m = store.masks().reshape(g.n_views, g.nty, T, g.ntx, T).max(axis=(2, 4))
    ids = rng.choice(np.flatnonzero(m.reshape(-1) > 0), 10, replace=False)  # chunks with object pixels
    ch = source.read_many(ids)
    widths = source.row_widths()
    # slots sized by the chunks' own widths, placed in a shuffled order
    sizes = rcache.slot_sizes(widths, g)[ids]
    order_ = rng.permutation(10)
    offs = np.zeros(10, np.int64)
    offs[order_] = np.concatenate([[0], np.cumsum(sizes[order_])[:-1]])
    caches = [rcache.ChunkCache(g, int(sizes.sum()) + 64, widths=widths) for _ in range(3)]
    args = (ch.coef, ch.basis, ch.scale, ch.color, ch.rank, ch.wide, ch.mask, ids.astype(np.int32), offs)
    for c, f in zip(caches, (kern.decode_chunks, kern.decode_chunks_serial, kern.decode_chunks_ref)):
        c.arena[:] = 7  # stale content must be overwritten
        f(*args, *c.slots)
    for c in caches[1:]:  # integers and products of two floats: exact
        np.testing.assert_array_equal(c.arena, caches[0].arena)
    assert len(set(sizes.tolist())) > 1, "chunks of different ranks take slots of different sizes"
    # a decoded slot reproduces codec.decode_tile under one-hot light weights
    v, ty, tx = (int(u) for u in g.split_id(ids[0]))
    code = store.code(v)
    t = g.code_tile
    c0 = caches[0]

    def per_pixel(a):  # (nc, nc, ...) -> (T, T, ...)
        return np.repeat(np.repeat(a, t, 0), t, 1)

    cq, cb, cf, cm, cr = kern.slot_arrays_ref(c0.A8, c0.Af, c0.Ai, int(offs[0]), widths[ids[0]], T, g.nc,
                                               g.n_lights)
    np.testing.assert_array_equal(cr, ch.rank[0])
    np.testing.assert_array_equal(cm, ch.mask[0])
    li = 3
    cz = np.einsum("ijdk,ijdck->ijck", cq.astype(np.float64), per_pixel(cf.astype(np.float64)))
    got = np.einsum("ijck,ijk->ijc", cz, per_pixel(cb[:, :, li, :].astype(np.float64)))
    want = codec.relight_view(code, np.eye(g.n_lights)[li])[ty * T:(ty + 1) * T, tx * T:(tx + 1) * T]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6 * max(np.abs(want).max(), 1e-6))

    # exec: fragments of merged ops over those chunks, every slot resident
    cache = caches[0]
    view, cy, cx = g.split_id(ids)
    n = 2000
    k = rng.integers(0, 10, n)
    op_x = (cx[k] * T + rng.uniform(-1, T + 1, n)).astype(np.float32)
    op_y = (cy[k] * T + rng.uniform(-1, T + 1, n)).astype(np.float32)
    op_cam = view[k].astype(np.int32)
    cnt = rng.integers(1, 5, n)
    ent_start = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
    ent_light = rng.integers(0, g.n_lights, ent_start[-1]).astype(np.int32)
    ent_w = rng.uniform(0, 1, (ent_start[-1], 3)).astype(np.float32)
    fchunk, fmask, fop, fstart = ex._fragments(ex._IMPLS["numba"], g, op_cam, op_x, op_y)
    keep = np.isin(fchunk, ids)  # footprints leaving the chosen chunks: not resident, skip
    off_of = {int(c): int(o) for c, o in zip(ids, offs)}
    pos = np.flatnonzero(keep)
    pos_off = np.zeros(len(fchunk), np.int64)
    pos_off[pos] = [off_of[int(c)] for c in fchunk[pos]]
    order = np.concatenate([pos, np.flatnonzero(~keep)]).astype(np.int64)
    pos_off = pos_off[order]
    geo = (T, g.nc, g.n_lights, g.nty, g.ntx)
    outs = []
    own = np.arange(n, dtype=np.int64)
    for f in (kern.exec_fragments, kern.exec_fragments_serial, kern.exec_fragments_ref):
        num = np.zeros((len(fchunk), 3))
        den = np.zeros(len(fchunk))
        f(0, len(pos), 8, order, pos_off, fop, fchunk, fmask, op_x, op_y, own, ent_start, ent_light, ent_w,
          *cache.slots, *geo, num, den)
        outs.append((num, den))
    # shared entry groups (per-pixel look-ups): op m with group h gives what op m gives with
    # group h's entries copied as its own
    grp = rng.integers(0, n, n).astype(np.int64)
    cnt2 = cnt[grp]
    st2 = np.concatenate([[0], np.cumsum(cnt2)]).astype(np.int64)
    idx2 = np.concatenate([np.arange(ent_start[h], ent_start[h + 1]) for h in grp])
    for f in (kern.exec_fragments, kern.exec_fragments_ref):
        a_num, a_den = np.zeros((len(fchunk), 3)), np.zeros(len(fchunk))
        b_num, b_den = np.zeros((len(fchunk), 3)), np.zeros(len(fchunk))
        f(0, len(pos), 8, order, pos_off, fop, fchunk, fmask, op_x, op_y, grp, ent_start, ent_light, ent_w,
          *cache.slots, *geo, a_num, a_den)
        f(0, len(pos), 8, order, pos_off, fop, fchunk, fmask, op_x, op_y, own, st2, ent_light[idx2],
          ent_w[idx2], *cache.slots, *geo, b_num, b_den)
        np.testing.assert_array_equal(a_num, b_num)
        np.testing.assert_array_equal(a_den, b_den)
        assert np.abs(a_num - outs[0][0]).max() > 0  # the groups matter
    np.testing.assert_array_equal(outs[1][0], outs[0][0])  # serial: the same code on one thread
    np.testing.assert_array_equal(outs[1][1], outs[0][1])
    # the twin forms the light sum per entry in float64 (the kernel multiplies float32 inputs)
    np.testing.assert_allclose(outs[2][0], outs[0][0], rtol=1e-5, atol=1e-6 * np.abs(outs[0][0]).max())
    np.testing.assert_allclose(outs[2][1], outs[0][1], rtol=1e-12)
    assert np.count_nonzero(outs[0][1]) > len(pos) // 4

    # reduce
    osurf = rng.integers(0, 30, n).astype(np.int32)
    num, den = outs[0]
    ow = rng.uniform(0.2, 1.0, n).astype(np.float32)  # the ops' weights (their cameras')
    a = kern.reduce_ops(fstart, num, den, osurf, ow, 30, 1e-3)
    b = kern.reduce_ops_ref(fstart, num, den, osurf, ow, 30, 1e-3)
    np.testing.assert_allclose(a[0], b[0], rtol=1e-10, atol=1e-12)
    one = kern.reduce_ops(fstart, num, den, osurf, np.ones(n, np.float32), 30, 1e-3)
    assert np.abs(one[0] - a[0]).max() > 1e-3 * np.abs(a[0]).max()  # the weights count
    assert a[1] == b[1] and np.array_equal(a[2], b[2]) and a[1] == np.count_nonzero(~a[2])
    np.testing.assert_allclose(a[3], b[3], rtol=1e-12)  # each op's coverage sum
    np.testing.assert_array_equal(a[3] > 1e-3, a[2])
    # the surfels' coverage: ops weighted by their entry groups' luminance (some groups empty)
    H = 40
    cnt = rng.integers(0, 5, H)
    ent_start = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
    ent_w = rng.random((int(ent_start[-1]), 3)).astype(np.float32)
    op_ent = rng.integers(0, H, n).astype(np.int64)
    op_den = rng.uniform(0.0, 1.3, n)  # above 1 counts as 1
    ca = kern.op_coverage(op_den, osurf, ent_start, ent_w, op_ent, ow, 35)
    cb = kern.op_coverage_ref(op_den, osurf, ent_start, ent_w, op_ent, ow, 35)
    np.testing.assert_allclose(ca, cb, rtol=1e-6, atol=1e-7)
    assert np.all(ca[30:] == 0) and np.all((ca >= 0) & (ca <= 1)) and np.ptp(ca[:30]) > 0.1


def test_dense_merged_ops_matches_its_twin_and_the_merge_of_raw_ops():
    """Merged operations straight from dense light weights are the ones execute's merge makes
    from the raw (surfel, camera, light) operations."""
    from srf._kernels import shading as K

    rng = np.random.default_rng(3)
    n, L, kc = 300, 12, 4
    dense = rng.random((n, L, 3)).astype(np.float32)
    dense[rng.random((n, L)) < 0.7] = 0.0
    dense[:10] = 0.0  # unlit surfels make no ops
    cam = rng.integers(0, 20, (n, kc)).astype(np.int32)
    cam[rng.random((n, kc)) < 0.2] = -1
    w = rng.random((n, kc)).astype(np.float32)
    w[rng.random((n, kc)) < 0.1] = 0.0
    xy = (rng.random((n, kc, 2)) * 30).astype(np.float32)
    a = K.dense_merged_ops(dense, cam, w, xy)
    b = K.dense_merged_ops_ref(dense, cam, w, xy)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    surfel, opc, ox, oy, es_a, el_a, ew_a, op_ent, op_w = a
    # one entry group per surfel with ops, shared by them; each op weighs it by its camera's weight
    assert len(es_a) - 1 == len(np.unique(surfel)) and np.all(np.diff(op_ent) >= 0)
    assert np.array_equal(surfel[np.r_[0, np.flatnonzero(np.diff(op_ent)) + 1]], np.unique(surfel))
    # the same as merging raw operations (one per surfel, selected camera, lit light)
    s, q, j = np.nonzero((cam[:, :, None] >= 0) & (w[:, :, None] > 0) & np.any(dense != 0, axis=2)[:, None, :])
    rgb = dense[s, j] * w[s, q][:, None]
    first, es, el, ew = K.merge_ops_ref(s.astype(np.int32), cam[s, q], xy[s, q, 0], xy[s, q, 1],
                                        j.astype(np.int32), rgb.astype(np.float32), n, 20, L)
    # merge_ops lists a surfel's ops by camera, dense_merged_ops by camera slot
    o = np.lexsort((opc, surfel))
    assert np.array_equal(s[first], surfel[o]) and np.array_equal(cam[s, q][first], opc[o])
    cnt = np.diff(es_a)[op_ent[o]]
    assert np.array_equal(np.diff(es), cnt)
    ent = np.concatenate([np.arange(es_a[g], es_a[g + 1]) for g in op_ent[o]])
    assert np.array_equal(el, el_a[ent])
    wt = ew_a[ent] * np.repeat(op_w[o], cnt)[:, None]
    assert np.allclose(ew, wt, rtol=1e-6, atol=0)


def test_scatter_light_weights_matches_its_twin():
    from srf._kernels import shading as K

    rng = np.random.default_rng(4)
    n, L, k = 200, 9, 4
    light = rng.integers(-1, L, (n, k)).astype(np.int32)
    w = rng.random((n, k)).astype(np.float32)
    rgb = rng.random((n, 3)).astype(np.float32)
    a = rng.random((n, L, 3))
    b = a.copy()
    K.scatter_light_weights(a, light, w, rgb)
    K.scatter_light_weights_ref(b, light, w, rgb)
    assert np.allclose(a, b, rtol=1e-12, atol=1e-12)
    # repeated lights in a row add up
    d = np.zeros((1, 3, 3))
    K.scatter_light_weights(d, np.array([[1, 1]], np.int32), np.array([[0.25, 0.5]], np.float32),
                            np.ones((1, 3), np.float32))
    assert np.allclose(d[0, 1], 0.75) and d[0, [0, 2]].sum() == 0


def test_renormalize_empty_divides_by_the_sampled_share():
    """Operations whose samples fell outside every mask drop out of their surfel's blend: the
    surfel is divided by the weight share that did sample (ULR's invalid samples), and a surfel
    with no sampled operation is listed as unsampled."""
    # ops: surfel 0 has a sampled op (weight 0.75) and an empty one (0.25); surfel 1 only an
    # empty one; surfel 2 one sampled op; surfel 3 none
    op_surfel = np.array([0, 0, 1, 2], np.int32)
    ok = np.array([True, False, False, True])
    ent_start = np.array([0, 2, 3, 4, 5], np.int64)
    ent_w = np.array([[0.5, 0.5, 0.5], [0.25, 0.25, 0.5], [0.25, 0.25, 0.0], [1.0, 1.0, 1.0],
                      [0.3, 0.3, 0.3]], np.float32)
    rad = np.array([[0.3, 0.6, 0.9], [0.0, 0.0, 0.0], [0.2, 0.2, 0.2], [0.0, 0.0, 0.0]])
    before = rad.copy()
    unsampled = ex.renormalize_empty(rad, ok, op_surfel, ent_start, ent_w)
    assert unsampled.tolist() == [1]
    # surfel 0: sampled mass (0.75, 0.75, 1.0) of (1.0, 1.0, 1.0) per channel
    np.testing.assert_allclose(rad[0], before[0] / np.array([0.75, 0.75, 1.0]))
    np.testing.assert_array_equal(rad[1:], before[1:])
    # the same ops as one shared group per surfel, their weights factored out into op_w
    rad2 = before.copy()
    grp_start = np.array([0, 1, 2, 3], np.int64)  # groups: (0.5, 0.5, 0.5), (0.25, 0.25, 0.25), (1, 1, 1)
    grp_w = np.array([[0.5, 0.5, 0.5], [0.25, 0.25, 0.25], [1.0, 1.0, 1.0]], np.float32)
    op_ent = np.array([0, 0, 1, 2], np.int64)
    op_w = np.array([1.5, 0.5, 1.0, 1.0], np.float32)  # surfel 0: sampled 0.75, empty 0.25
    assert ex.renormalize_empty(rad2, ok, op_surfel, grp_start, grp_w, op_ent, op_w).tolist() == [1]
    np.testing.assert_allclose(rad2[0], before[0] / 0.75)


def test_execute_renormalizes_ops_outside_the_image(store, source):
    """Through execute: a surfel's operation that samples nothing (here: outside the image)
    leaves the others' blend undarkened; without renormalize it darkens the surfel."""
    rng = np.random.default_rng(5)
    ops = random_ops(store, rng, 600, n_surfels=50, spread=0.0)  # pixel centres: every op samples
    lost = np.flatnonzero(ops.surfel < 10)[::2]  # half of the ops of surfels 0-9 sample nothing
    ops.x[lost] = -50.0
    plain, st0 = ex.execute(ops, source, 50)
    fixed, st1 = ex.execute(ops, source, 50, renormalize=True)
    assert st1.empty_ops >= len(lost)
    np.testing.assert_array_equal(fixed[10:], plain[10:])  # untouched where nothing was lost
    hit = np.unique(ops.surfel[lost])
    kept = np.setdiff1d(hit, st1.unsampled)
    assert len(kept) and np.all(fixed[kept].sum(axis=1) > plain[kept].sum(axis=1))
    # each is its sampled operations' blend: their weights renormalized to the whole
    for sf in kept:
        mine = ops.surfel == sf
        w_all = ops.rgb[mine].astype(np.float64).sum(axis=0)
        ok = mine & ~np.isin(np.arange(len(ops)), lost)
        w_ok = ops.rgb[ok].astype(np.float64).sum(axis=0)
        np.testing.assert_allclose(fixed[sf], plain[sf] * w_all / w_ok, rtol=1e-4)


def test_row_widths_are_each_chunks_largest_ranks(store):
    """A chunk's row widths: per colour row the largest rank among its codec tiles, the same
    read directly from the shards, through zarr and from preloaded codes."""
    srcs = [rsource.CodeChunkSource(store), rsource.CodeChunkSource(store, direct=False),
            rsource.CodeChunkSource(store, preload=True)]
    assert srcs[0].direct
    w = srcs[0].row_widths()
    for s in srcs[1:]:
        np.testing.assert_array_equal(s.row_widths(), w)
    g = srcs[0].geometry
    nc = g.nc
    for v in (0, store.n_views - 1):
        r = store.code(v).rank  # (H / t, W / t, 3)
        want = r.reshape(g.nty, nc, g.ntx, nc, 3).max(axis=(1, 3)).reshape(-1, 3)
        np.testing.assert_array_equal(w[v * g.nty * g.ntx:(v + 1) * g.nty * g.ntx], want)
    assert w.max() == g.k_eff and (w.min(axis=1) < w.max(axis=1)).any()


def test_merged_ops_check_and_its_scan():
    """MergedOps.check refuses out-of-range indices, bad entry offsets and non-finite values
    (each named), and its one-pass scan agrees with the NumPy twin on good and bad arrays."""
    from srf.errors import InputError
    from srf.render.ops import MergedOps

    rng = np.random.default_rng(12)
    G, H, E = 400, 150, 900

    def good():
        start = np.concatenate([[0], np.sort(rng.integers(0, E, H - 1)), [E]]).astype(np.int64)
        return MergedOps(surfel=rng.integers(0, 50, G).astype(np.int32), cam=rng.integers(0, 7, G).astype(np.int32),
                         x=rng.uniform(0, 30, G).astype(np.float32), y=rng.uniform(0, 30, G).astype(np.float32),
                         ent_start=start, ent_light=rng.integers(0, 9, E).astype(np.int32),
                         ent_w=rng.uniform(0, 1, (E, 3)).astype(np.float32), ent_of=rng.integers(0, H, G))

    def scan(m, impl):
        f = kern.scan_merged_ref if impl == "ref" else kern.scan_merged
        return f(m.surfel, m.cam, m.ent_light, m.ent_of, m.ent_start, m.x, m.y, m.ent_w.reshape(-1))

    def same(m):
        a, b = scan(m, "numba"), scan(m, "ref")
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert tuple(a[2:]) == tuple(b[2:])

    m = good()
    m.check(50, 7, 9)
    same(m)
    assert len(m) == int(sum(m.ent_start[h + 1] - m.ent_start[h] for h in m.ent_of))
    bad = [("surfel", lambda m: m.surfel.__setitem__(3, 50), "surfel indices must lie in 0..49"),
           ("cam", lambda m: m.cam.__setitem__(0, -1), "cam indices must lie in 0..6"),
           ("light", lambda m: m.ent_light.__setitem__(E - 1, 9), "light indices must lie in 0..8"),
           ("ent_of", lambda m: m.ent_of.__setitem__(5, H), f"ent_of must be ({G},) with groups in 0..{H - 1}"),
           ("start", lambda m: m.ent_start.__setitem__(2, m.ent_start[3] + 1), "non-decreasing"),
           ("x", lambda m: m.x.__setitem__(7, np.nan), "x contains non-finite values"),
           ("y", lambda m: m.y.__setitem__(G - 1, np.inf), "y contains non-finite values"),
           ("w", lambda m: m.ent_w.__setitem__((4, 2), np.nan), "ent_w contains non-finite values")]
    for name, spoil, msg in bad:
        m = good()
        spoil(m)
        same(m)
        with pytest.raises(InputError, match=msg.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
            m.check(50, 7, 9)
        # the renderer's own entries skip the entries' scan; what indexes memory is still tested
        if name in ("light", "w"):
            m.check(50, 7, 9, entries=False)
        else:
            with pytest.raises(InputError):
                m.check(50, 7, 9, entries=False)
    empty = MergedOps(*(np.zeros(0, t) for t in (np.int32, np.int32, np.float32, np.float32)),
                      ent_start=np.zeros(1, np.int64), ent_light=np.zeros(0, np.int32),
                      ent_w=np.zeros((0, 3), np.float32))
    empty.check(1, 1, 1)
    same(MergedOps(**{**empty.__dict__, "ent_of": np.zeros(0, np.int64)}))
