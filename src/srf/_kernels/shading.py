"""Numba kernels of deferred shading (``srf.render.execute``), each with a reference twin ``*_ref``.

The twins are plain NumPy, except that of the inherently sequential kernel (the cache's arena
simulation with its batch planner), a plain Python loop. The tests compare them.

Geometry: V views of H x W pixels cut into pixel tiles (store chunks) of side T, each holding
nc x nc codec tiles of side t = T // nc; nty = H // T, ntx = W // T. A chunk is named by its id
``(v * nty + cy) * ntx + cx``.

Decoded chunks live in an arena of bytes (the cache, ``srf.render.cache``), each in a slot
sized by its own row widths ``widths[chunk] = (K0, K1, K2)``: per colour row c', the largest
rank among the chunk's codec tiles; Kc = max(K0, K1, K2), Ks = K0 + K1 + K2. A slot at byte
offset o (a multiple of 16) holds, seen through the arena's int32 / float32 views (``Ai``,
``Af``, from word o / 4) and its int8 view (``A8``)::

    R  nc^2 x 3        i4  rank[c'] of each codec tile tl = cy * nc + cx
    M  T x T           f4  coverage
    F  nc^2 x 3 x 3 x Kc  f4  F[tl, c', c, k] = color[c', c] scale[c', k] (0 beyond rank[c'])
    B  nc^2 x L x Kc   i1  the codec tiles' basis rows, transposed: B[tl, l, k] (0 beyond the
                           tile's rows); k innermost, the loop the kernels run
    Q  T x T x Ks      i1  per pixel the coefficients q[c', k] of row 0 (K0 wide), 1, 2 in turn
                           (0 beyond the tile's rank[c'])

which regroups ``srf.codec``'s decoder: pixel (i, j) of the chunk under light weights w (L, 3) is
``R(i, j, c) = sum_c' sum_{k < rank[c']} q[i, j, c', k] F[c', c, k] P[c, k]`` with the codec
tile's light sum ``P[c, k] = sum_l B[l, k] w[l, c]``. The execution decodes the integers as it
goes, so a slot holds a fraction of the bytes a float decode would (and a chunk of low rank a
fraction of the largest slot).

Operations (after merging): op m looks up view cam[m] at continuous image position
(x[m], y[m]) (pixel (i, j) has its center at (j + 0.5, i + 0.5)) with the light entries
``ent_start[g] <= e < ent_start[g + 1]`` of its entry group g = op_ent[m] (g = m, except where
per-pixel look-ups share one surfel's entries among its pixels): light ``ent_light[e]``, RGB
weight ``ent_w[e]``.
Its bilinear corners q = 0..3 are pixels (i0 + q // 2, j0 + q % 2); corners outside the image
or of zero bilinear weight are dropped. A *fragment* is (op, chunk, corner bit mask): the corners
of one op that fall into one chunk. A fragment f returns ``num[f, c] = sum_q b_q sum_e
w[e, c] R_{l_e}(corner q, c)`` and ``den[f] = sum_q b_q m_q``; the op's value is
``sum num / sum den`` over its fragments (the images are premultiplied by coverage m, so this is
the mask-renormalized bilinear sample of the un-premultiplied image).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from srf._kernels.codec import _row_coefs, unpack_slots
from srf._kernels.pool import run_ranges
from srf._kernels.prefetch import prefetch

# --------------------------------------------------------------------------------------------
# bilinear corners and fragments
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _corner_base(x, y):
    """Top-left corner (i0, j0) and fractions (fy, fx) of the bilinear footprint at (x, y)."""
    xs = np.float64(x) - 0.5
    ys = np.float64(y) - 0.5
    j0 = math.floor(xs)
    i0 = math.floor(ys)
    return int(i0), int(j0), ys - i0, xs - j0


@numba.njit(cache=True, inline="always")
def _corner_weight(q, fy, fx):
    wy = fy if (q >> 1) else 1.0 - fy
    wx = fx if (q & 1) else 1.0 - fx
    return wy * wx


@numba.njit(cache=True, nogil=True)
def _op_fragments_range(m0, m1, cam, x, y, H, W, T, nty, ntx, chunk, mask, count):
    """Ops m0 <= m < m1 of :func:`op_fragments` into chunk, mask, count."""
    for m in range(m0, m1):
        xs = np.float64(x[m]) - 0.5
        ys = np.float64(y[m]) - 0.5
        if not (xs > -1.0 and xs < W and ys > -1.0 and ys < H):
            continue
        i0, j0, fy, fx = _corner_base(x[m], y[m])
        n = 0
        for q in range(4):
            i = i0 + (q >> 1)
            j = j0 + (q & 1)
            if i < 0 or i >= H or j < 0 or j >= W or _corner_weight(q, fy, fx) <= 0.0:
                continue
            ch = (cam[m] * nty + i // T) * ntx + j // T
            found = -1
            for f in range(n):
                if chunk[m, f] == ch:
                    found = f
            if found < 0:
                chunk[m, n] = ch
                mask[m, n] = 1 << q
                n += 1
            else:
                mask[m, found] |= 1 << q
        count[m] = n


def op_fragments(cam, x, y, H, W, T, nty, ntx):
    """Split each op's bilinear footprint by chunk.

    cam (M,) i4, x, y (M,) f4 (finite). Returns chunk (M, 4) i4 (-1 padding), mask (M, 4) u1
    (bit q set: corner q belongs to that fragment) and count (M,) i4, fragments in order of their
    first corner. Positions with x - 0.5 or y - 0.5 outside (-1, W) x (-1, H) give no fragment.
    """
    M = cam.shape[0]
    chunk = np.full((M, 4), -1, np.int32)
    mask = np.zeros((M, 4), np.uint8)
    count = np.zeros(M, np.int32)
    run_ranges(_op_fragments_range, 0, M, cam, x, y, H, W, T, nty, ntx, chunk, mask, count)
    return chunk, mask, count


@numba.njit(cache=True, nogil=True)
def compact_fragments(chunk, mask, count):
    """The fragments of :func:`op_fragments` in op order, without the padding: chunk (F,) i4,
    mask (F,) u1, op (F,) i8 and the ops' offsets start (M + 1,) i8 (op m's fragments are
    start[m]:start[m + 1]). chunk, mask (M, 4), count (M,) as op_fragments returns them (an op's
    fragments are its first count[m] columns)."""
    M = count.shape[0]
    start = np.empty(M + 1, np.int64)
    start[0] = 0
    for m in range(M):
        start[m + 1] = start[m] + count[m]
    F = start[M]
    ch = np.empty(F, np.int32)
    mk = np.empty(F, np.uint8)
    op = np.empty(F, np.int64)
    for m in range(M):
        s = start[m]
        for f in range(count[m]):
            ch[s + f] = chunk[m, f]
            mk[s + f] = mask[m, f]
            op[s + f] = m
    return ch, mk, op, start


def compact_fragments_ref(chunk, mask, count):
    """NumPy twin of :func:`compact_fragments`."""
    valid = chunk >= 0
    start = np.zeros(len(count) + 1, np.int64)
    np.cumsum(count, out=start[1:])
    return chunk[valid], mask[valid], np.repeat(np.arange(len(count), dtype=np.int64), count), start


@numba.njit(cache=True)
def _int_range(a):
    lo = np.int64(0)
    hi = np.int64(-1)
    if a.shape[0]:
        lo = np.int64(a[0])
        hi = np.int64(a[0])
        for i in range(1, a.shape[0]):
            v = np.int64(a[i])
            if v < lo:
                lo = v
            if v > hi:
                hi = v
    return lo, hi


@numba.njit(cache=True)
def _all_finite(a):
    for i in range(a.shape[0]):
        if not math.isfinite(a[i]):
            return False
    return True


@numba.njit(cache=True)
def scan_merged(surfel, cam, ent_light, ent_of, ent_start, x, y, ent_w):
    """What :meth:`srf.render.ops.MergedOps.check` tests, in one pass over each array (linear
    reads only: safe on any values): lo, hi (4,) i8 the smallest and largest surfel, cam,
    ent_light and ent_of (0, -1 where empty); whether ent_start is non-decreasing; whether x, y
    and ent_w (flattened) are all finite. Arrays 1-D (ent_w raveled)."""
    lo = np.zeros(4, np.int64)
    hi = np.zeros(4, np.int64)
    lo[0], hi[0] = _int_range(surfel)
    lo[1], hi[1] = _int_range(cam)
    lo[2], hi[2] = _int_range(ent_light)
    lo[3], hi[3] = _int_range(ent_of)
    mono = True
    for i in range(1, ent_start.shape[0]):
        if ent_start[i] < ent_start[i - 1]:
            mono = False
            break
    return lo, hi, mono, _all_finite(x), _all_finite(y), _all_finite(ent_w)


def scan_merged_ref(surfel, cam, ent_light, ent_of, ent_start, x, y, ent_w):
    """NumPy twin of :func:`scan_merged`."""
    def rng(a):
        return (int(a.min()), int(a.max())) if a.size else (0, -1)
    r = [rng(a) for a in (surfel, cam, ent_light, ent_of)]
    lo = np.array([a for a, _ in r], np.int64)
    hi = np.array([b for _, b in r], np.int64)
    return (lo, hi, bool(np.all(np.diff(ent_start) >= 0)), bool(np.all(np.isfinite(x))),
            bool(np.all(np.isfinite(y))), bool(np.all(np.isfinite(ent_w))))


def _corners_ref(x, y):
    xs = np.asarray(x, np.float64) - 0.5
    ys = np.asarray(y, np.float64) - 0.5
    j0 = np.floor(xs)
    i0 = np.floor(ys)
    return i0.astype(np.int64), j0.astype(np.int64), ys - i0, xs - j0


def _corner_weights_ref(fy, fx):
    """(M,) fractions -> (M, 4) bilinear weights of corners q = 0..3."""
    return np.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], axis=1)


def op_fragments_ref(cam, x, y, H, W, T, nty, ntx):
    """NumPy twin of :func:`op_fragments`."""
    M = len(cam)
    xs = np.asarray(x, np.float64) - 0.5
    ys = np.asarray(y, np.float64) - 0.5
    inside = (xs > -1) & (xs < W) & (ys > -1) & (ys < H)
    xs = np.where(inside, xs, 0.0)
    ys = np.where(inside, ys, 0.0)
    i0, j0, fy, fx = _corners_ref(xs + 0.5, ys + 0.5)
    q = np.arange(4)
    i = i0[:, None] + q // 2
    j = j0[:, None] + q % 2
    ok = inside[:, None] & (i >= 0) & (i < H) & (j >= 0) & (j < W) & (_corner_weights_ref(fy, fx) > 0)
    ch = np.where(ok, (np.asarray(cam, np.int64)[:, None] * nty + i // T) * ntx + j // T, -1)
    chunk = np.full((M, 4), -1, np.int32)
    mask = np.zeros((M, 4), np.uint8)
    count = np.zeros(M, np.int32)
    rows = np.arange(M)
    for qq in range(4):
        c = ch[:, qq]
        prev = (ch[:, :qq] == c[:, None]).any(axis=1) if qq else np.zeros(M, bool)
        new = (c >= 0) & ~prev
        chunk[rows[new], count[new]] = c[new]
        count += new
        # the fragment of corner qq: the slot holding its chunk
        slot = np.argmax(chunk == c[:, None], axis=1)
        sel = c >= 0
        mask[rows[sel], slot[sel]] |= np.uint8(1 << qq)
    return chunk, mask, count


# --------------------------------------------------------------------------------------------
# sorting and merging
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def counting_sort(keys, n_bins):
    """Stable sort of integer keys in [0, n_bins). Returns order (n,) i8 and starts (n_bins + 1,)
    i8: the sorted positions of key k are starts[k] <= p < starts[k + 1]."""
    n = keys.shape[0]
    starts = np.zeros(n_bins + 1, np.int64)
    for i in range(n):
        starts[keys[i] + 1] += 1
    for k in range(n_bins):
        starts[k + 1] += starts[k]
    pos = starts[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        k = keys[i]
        order[pos[k]] = i
        pos[k] += 1
    return order, starts


def counting_sort_ref(keys, n_bins):
    """NumPy twin of :func:`counting_sort`."""
    keys = np.asarray(keys, np.int64)
    starts = np.concatenate([[0], np.cumsum(np.bincount(keys, minlength=n_bins))]).astype(np.int64)
    return np.argsort(keys, kind="stable").astype(np.int64), starts


@numba.njit(cache=True)
def merge_ops(surfel, cam, x, y, light, rgb, n_surfels, n_views, n_lights):
    """Merge ops that share (surfel, camera, x, y) into one op with several light entries.

    Ops are ordered by (surfel, camera) (stable); a group is a run of equal (surfel, cam, x, y)
    in that order. Within a group, entries of the same light are summed (float64) and listed by
    increasing light. Returns first (G,) i8 (index of each group's first op, for its surfel,
    camera and position), ent_start (G + 1,) i8, ent_light (E,) i4, ent_w (E, 3) f4.
    """
    M = surfel.shape[0]
    o1, _ = counting_sort(cam, n_views)
    s1 = np.empty(M, np.int64)
    for i in range(M):
        s1[i] = surfel[o1[i]]
    o2, _ = counting_sort(s1, n_surfels)
    perm = np.empty(M, np.int64)
    for i in range(M):
        perm[i] = o1[o2[i]]
    first = np.empty(M, np.int64)
    ent_start = np.empty(M + 1, np.int64)
    ent_light = np.empty(M, np.int32)
    ent_w = np.empty((M, 3), np.float32)
    acc = np.zeros((n_lights, 3), np.float64)
    seen = np.full(n_lights, -1, np.int64)
    touched = np.empty(n_lights, np.int64)
    G = 0
    E = 0
    i = 0
    while i < M:
        a = perm[i]
        nt = 0
        j = i
        while j < M:
            b = perm[j]
            if surfel[b] != surfel[a] or cam[b] != cam[a] or x[b] != x[a] or y[b] != y[a]:
                break
            lt = light[b]
            if seen[lt] != G:
                seen[lt] = G
                touched[nt] = lt
                nt += 1
                acc[lt, 0] = 0.0
                acc[lt, 1] = 0.0
                acc[lt, 2] = 0.0
            acc[lt, 0] += rgb[b, 0]
            acc[lt, 1] += rgb[b, 1]
            acc[lt, 2] += rgb[b, 2]
            j += 1
        for u in range(1, nt):  # insertion sort: a group has few lights
            v = touched[u]
            w = u - 1
            while w >= 0 and touched[w] > v:
                touched[w + 1] = touched[w]
                w -= 1
            touched[w + 1] = v
        first[G] = a
        ent_start[G] = E
        for u in range(nt):
            lt = touched[u]
            ent_light[E] = lt
            ent_w[E, 0] = acc[lt, 0]
            ent_w[E, 1] = acc[lt, 1]
            ent_w[E, 2] = acc[lt, 2]
            E += 1
        G += 1
        i = j
    ent_start[G] = E
    return first[:G].copy(), ent_start[: G + 1].copy(), ent_light[:E].copy(), ent_w[:E].copy()


def merge_ops_ref(surfel, cam, x, y, light, rgb, n_surfels, n_views, n_lights):
    """NumPy twin of :func:`merge_ops`."""
    M = len(surfel)
    if M == 0:
        return (np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int32),
                np.zeros((0, 3), np.float32))
    perm = np.lexsort((cam, surfel))  # stable: by surfel, then camera, then input order
    s, c, xx, yy = surfel[perm], cam[perm], x[perm], y[perm]
    new = np.ones(M, bool)
    new[1:] = (s[1:] != s[:-1]) | (c[1:] != c[:-1]) | (xx[1:] != xx[:-1]) | (yy[1:] != yy[:-1])
    group = np.cumsum(new) - 1
    first = perm[new].astype(np.int64)
    key = group.astype(np.int64) * n_lights + light[perm]
    uniq, inv = np.unique(key, return_inverse=True)
    w = np.zeros((len(uniq), 3), np.float64)
    np.add.at(w, inv, rgb[perm].astype(np.float64))
    counts = np.bincount(uniq // n_lights, minlength=len(first))
    ent_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return first, ent_start, (uniq % n_lights).astype(np.int32), w.astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _scatter_light_weights_range(s0, s1, dense, light, w, rgb):
    """Surfels s0 <= s < s1 of :func:`scatter_light_weights`."""
    k = light.shape[1]
    for s in range(s0, s1):
        for q in range(k):
            j = light[s, q]
            if j >= 0:
                for c in range(3):
                    dense[s, j, c] += np.float64(w[s, q]) * np.float64(rgb[s, c])


def scatter_light_weights(dense, light, w, rgb):
    """dense[s, light[s, k], c] += w[s, k] * rgb[s, c] for valid (light >= 0) entries, in
    place: dense (n, L, 3) f8, light (n, k) i4, w (n, k) f4, rgb (n, 3) f4 (one new light's ULR
    light weights and its intensity at each surfel)."""
    run_ranges(_scatter_light_weights_range, 0, light.shape[0], dense, light, w, rgb)


def scatter_light_weights_ref(dense, light, w, rgb):
    """NumPy twin of :func:`scatter_light_weights`."""
    s, q = np.nonzero(light >= 0)
    np.add.at(dense, (s, light[s, q]), w[s, q, None].astype(np.float64) * rgb[s].astype(np.float64))


@numba.njit(cache=True, nogil=True)
def _dense_count_range(s0, s1, dense, cam, w, nnz, nop):
    """Surfels s0 <= s < s1 of :func:`dense_merged_ops`: their lights of nonzero weight and ops."""
    L = dense.shape[1]
    kc = cam.shape[1]
    for s in range(s0, s1):
        c = 0
        for j in range(L):
            if dense[s, j, 0] != 0 or dense[s, j, 1] != 0 or dense[s, j, 2] != 0:
                c += 1
        nnz[s] = c
        o = 0
        if c > 0:
            for q in range(kc):
                if cam[s, q] >= 0 and w[s, q] > 0:
                    o += 1
        nop[s] = o


@numba.njit(cache=True, nogil=True)
def _dense_fill_range(s0, s1, dense, cam, w, xy, nnz, op0, e0, grp, op_surfel, op_cam, op_x, op_y, op_ent, op_w,
                      ent_start, ent_light, ent_w):
    """Surfels s0 <= s < s1 of :func:`dense_merged_ops`: their ops at op0[s], their entry group
    grp[s] with its entries at e0[s]."""
    L = dense.shape[1]
    kc = cam.shape[1]
    for s in range(s0, s1):
        if nnz[s] == 0 or op0[s + 1] == op0[s]:
            continue
        h = grp[s]
        e = e0[s]
        ent_start[h] = e
        for j in range(L):
            if dense[s, j, 0] != 0 or dense[s, j, 1] != 0 or dense[s, j, 2] != 0:
                ent_light[e] = j
                ent_w[e, 0] = dense[s, j, 0]
                ent_w[e, 1] = dense[s, j, 1]
                ent_w[e, 2] = dense[s, j, 2]
                e += 1
        g = op0[s]
        for q in range(kc):
            if cam[s, q] < 0 or not w[s, q] > 0:
                continue
            op_surfel[g] = s
            op_cam[g] = cam[s, q]
            op_x[g] = xy[s, q, 0]
            op_y[g] = xy[s, q, 1]
            op_ent[g] = h
            op_w[g] = w[s, q]
            g += 1


@numba.njit(cache=True)
def _dense_offsets(nop, nnz):
    """Each surfel's first op, first entry and entry group (n + 1,) i8 each (the last: the
    totals); a surfel has a group when it has ops."""
    n = nop.shape[0]
    op0 = np.zeros(n + 1, np.int64)
    e0 = np.zeros(n + 1, np.int64)
    grp = np.zeros(n + 1, np.int64)
    for s in range(n):
        op0[s + 1] = op0[s] + nop[s]
        has = 1 if nop[s] > 0 else 0
        e0[s + 1] = e0[s] + has * nnz[s]
        grp[s + 1] = grp[s] + has
    return op0, e0, grp


def dense_merged_ops(dense, cam, w, xy):
    """Merged operations straight from per-surfel light weights (no raw ops to sort and merge).

    dense (n, L, 3) f4 per-surfel RGB weights over the shared acquisition lights; cam (n, kc) i4
    selected cameras (-1 padding), w (n, kc) f4 their weights, xy (n, kc, 2) f4 positions. One
    op per (surfel, slot) with cam >= 0 and w > 0, surfel-major then slot order; one entry group
    per surfel with ops, shared by them: the surfel's lights with a nonzero weight, increasing,
    ``ent_w = dense[s, j]``, and each op's weight ``op_w = w[s, slot]`` (an op's light weights
    are op_w times its group's: the camera's ULR weight is factored out, so a surfel's entries
    are stored once, not once per camera). Returns op_surfel (G,) i4, op_cam (G,) i4, op_x, op_y
    (G,) f4, ent_start (H + 1,) i8, ent_light (E,) i4, ent_w (E, 3) f4, op_ent (G,) i8, op_w
    (G,) f4.
    """
    n = dense.shape[0]
    nnz = np.zeros(n, np.int64)
    nop = np.zeros(n, np.int64)
    run_ranges(_dense_count_range, 0, n, dense, cam, w, nnz, nop)
    op0, e0, grp = _dense_offsets(nop, nnz)
    G = int(op0[n])
    E = int(e0[n])
    H = int(grp[n])
    op_surfel = np.empty(G, np.int32)
    op_cam = np.empty(G, np.int32)
    op_x = np.empty(G, np.float32)
    op_y = np.empty(G, np.float32)
    op_ent = np.empty(G, np.int64)
    op_w = np.empty(G, np.float32)
    ent_start = np.empty(H + 1, np.int64)
    ent_light = np.empty(E, np.int32)
    ent_w = np.empty((E, 3), np.float32)
    ent_start[H] = E
    run_ranges(_dense_fill_range, 0, n, dense, cam, w, xy, nnz, op0, e0, grp, op_surfel, op_cam, op_x, op_y,
               op_ent, op_w, ent_start, ent_light, ent_w)
    return op_surfel, op_cam, op_x, op_y, ent_start, ent_light, ent_w, op_ent, op_w


def dense_merged_ops_ref(dense, cam, w, xy):
    """NumPy twin of :func:`dense_merged_ops`."""
    n, L, _ = dense.shape
    lit = np.any(dense != 0, axis=2)                     # (n, L)
    ok = (cam >= 0) & (w > 0) & lit.any(axis=1)[:, None]  # (n, kc)
    s, q = np.nonzero(ok)                                 # surfel-major, then slot
    has = ok.any(axis=1)
    su = np.flatnonzero(has)                              # the surfels with a group, in order
    grp_of = np.cumsum(has) - 1
    per = lit.sum(axis=1)[su]
    ent_start = np.concatenate([[0], np.cumsum(per)]).astype(np.int64)
    sj, jj = np.nonzero(lit[su])                          # group-major, lights increasing
    ent_light = jj.astype(np.int32)
    ent_w = dense[su[sj], jj].astype(np.float32).reshape(-1, 3)
    return (s.astype(np.int32), cam[s, q].astype(np.int32), xy[s, q, 0].astype(np.float32),
            xy[s, q, 1].astype(np.float32), ent_start, ent_light, ent_w,
            grp_of[s].astype(np.int64), w[s, q].astype(np.float32))


# --------------------------------------------------------------------------------------------
# the chunk cache: an arena of variable-size slots, first in first out, and batches
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _evict_front(off, ring, st, R):
    """Evict the oldest resident chunk (the ring's front); returns its id."""
    c = ring[st[1]]
    off[c] = -1
    st[1] = (st[1] + 1) % R
    st[2] -= 1
    return c


@numba.njit(cache=True)
def arena_access(access, size, off, ring, st, max_reads):
    """Run a sequence of chunk accesses through the arena cache, updating its state, and cut it
    into batches that can load all their chunks first and then run in parallel.

    access (A,) chunk ids; size (n_chunks,) i8 each chunk's slot bytes; state: off (n_chunks,)
    i8 each chunk's byte offset in the arena (-1: not resident), ring (R,) i4 the resident
    chunks in load order from ring[st[1]] (the oldest), st (4,) i8 = (head: where the next load
    goes, front, count, capacity in bytes). A miss loads at head, evicting the oldest chunks in
    its way; past the arena's end it wraps to 0, evicting the chunks between head and the end
    first (they are the oldest). A batch never evicts a chunk one of its own accesses uses,
    and loads at most max_reads chunks.
    Returns offset (A,) i8, miss (A,) bool and batch starts (B + 1,) i8.
    """
    A = access.shape[0]
    R = ring.shape[0]
    pos = np.empty(A, np.int64)
    miss = np.zeros(A, np.bool_)
    stamp = np.full(off.shape[0], -1, np.int64)
    starts = np.empty(A + 1, np.int64)
    nb = 0
    starts[0] = 0
    reads = 0
    for a in range(A):
        ch = access[a]
        if off[ch] < 0:
            need = size[ch]
            if reads >= max_reads and a > starts[nb]:
                nb += 1
                starts[nb] = a
                reads = 0
            if st[0] + need > st[3]:
                # wrap: the chunks between head and the end are the oldest
                while st[2] > 0 and off[ring[st[1]]] >= st[0]:
                    if stamp[ring[st[1]]] == nb:
                        nb += 1
                        starts[nb] = a
                        reads = 0
                    _evict_front(off, ring, st, R)
                st[0] = 0
            while st[2] > 0 and st[0] <= off[ring[st[1]]] < st[0] + need:
                if stamp[ring[st[1]]] == nb:
                    nb += 1
                    starts[nb] = a
                    reads = 0
                _evict_front(off, ring, st, R)
            off[ch] = st[0]
            ring[(st[1] + st[2]) % R] = ch
            st[2] += 1
            st[0] += need
            miss[a] = True
            reads += 1
        pos[a] = off[ch]
        stamp[ch] = nb
    if A > 0:
        nb += 1
    starts[nb] = A
    return pos, miss, starts[: nb + 1].copy()


def arena_access_ref(access, size, off, ring, st, max_reads):
    """Plain-Python twin of :func:`arena_access` (a deque of resident chunks)."""
    from collections import deque

    R = len(ring)
    q = deque(int(ring[(st[1] + i) % R]) for i in range(st[2]))
    head, cap = int(st[0]), int(st[3])
    pos, miss, starts = [], [], [0]
    batch: set[int] = set()
    reads = 0
    evicted = 0

    def cut(a):
        nonlocal reads
        if starts[-1] != a:
            starts.append(a)
        batch.clear()
        reads = 0

    for a, ch in enumerate(int(c) for c in access):
        m = off[ch] < 0
        if m:
            need = int(size[ch])
            if reads >= max_reads and a > starts[-1]:
                cut(a)
            if head + need > cap:
                while q and off[q[0]] >= head:
                    if q[0] in batch:
                        cut(a)
                    off[q.popleft()] = -1
                    evicted += 1
                head = 0
            while q and head <= off[q[0]] < head + need:
                if q[0] in batch:
                    cut(a)
                off[q.popleft()] = -1
                evicted += 1
            off[ch] = head
            q.append(ch)
            head += need
            reads += 1
        pos.append(int(off[ch]))
        miss.append(m)
        batch.add(ch)
    if len(access):
        starts.append(len(access))
    front = (int(st[1]) + evicted) % R
    for i, c in enumerate(q):
        ring[(front + i) % R] = c
    st[0], st[1], st[2] = head, front, len(q)
    return np.asarray(pos, np.int64), np.asarray(miss, bool), np.asarray(starts, np.int64)


# --------------------------------------------------------------------------------------------
# decoding chunks into cache slots
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _slot_bases(o, K0, K1, K2, T, nc, L):
    """Where the parts of a slot at byte offset o start: (R, M, F) as 32-bit word indices,
    (B, Q) as byte indices (layout in the module docstring)."""
    Kc = max(K0, K1, K2)
    n2 = nc * nc
    wR = o // 4
    wM = wR + 3 * n2
    wF = wM + T * T
    bB = 4 * (wF + 9 * n2 * Kc)
    bQ = bB + n2 * L * Kc
    return wR, wM, wF, bB, bQ


@numba.njit(cache=True)
def _slot_of(o, widths, ch, T, nc, L):
    """Chunk ch's row widths, Kc, Ks and its slot's part offsets (:func:`_slot_bases`)."""
    K0 = widths[ch, 0]
    K1 = widths[ch, 1]
    K2 = widths[ch, 2]
    wR, wM, wF, bB, bQ = _slot_bases(o, K0, K1, K2, T, nc, L)
    return K0, K1, K2, max(K0, K1, K2), K0 + K1 + K2, wR, wM, wF, bB, bQ


@numba.njit(cache=True, inline="always")
def _decode_chunk(b, coef, basis, scale, color, rank, wide, mask, chunks, offs, widths, A8, Af, Ai, q):
    """Decode chunk b (id chunks[b]) into the arena at byte offset offs[b]; q (Ke,) f4 is scratch."""
    T = coef.shape[1]
    nc = basis.shape[1]
    L = basis.shape[4]
    t = T // nc
    K0, K1, K2, Kc, Ks, wR, wM, wF, bB, bQ = _slot_of(offs[b], widths, chunks[b], T, nc, L)
    cb = coef[b]
    for cy in range(nc):
        for cx in range(nc):
            tl = cy * nc + cx
            Rt = max(rank[b, cy, cx, 0], rank[b, cy, cx, 1], rank[b, cy, cx, 2])
            for cc in range(3):
                Ai[wR + tl * 3 + cc] = rank[b, cy, cx, cc]
            for l in range(L):
                for k in range(Kc):
                    A8[bB + (tl * L + l) * Kc + k] = basis[b, cy, cx, k, l] if k < Rt else 0
            for cc in range(3):
                r = rank[b, cy, cx, cc]
                for c in range(3):
                    for k in range(Kc):
                        Af[wF + ((tl * 3 + cc) * 3 + c) * Kc + k] = (
                            color[b, cy, cx, cc, c] * scale[b, cy, cx, cc, k] if k < r else 0.0)
            for i in range(cy * t, cy * t + t):
                for j in range(cx * t, cx * t + t):
                    Af[wM + i * T + j] = mask[b, i, j]
                    at = bQ + (i * T + j) * Ks
                    for cc in range(3):
                        r = rank[b, cy, cx, cc]
                        Kr = K0 if cc == 0 else (K1 if cc == 1 else K2)
                        if r > 0:
                            _row_coefs(cb, i, j, cc, r, wide[b, cy, cx, cc], q)
                        for k in range(Kr):
                            A8[at + k] = np.int8(q[k]) if k < r else 0
                        at += Kr


@numba.njit(cache=True, nogil=True)
def _decode_range(b0, b1, coef, basis, scale, color, rank, wide, mask, chunks, offs, widths, A8, Af, Ai):
    """Decode chunks b0 <= b < b1 of the batch (:func:`decode_chunks`'s arguments)."""
    q = np.zeros(max(coef.shape[4], 1), np.float32)
    for b in range(b0, b1):
        _decode_chunk(b, coef, basis, scale, color, rank, wide, mask, chunks, offs, widths, A8, Af, Ai, q)


def decode_chunks(coef, basis, scale, color, rank, wide, mask, chunks, offs, widths, A8, Af, Ai):
    """Decode n chunks into their arena slots (layout in the module docstring), in parallel
    (:func:`srf._kernels.pool.run_ranges`: parts of the batch on Numba's thread count).

    coef (n, T, T, 3, Kc) i1, basis (n, nc, nc, Kc, L) i1, scale (n, nc, nc, 3, Kc) f4, color
    (n, nc, nc, 3, 3) f4, rank / wide (n, nc, nc, 3) u1, mask (n, T, T) f4, with Kc = Ke slots
    (the store's slots beyond its largest rank are empty, so readers trim them); chunks (n,) i4
    their ids, offs (n,) i8 their slots' byte offsets; widths (n_chunks, 3) i4 the row widths;
    A8, Af, Ai: the arena as int8, float32 and int32.
    """
    run_ranges(_decode_range, 0, coef.shape[0], coef, basis, scale, color, rank, wide, mask, chunks, offs,
               widths, A8, Af, Ai)


def decode_chunks_serial(coef, basis, scale, color, rank, wide, mask, chunks, offs, widths, A8, Af, Ai):
    """:func:`decode_chunks` on the calling thread (the same kernel), for a batch too small to
    pay a parallel launch."""
    _decode_range(0, coef.shape[0], coef, basis, scale, color, rank, wide, mask, chunks, offs, widths, A8, Af, Ai)


def slot_arrays_ref(A8, Af, Ai, o, w, T, nc, L):
    """The slot at byte offset o with row widths w = (K0, K1, K2) as dense arrays: Q (T, T, 3,
    Kc) i1 (each row zero beyond its width), B (nc, nc, L, Kc) i1, F (nc, nc, 3, 3, Kc) f4,
    M (T, T) f4, R (nc, nc, 3) i4, with Kc = max(w); views where the layout allows."""
    K0, K1, K2 = (int(x) for x in w)
    Kc, Ks = max(K0, K1, K2), K0 + K1 + K2
    n2 = nc * nc
    wR, wM, wF, bB, bQ = _slot_bases.py_func(int(o), K0, K1, K2, T, nc, L)  # the layout, as Python
    R = Ai[wR:wM].reshape(nc, nc, 3)
    M = Af[wM:wF].reshape(T, T)
    F = Af[wF:wF + 9 * n2 * Kc].reshape(nc, nc, 3, 3, Kc)
    B = A8[bB:bQ].reshape(nc, nc, L, Kc)
    rows = A8[bQ:bQ + T * T * Ks].reshape(T, T, Ks)
    Q = np.zeros((T, T, 3, Kc), np.int8)
    at = 0
    for cc, K in enumerate((K0, K1, K2)):
        Q[:, :, cc, :K] = rows[:, :, at:at + K]
        at += K
    return Q, B, F, M, R


def decode_chunks_ref(coef, basis, scale, color, rank, wide, mask, chunks, offs, widths, A8, Af, Ai):
    """NumPy twin of :func:`decode_chunks` (through ``srf.codec``'s slot unpacking)."""
    n, T = coef.shape[:2]
    nc = basis.shape[1]
    L = basis.shape[4]
    Kc_in = coef.shape[4]
    t = T // nc

    def per_pixel(a):  # (n, nc, nc, ...) -> (n, T, T, ...)
        return np.repeat(np.repeat(a, t, axis=1), t, axis=2)

    q = unpack_slots(coef, per_pixel(rank), per_pixel(wide))  # (n, T, T, 3, Kc_in), 0 beyond rank
    live = np.arange(Kc_in) < rank[..., None]  # (n, nc, nc, 3, Kc_in)
    F = np.where(live[..., None, :], color[..., :, :, None] * scale[..., :, None, :], 0.0)
    Rt = rank.max(axis=3)
    B = np.where(np.arange(Kc_in)[:, None] < Rt[..., None, None], basis, 0)  # (n, nc, nc, Kc_in, L)
    for b in range(n):
        w = widths[chunks[b]]
        K0, K1, K2 = (int(x) for x in w)
        Kc, Ks = max(K0, K1, K2), K0 + K1 + K2
        n2 = nc * nc
        wR, wM, wF, bB, bQ = _slot_bases.py_func(int(offs[b]), K0, K1, K2, T, nc, L)
        Ai[wR:wM] = rank[b].astype(np.int32).ravel()
        Af[wM:wF] = mask[b].ravel()
        Fb = np.zeros((nc, nc, 3, 3, Kc), np.float32)
        Fb[..., :min(Kc, Kc_in)] = F[b][..., :Kc]
        Af[wF:wF + 9 * n2 * Kc] = Fb.ravel()
        Bb = np.zeros((nc, nc, L, Kc), np.int8)
        Bb[..., :min(Kc, Kc_in)] = np.swapaxes(B[b], 2, 3)[..., :Kc]
        A8[bB:bQ] = Bb.ravel()
        rows = np.concatenate([q[b, :, :, cc, :K] for cc, K in enumerate((K0, K1, K2))], axis=-1)
        A8[bQ:bQ + T * T * Ks] = rows.astype(np.int8).ravel()


# --------------------------------------------------------------------------------------------
# executing fragments against resident chunks
# --------------------------------------------------------------------------------------------


#: How many fragments ahead the execution prefetches an entry group's offsets and its entries
#: (far enough to cover a memory latency, near enough to stay in the L1 cache).
PF_ENTRIES = 4
PF_START = 12


@numba.njit(cache=True, fastmath=True, inline="always")
def _exec_range(a0, a1, pos_frag, pos_off, frag_op, frag_chunk, frag_mask, op_x, op_y, op_ent,
                ent_start, ent_light, ent_w, widths, A8, Af, Ai, T, nc, L, nty, ntx, num, den, P, G):
    """Execute the fragments at sorted positions a0 <= p < a1; P (3, Ke) and G (3, 3, Ke) f4
    are scratch."""
    t = T // nc
    # the key of the light sum in G: consecutive fragments of pixels that share a surfel's
    # entries in one codec tile (per-pixel look-ups) reuse it
    k_me = -1
    k_o = -1
    k_tl = -1
    ew = ent_w.reshape(ent_w.shape[0] * 3)
    for p in range(a0, a1):
        # the entry groups of later fragments lie anywhere in memory (chunk order is not their
        # order): fetch a group's offsets PF_START ahead and its entries PF_ENTRIES ahead
        if p + PF_START < a1:
            prefetch(ent_start, np.uint64(op_ent[frag_op[pos_frag[p + PF_START]]]))
        if p + PF_ENTRIES < a1:
            mq = op_ent[frag_op[pos_frag[p + PF_ENTRIES]]]
            e0 = ent_start[mq]
            e1 = ent_start[mq + 1]
            if e1 > e0:
                for e in range(e0, e1, 16):  # 16 entries: 3 lines of weights, 1 of lights
                    prefetch(ew, np.uint64(3 * e))
                    prefetch(ew, np.uint64(3 * e + 16))
                    prefetch(ew, np.uint64(3 * e + 32))
                    prefetch(ent_light, np.uint64(e))
                prefetch(ew, np.uint64(3 * e1 - 1))
        f = pos_frag[p]
        o = pos_off[p]
        m = frag_op[f]
        msk = frag_mask[f]
        ch = frag_chunk[f]
        K0, K1, K2, Kc, Ks, wR, wM, wF, bB, bQ = _slot_of(o, widths, ch, T, nc, L)
        oy = ((ch // ntx) % nty) * T
        ox = (ch % ntx) * T
        i0, j0, fy, fx = _corner_base(op_x[m], op_y[m])
        d = 0.0
        n0 = 0.0
        n1 = 0.0
        n2 = 0.0
        done = 0
        for q in range(4):
            if not (msk >> q) & 1:
                continue
            li = i0 + (q >> 1) - oy
            lj = j0 + (q & 1) - ox
            d += _corner_weight(q, fy, fx) * Af[np.uint64(wM + li * T + lj)]
            if (done >> q) & 1:
                continue
            tl = (li // t) * nc + lj // t
            r0 = Ai[np.uint64(wR + tl * 3)]
            r1 = Ai[np.uint64(wR + tl * 3 + 1)]
            r2 = Ai[np.uint64(wR + tl * 3 + 2)]
            R = max(r0, r1, r2)
            if R == 0:
                continue
            me = op_ent[m]
            if me != k_me or o != k_o or tl != k_tl:
                k_me = me
                k_o = o
                k_tl = tl
                # the light sum of this codec tile, P[c, k] = sum_e B[l_e, k] w[e, c] ...
                for k in range(R):
                    P[0, k] = np.float32(0.0)
                    P[1, k] = np.float32(0.0)
                    P[2, k] = np.float32(0.0)
                for e in range(ent_start[me], ent_start[me + 1]):
                    row = bB + (tl * L + ent_light[e]) * Kc
                    w0 = ent_w[e, 0]
                    w1 = ent_w[e, 1]
                    w2 = ent_w[e, 2]
                    for k in range(R):
                        bl = np.float32(A8[np.uint64(row + k)])
                        P[0, k] += bl * w0
                        P[1, k] += bl * w1
                        P[2, k] += bl * w2
                # ... and its colour rows, G[c', c, k] = F[c', c, k] P[c, k] (k < rank[c']:
                # the later rows keep few slots)
                for cc in range(3):
                    r = r0 if cc == 0 else (r1 if cc == 1 else r2)
                    for c in range(3):
                        fo = wF + ((tl * 3 + cc) * 3 + c) * Kc
                        for k in range(r):
                            G[cc, c, k] = Af[np.uint64(fo + k)] * P[c, k]
            # this corner and every later one of the fragment in the same codec tile use G
            for q2 in range(q, 4):
                if not (msk >> q2) & 1 or (done >> q2) & 1:
                    continue
                li2 = i0 + (q2 >> 1) - oy
                lj2 = j0 + (q2 & 1) - ox
                if (li2 // t) * nc + lj2 // t != tl:
                    continue
                done |= 1 << q2
                b = _corner_weight(q2, fy, fx)
                z0 = np.float32(0.0)
                z1 = np.float32(0.0)
                z2 = np.float32(0.0)
                at = bQ + (li2 * T + lj2) * Ks
                for cc in range(3):
                    r = r0 if cc == 0 else (r1 if cc == 1 else r2)
                    for k in range(r):  # one pass over the row: each coefficient read once
                        qv = np.float32(A8[np.uint64(at + k)])
                        z0 += qv * G[cc, 0, k]
                        z1 += qv * G[cc, 1, k]
                        z2 += qv * G[cc, 2, k]
                    at += K0 if cc == 0 else (K1 if cc == 1 else K2)
                n0 += b * z0
                n1 += b * z1
                n2 += b * z2
        num[f, 0] = n0
        num[f, 1] = n1
        num[f, 2] = n2
        den[f] = d


@numba.njit(cache=True, nogil=True, fastmath=True)
def _exec_blocks(blk0, blk1, p0, p1, n_blocks, pos_frag, pos_off, frag_op, frag_chunk, frag_mask, op_x,
                 op_y, op_ent, ent_start, ent_light, ent_w, widths, A8, Af, Ai, T, nc, L, nty, ntx, num, den):
    """Execute blocks blk0 <= blk < blk1 of the n_blocks equal blocks of the sorted positions
    p0 <= p < p1 (:func:`exec_fragments`'s arguments)."""
    Ke = max(1, np.max(widths)) if widths.size else 1
    P = np.empty((3, Ke), np.float32)
    G = np.empty((3, 3, Ke), np.float32)
    total = p1 - p0
    for blk in range(blk0, blk1):
        _exec_range(p0 + total * blk // n_blocks, p0 + total * (blk + 1) // n_blocks, pos_frag, pos_off,
                    frag_op, frag_chunk, frag_mask, op_x, op_y, op_ent, ent_start, ent_light, ent_w,
                    widths, A8, Af, Ai, T, nc, L, nty, ntx, num, den, P, G)


def exec_fragments(p0, p1, n_blocks, pos_frag, pos_off, frag_op, frag_chunk, frag_mask, op_x, op_y,
                   op_ent, ent_start, ent_light, ent_w, widths, A8, Af, Ai, T, nc, L, nty, ntx, num, den):
    """Execute the fragments at sorted positions p0 <= p < p1 (their chunks resident), in
    n_blocks blocks run in parallel (:func:`srf._kernels.pool.run_ranges`, each block a task).

    pos_frag (F,) fragment at each position, pos_off (F,) i8 the byte offset of its chunk's
    slot; frag_op, frag_chunk (F,), frag_mask (F,) u1; op_x, op_y (G,) f4; op_ent (G,) i8 the
    entry group of each op (ops may share one); entries, widths and the arena (A8, Af, Ai) as
    in the module docstring; T, nc, L the chunk side, codec tiles per side and lights.
    Writes num[f] (F, 3) f8 and den[f] (F,) f8 of every executed fragment f. Corners of one
    fragment in one codec tile share the light sum.
    """
    n_blocks = max(1, int(n_blocks))
    run_ranges(_exec_blocks, 0, n_blocks, p0, p1, n_blocks, pos_frag, pos_off, frag_op, frag_chunk,
               frag_mask, op_x, op_y, op_ent, ent_start, ent_light, ent_w, widths, A8, Af, Ai, T, nc, L,
               nty, ntx, num, den, parts=n_blocks)


def exec_fragments_serial(p0, p1, n_blocks, pos_frag, pos_off, frag_op, frag_chunk, frag_mask, op_x, op_y,
                          op_ent, ent_start, ent_light, ent_w, widths, A8, Af, Ai, T, nc, L, nty, ntx, num, den):
    """:func:`exec_fragments` on the calling thread (the same kernel, one block: n_blocks is
    ignored)."""
    _exec_blocks(0, 1, p0, p1, 1, pos_frag, pos_off, frag_op, frag_chunk, frag_mask, op_x, op_y, op_ent,
                 ent_start, ent_light, ent_w, widths, A8, Af, Ai, T, nc, L, nty, ntx, num, den)


def exec_fragments_ref(p0, p1, n_blocks, pos_frag, pos_off, frag_op, frag_chunk, frag_mask, op_x, op_y,
                       op_ent, ent_start, ent_light, ent_w, widths, A8, Af, Ai, T, nc, L, nty, ntx, num, den):
    """NumPy twin of :func:`exec_fragments` (n_blocks is ignored): the executed slots as dense
    arrays (:func:`slot_arrays_ref`), then the decode of every (fragment, corner, entry)."""
    t = T // nc
    f = np.asarray(pos_frag[p0:p1], np.int64)
    offs = np.asarray(pos_off[p0:p1], np.int64)
    uo, s = np.unique(offs, return_inverse=True)
    ch_of = {}
    for o, c in zip(offs, frag_chunk[f]):
        ch_of.setdefault(int(o), int(c))
    Ke = max(1, int(np.max(widths))) if widths.size else 1
    dense = [slot_arrays_ref(A8, Af, Ai, int(o), widths[ch_of[int(o)]], T, nc, L) for o in uo]

    def stack(i, shape_k):  # slots' part i, zero-padded to Ke along k
        out = []
        for d in dense:
            a = d[i]
            pad = [(0, 0)] * (a.ndim - 1) + [(0, Ke - a.shape[-1])] if shape_k else [(0, 0)] * a.ndim
            out.append(np.pad(a, pad))
        return np.stack(out) if out else np.zeros((0,))

    Qp, Bp, Fp = stack(0, True), stack(1, True), stack(2, True)
    Mp, Rp = stack(3, False), stack(4, False)
    m = frag_op[f]
    ch = frag_chunk[f].astype(np.int64)
    oy = ((ch // ntx) % nty) * T
    ox = (ch % ntx) * T
    i0, j0, fy, fx = _corners_ref(op_x[m], op_y[m])
    bw = _corner_weights_ref(fy, fx)  # (n, 4)
    # (fragment, corner) pairs
    a, qq = np.nonzero((frag_mask[f][:, None] >> np.arange(4)) & 1)
    li = i0[a] + qq // 2 - oy[a]
    lj = j0[a] + qq % 2 - ox[a]
    b = bw[a, qq]
    sa = s[a]
    dd = np.zeros(len(f))
    np.add.at(dd, a, b * Mp[sa, li, lj] if len(a) else 0.0)
    # (fragment, corner, light entry) triples
    ma = np.asarray(op_ent, np.int64)[m[a]]
    ne = ent_start[ma + 1] - ent_start[ma]
    pair = np.repeat(np.arange(len(a)), ne)
    e = np.arange(len(pair)) - np.repeat(np.cumsum(ne) - ne, ne) + np.repeat(ent_start[ma], ne)
    sp, ip, jp = sa[pair], li[pair], lj[pair]
    nn = np.zeros((len(f), 3))
    if len(pair):
        # the float decode Z[c, k] = sum_c' q[c', k] F[c', c, k] at each triple's corner
        Z = np.einsum("ndk,ndck->nck", Qp[sp, ip, jp].astype(np.float64),
                      Fp[sp, ip // t, jp // t].astype(np.float64))
        B = Bp[sp, ip // t, jp // t, ent_light[e]].astype(np.float64)  # (n3, Ke)
        v = np.einsum("nck,nk->nc", Z, B) * ent_w[e].astype(np.float64) * b[pair][:, None]
        np.add.at(nn, a[pair], v)
    num[f] = nn
    den[f] = dd


# --------------------------------------------------------------------------------------------
# accumulation into surfels
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def reduce_ops(frag_start, num, den, op_surfel, op_w, n_surfels, min_den):
    """Per op: value = op_w[m] sum num / sum den over its fragments frag_start[m] <= f <
    frag_start[m+1] (op_w (G,) f4 the op's weight, its entries' common factor), added to
    radiance[op_surfel[m]] when sum den > min_den (sequential: race-free, float64).
    Returns radiance (n_surfels, 3) f8, the number of ops that contributed nothing, which did
    (G,) bool, and each op's sum den (G,) f8 (its camera's coverage at the op's position: the
    bilinear sample of that camera's mask)."""
    G = op_surfel.shape[0]
    out = np.zeros((n_surfels, 3), np.float64)
    ok = np.zeros(G, np.bool_)
    dsum = np.zeros(G, np.float64)
    empty = 0
    for m in range(G):
        d = 0.0
        n0 = 0.0
        n1 = 0.0
        n2 = 0.0
        for f in range(frag_start[m], frag_start[m + 1]):
            d += den[f]
            n0 += num[f, 0]
            n1 += num[f, 1]
            n2 += num[f, 2]
        dsum[m] = d
        if d > min_den:
            sf = op_surfel[m]
            ww = np.float64(op_w[m])
            out[sf, 0] += n0 / d * ww
            out[sf, 1] += n1 / d * ww
            out[sf, 2] += n2 / d * ww
            ok[m] = True
        else:
            empty += 1
    return out, empty, ok, dsum


_LUMA = np.array([0.2126, 0.7152, 0.0722])


@numba.njit(cache=True, nogil=True)
def _group_weights_range(h0, h1, ent_start, ent_w, luma, out):
    """Groups h0 <= h < h1 of :func:`op_coverage`: the luminance of their entries' weights."""
    for h in range(h0, h1):
        acc = 0.0
        for e in range(ent_start[h], ent_start[h + 1]):
            acc += luma[0] * ent_w[e, 0] + luma[1] * ent_w[e, 1] + luma[2] * ent_w[e, 2]
        out[h] = acc


@numba.njit(cache=True)
def _coverage_reduce(op_den, op_surfel, op_ent, op_w, grp_w, n_surfels):
    num = np.zeros(n_surfels, np.float64)
    den = np.zeros(n_surfels, np.float64)
    for m in range(op_den.shape[0]):
        w = grp_w[op_ent[m]] * op_w[m]
        s = op_surfel[m]
        num[s] += w * min(op_den[m], 1.0)
        den[s] += w
    out = np.zeros(n_surfels, np.float32)
    for s in range(n_surfels):
        if den[s] > 0.0:
            out[s] = np.float32(num[s] / den[s])
    return out


def op_coverage(op_den, op_surfel, ent_start, ent_w, op_ent, op_w, n_surfels):
    """Per surfel (n_surfels,) f4: the mean of its operations' coverage sums op_den (G,) f8
    (:func:`reduce_ops`; at most 1 counts), weighted by each operation's weight, the luminance
    (Rec. 709) of its entry group's RGB weights (ent_start (H + 1,) i8, ent_w (E, 3) f4; op_ent
    (G,) i8 each op's group) times its op_w (G,) f4; 0 for a surfel without operations or
    weight."""
    grp_w = np.empty(len(ent_start) - 1, np.float64)
    run_ranges(_group_weights_range, 0, len(grp_w), ent_start, ent_w, _LUMA, grp_w)
    return _coverage_reduce(op_den, op_surfel, op_ent, op_w, grp_w, int(n_surfels))


def op_coverage_ref(op_den, op_surfel, ent_start, ent_w, op_ent, op_w, n_surfels):
    """NumPy twin of :func:`op_coverage`."""
    lum = np.asarray(ent_w, np.float64) @ _LUMA
    csum = np.concatenate([[0.0], np.cumsum(lum)])
    w = (csum[ent_start[1:]] - csum[ent_start[:-1]])[np.asarray(op_ent, np.int64)] * np.asarray(op_w, np.float64)
    num = np.bincount(op_surfel, weights=w * np.minimum(op_den, 1.0), minlength=n_surfels)
    den = np.bincount(op_surfel, weights=w, minlength=n_surfels)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / den, 0.0).astype(np.float32)


def reduce_ops_ref(frag_start, num, den, op_surfel, op_w, n_surfels, min_den):
    """NumPy twin of :func:`reduce_ops`."""
    G = len(op_surfel)
    op_of = np.repeat(np.arange(G), np.diff(frag_start))
    d = np.bincount(op_of, weights=den, minlength=G)
    n = np.stack([np.bincount(op_of, weights=num[:, c], minlength=G) for c in range(3)], axis=1)
    ok = d > min_den
    out = np.zeros((n_surfels, 3))
    np.add.at(out, op_surfel[ok], n[ok] / d[ok][:, None] * np.asarray(op_w, np.float64)[ok][:, None])
    return out, int(G - ok.sum()), ok, d
