"""Numba kernels of deferred shading (``srf.render.execute``), each with a reference twin ``*_ref``.

The twins are plain NumPy, except those of the two inherently sequential kernels (the LRU cache
simulation and the batch planner), which are plain Python loops. The tests compare them.

Geometry: V views of H x W pixels cut into pixel tiles (store chunks) of side T, each holding
nc x nc codec tiles of side t = T // nc; nty = H // T, ntx = W // T. A chunk is named by its id
``(v * nty + cy) * ntx + cx``.

Decoded chunks live in the slots of a cache (S slots; Ke = the store's largest rank), compact:
the codes' own 8-bit integers, unpacked, and the float factors per codec tile::

    Qp (S, T, T, 3, Ke)      i1  q[i, j, c', k]: coefficient k of colour row c' (0 beyond rank[c'])
    Bp (S, nc, nc, L, Ke)    i1  the codec tiles' basis rows, transposed: B[l, k] (0 beyond the
                                 tile's rows); both keep k innermost, the loop the kernels run
    Fp (S, nc, nc, 3, 3, Ke) f4  F[c', c, k] = color[c', c] scale[c', k] (0 beyond rank[c'])
    Mp (S, T, T)             f4  coverage
    Rp (S, nc, nc, 3)        i4  rank[c'] of each codec tile

which regroups ``srf.codec``'s decoder: pixel (i, j) of the chunk under light weights w (L, 3) is
``R(i, j, c) = sum_c' sum_{k < rank[c']} q[i, j, c', k] F[c', c, k] P[c, k]`` with the codec
tile's light sum ``P[c, k] = sum_l B[l, k] w[l, c]``. The execution decodes the integers as it
goes, so a slot holds a quarter of the bytes a float decode would.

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
from numba import prange

from srf._kernels.codec import _row_coefs, unpack_slots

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


@numba.njit(cache=True, parallel=True)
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
    for m in prange(M):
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
    return chunk, mask, count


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


@numba.njit(cache=True, parallel=True)
def scatter_light_weights(dense, light, w, rgb):
    """dense[s, light[s, k], c] += w[s, k] * rgb[s, c] for valid (light >= 0) entries, in
    place: dense (n, L, 3) f8, light (n, k) i4, w (n, k) f4, rgb (n, 3) f4 (one new light's ULR
    light weights and its intensity at each surfel)."""
    n, k = light.shape
    for s in prange(n):
        for q in range(k):
            j = light[s, q]
            if j >= 0:
                for c in range(3):
                    dense[s, j, c] += np.float64(w[s, q]) * np.float64(rgb[s, c])


def scatter_light_weights_ref(dense, light, w, rgb):
    """NumPy twin of :func:`scatter_light_weights`."""
    s, q = np.nonzero(light >= 0)
    np.add.at(dense, (s, light[s, q]), w[s, q, None].astype(np.float64) * rgb[s].astype(np.float64))


@numba.njit(cache=True, parallel=True)
def dense_merged_ops(dense, cam, w, xy):
    """Merged operations straight from per-surfel light weights (no raw ops to sort and merge).

    dense (n, L, 3) f4 per-surfel RGB weights over the shared acquisition lights; cam (n, kc) i4
    selected cameras (-1 padding), w (n, kc) f4 their weights, xy (n, kc, 2) f4 positions. One
    op per (surfel, slot) with cam >= 0 and w > 0, surfel-major then slot order, whose entries
    are the surfel's lights with a nonzero weight, increasing, ``ent_w = dense[s, j] * w[s,
    slot]``. Returns op_surfel (G,) i4, op_cam (G,) i4, op_x, op_y (G,) f4, ent_start (G + 1,)
    i8, ent_light (E,) i4, ent_w (E, 3) f4.
    """
    n, L, _ = dense.shape
    kc = cam.shape[1]
    nnz = np.zeros(n, np.int64)
    nop = np.zeros(n, np.int64)
    for s in prange(n):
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
    op0 = np.zeros(n + 1, np.int64)
    e0 = np.zeros(n + 1, np.int64)
    for s in range(n):
        op0[s + 1] = op0[s] + nop[s]
        e0[s + 1] = e0[s] + nop[s] * nnz[s]
    G = op0[n]
    E = e0[n]
    op_surfel = np.empty(G, np.int32)
    op_cam = np.empty(G, np.int32)
    op_x = np.empty(G, np.float32)
    op_y = np.empty(G, np.float32)
    ent_start = np.empty(G + 1, np.int64)
    ent_light = np.empty(E, np.int32)
    ent_w = np.empty((E, 3), np.float32)
    ent_start[G] = E
    for s in prange(n):
        g = op0[s]
        e = e0[s]
        for q in range(kc):
            if nnz[s] == 0 or cam[s, q] < 0 or not w[s, q] > 0:
                continue
            wq = w[s, q]
            op_surfel[g] = s
            op_cam[g] = cam[s, q]
            op_x[g] = xy[s, q, 0]
            op_y[g] = xy[s, q, 1]
            ent_start[g] = e
            for j in range(L):
                if dense[s, j, 0] != 0 or dense[s, j, 1] != 0 or dense[s, j, 2] != 0:
                    ent_light[e] = j
                    ent_w[e, 0] = dense[s, j, 0] * wq
                    ent_w[e, 1] = dense[s, j, 1] * wq
                    ent_w[e, 2] = dense[s, j, 2] * wq
                    e += 1
            g += 1
    return op_surfel, op_cam, op_x, op_y, ent_start, ent_light, ent_w


def dense_merged_ops_ref(dense, cam, w, xy):
    """NumPy twin of :func:`dense_merged_ops`."""
    n, L, _ = dense.shape
    lit = np.any(dense != 0, axis=2)                     # (n, L)
    ok = (cam >= 0) & (w > 0) & lit.any(axis=1)[:, None]  # (n, kc)
    s, q = np.nonzero(ok)                                 # surfel-major, then slot
    per = lit.sum(axis=1)[s]
    ent_start = np.concatenate([[0], np.cumsum(per)]).astype(np.int64)
    js = [np.flatnonzero(lit[i]) for i in range(n)]
    ent_light = np.concatenate([js[i] for i in s]).astype(np.int32) if len(s) else np.zeros(0, np.int32)
    rep = np.repeat(np.arange(len(s)), per)
    ent_w = (dense[s[rep], ent_light] * w[s[rep], q[rep]][:, None]).astype(np.float32)
    return (s.astype(np.int32), cam[s, q].astype(np.int32), xy[s, q, 0].astype(np.float32),
            xy[s, q, 1].astype(np.float32), ent_start, ent_light, ent_w.reshape(-1, 3))


# --------------------------------------------------------------------------------------------
# the chunk cache: LRU over fixed-size slots, and batches of the access sequence
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def lru_access(access, chunk_slot, slot_chunk, prev, nxt, ends):
    """Run a sequence of chunk accesses through an LRU cache of slots, updating its state.

    access (A,) chunk ids; state: chunk_slot (n_chunks,) i4 (-1: not resident), slot_chunk (S,)
    i4 (-1: empty), prev / nxt (S,) i4 a doubly linked list of slots from ends[0] (most recently
    used) to ends[1] (least recently used). A miss loads into the least recently used slot.
    Returns slot (A,) i4 and miss (A,) bool.
    """
    A = access.shape[0]
    slot = np.empty(A, np.int32)
    miss = np.zeros(A, np.bool_)
    for a in range(A):
        ch = access[a]
        s = chunk_slot[ch]
        if s < 0:
            s = ends[1]
            old = slot_chunk[s]
            if old >= 0:
                chunk_slot[old] = -1
            slot_chunk[s] = ch
            chunk_slot[ch] = s
            miss[a] = True
        if ends[0] != s:  # move s to the front
            p = prev[s]
            n = nxt[s]
            nxt[p] = n  # p >= 0: s is not the head
            if n >= 0:
                prev[n] = p
            else:
                ends[1] = p
            prev[s] = -1
            nxt[s] = ends[0]
            prev[ends[0]] = s
            ends[0] = s
        slot[a] = s
    return slot, miss


def lru_access_ref(access, chunk_slot, slot_chunk, prev, nxt, ends):
    """Plain-Python twin of :func:`lru_access` (a list of slots, most recent first)."""
    order = []
    s = ends[0]
    while s >= 0:
        order.append(int(s))
        s = nxt[s]
    A = len(access)
    slot = np.empty(A, np.int32)
    miss = np.zeros(A, bool)
    for a, ch in enumerate(np.asarray(access)):
        s = int(chunk_slot[ch])
        if s < 0:
            s = order[-1]
            if slot_chunk[s] >= 0:
                chunk_slot[slot_chunk[s]] = -1
            slot_chunk[s] = ch
            chunk_slot[ch] = s
            miss[a] = True
        order.remove(s)
        order.insert(0, s)
        slot[a] = s
    for k, s in enumerate(order):
        prev[s] = order[k - 1] if k else -1
        nxt[s] = order[k + 1] if k + 1 < len(order) else -1
    ends[0], ends[1] = order[0], order[-1]
    return slot, miss


@numba.njit(cache=True)
def plan_batches(slot, access, miss, n_slots, max_reads):
    """Cut the access sequence into batches that can load all their chunks first and then run in
    parallel: within a batch every slot holds one chunk (no slot is refilled while another access
    of the batch needs its old content), and a batch loads at most max_reads chunks.
    Returns starts (B + 1,) i8 into the access sequence."""
    A = slot.shape[0]
    stamp = np.full(n_slots, -1, np.int64)
    owner = np.full(n_slots, -1, np.int64)
    starts = np.empty(A + 1, np.int64)
    nb = 0
    starts[0] = 0
    reads = 0
    for a in range(A):
        s = slot[a]
        if a > 0 and ((stamp[s] == nb and owner[s] != access[a]) or (miss[a] and reads >= max_reads)):
            nb += 1
            starts[nb] = a
            reads = 0
        stamp[s] = nb
        owner[s] = access[a]
        if miss[a]:
            reads += 1
    if A > 0:
        nb += 1
    starts[nb] = A
    return starts[: nb + 1].copy()


def plan_batches_ref(slot, access, miss, n_slots, max_reads):
    """Plain-Python twin of :func:`plan_batches`."""
    starts = [0]
    held: dict[int, int] = {}
    reads = 0
    for a, (s, ch, m) in enumerate(zip(slot, access, miss)):
        if a > 0 and ((s in held and held[s] != ch) or (m and reads >= max_reads)):
            starts.append(a)
            held = {}
            reads = 0
        held[int(s)] = int(ch)
        reads += bool(m)
    if len(slot):
        starts.append(len(slot))
    return np.asarray(starts, np.int64)


# --------------------------------------------------------------------------------------------
# decoding chunks into cache slots
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _decode_chunk(b, coef, basis, scale, color, rank, wide, mask, slots, Qp, Bp, Fp, Mp, Rp, q):
    """Decode chunk b into slot slots[b]; q (Ke,) f4 is scratch."""
    T = coef.shape[1]
    nc = basis.shape[1]
    L = basis.shape[4]
    Ke = Qp.shape[4]
    t = T // nc
    s = slots[b]
    cb = coef[b]
    for cy in range(nc):
        for cx in range(nc):
            R = max(rank[b, cy, cx, 0], rank[b, cy, cx, 1], rank[b, cy, cx, 2])
            for cc in range(3):
                Rp[s, cy, cx, cc] = rank[b, cy, cx, cc]
            for l in range(L):
                for k in range(Ke):
                    Bp[s, cy, cx, l, k] = basis[b, cy, cx, k, l] if k < R else 0
            for cc in range(3):
                r = rank[b, cy, cx, cc]
                for c in range(3):
                    for k in range(Ke):
                        Fp[s, cy, cx, cc, c, k] = color[b, cy, cx, cc, c] * scale[b, cy, cx, cc, k] if k < r else 0.0
            for i in range(cy * t, cy * t + t):
                for j in range(cx * t, cx * t + t):
                    Mp[s, i, j] = mask[b, i, j]
                    for cc in range(3):
                        r = rank[b, cy, cx, cc]
                        if r > 0:
                            _row_coefs(cb, i, j, cc, r, wide[b, cy, cx, cc], q)
                        for k in range(Ke):
                            Qp[s, i, j, cc, k] = np.int8(q[k]) if k < r else 0


@numba.njit(cache=True, parallel=True)
def decode_chunks(coef, basis, scale, color, rank, wide, mask, slots, Qp, Bp, Fp, Mp, Rp):
    """Decode n chunks into their cache slots (layout in the module docstring), in parallel.

    coef (n, T, T, 3, Kc) i1, basis (n, nc, nc, Kc, L) i1, scale (n, nc, nc, 3, Kc) f4, color
    (n, nc, nc, 3, 3) f4, rank / wide (n, nc, nc, 3) u1, mask (n, T, T) f4, with Kc = Ke slots
    (the store's slots beyond its largest rank are empty, so readers trim them); slots (n,) i4.
    """
    Ke = Qp.shape[4]
    for b in prange(coef.shape[0]):
        q = np.zeros(Ke, np.float32)
        _decode_chunk(b, coef, basis, scale, color, rank, wide, mask, slots, Qp, Bp, Fp, Mp, Rp, q)


@numba.njit(cache=True)
def decode_chunks_serial(coef, basis, scale, color, rank, wide, mask, slots, Qp, Bp, Fp, Mp, Rp):
    """:func:`decode_chunks` on one thread (the same per-chunk code), for a batch too small to
    pay a parallel launch."""
    q = np.zeros(Qp.shape[4], np.float32)
    for b in range(coef.shape[0]):
        _decode_chunk(b, coef, basis, scale, color, rank, wide, mask, slots, Qp, Bp, Fp, Mp, Rp, q)


def decode_chunks_ref(coef, basis, scale, color, rank, wide, mask, slots, Qp, Bp, Fp, Mp, Rp):
    """NumPy twin of :func:`decode_chunks` (through ``srf.codec``'s slot unpacking)."""
    t = coef.shape[1] // basis.shape[1]
    Kc = coef.shape[4]

    def per_pixel(a):  # (n, nc, nc, ...) -> (n, T, T, ...)
        return np.repeat(np.repeat(a, t, axis=1), t, axis=2)

    q = unpack_slots(coef, per_pixel(rank), per_pixel(wide))  # (n, T, T, 3, Kc), 0 beyond rank
    live = np.arange(Kc) < rank[..., None]  # (n, nc, nc, 3, Kc)
    F = np.where(live[..., None, :], color[..., :, :, None] * scale[..., :, None, :], 0.0)  # (.., 3, 3, Kc)
    R = rank.max(axis=3)
    B = np.where(np.arange(Kc)[:, None] < R[..., None, None], basis, 0)
    for a in (Qp, Bp, Fp):
        a[slots] = 0
    Qp[slots, :, :, :, :Kc] = q.astype(np.int8)
    Bp[slots, :, :, :, :Kc] = np.swapaxes(B, 3, 4).astype(np.int8)
    Fp[slots, :, :, :, :, :Kc] = F.astype(np.float32)
    Mp[slots] = mask
    Rp[slots] = rank.astype(np.int32)


# --------------------------------------------------------------------------------------------
# executing fragments against resident chunks
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, fastmath=True)
def _exec_range(a0, a1, pos_frag, pos_slot, frag_op, frag_chunk, frag_mask, op_x, op_y, op_ent,
                ent_start, ent_light, ent_w, Qp, Bp, Fp, Mp, Rp, nty, ntx, num, den, P, G):
    """Execute the fragments at sorted positions a0 <= p < a1; P (3, Ke) and G (3, 3, Ke) f4
    are scratch."""
    T = Qp.shape[1]
    nc = Bp.shape[1]
    t = T // nc
    # the key of the light sum in G: consecutive fragments of pixels that share a surfel's
    # entries in one codec tile (per-pixel look-ups) reuse it
    k_me = -1
    k_s = -1
    k_ty = -1
    k_tx = -1
    for p in range(a0, a1):
        f = pos_frag[p]
        s = pos_slot[p]
        m = frag_op[f]
        msk = frag_mask[f]
        ch = frag_chunk[f]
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
            d += _corner_weight(q, fy, fx) * Mp[s, i0 + (q >> 1) - oy, j0 + (q & 1) - ox]
            if (done >> q) & 1:
                continue
            li = i0 + (q >> 1) - oy
            lj = j0 + (q & 1) - ox
            ty = li // t
            tx = lj // t
            r0 = Rp[s, ty, tx, 0]
            r1 = Rp[s, ty, tx, 1]
            r2 = Rp[s, ty, tx, 2]
            R = max(r0, r1, r2)
            if R == 0:
                continue
            me = op_ent[m]
            if me != k_me or s != k_s or ty != k_ty or tx != k_tx:
                k_me = me
                k_s = s
                k_ty = ty
                k_tx = tx
                # the light sum of this codec tile, P[c, k] = sum_e B[l_e, k] w[e, c] ...
                for k in range(R):
                    P[0, k] = np.float32(0.0)
                    P[1, k] = np.float32(0.0)
                    P[2, k] = np.float32(0.0)
                for e in range(ent_start[me], ent_start[me + 1]):
                    lt = ent_light[e]
                    w0 = ent_w[e, 0]
                    w1 = ent_w[e, 1]
                    w2 = ent_w[e, 2]
                    for k in range(R):
                        bl = np.float32(Bp[s, ty, tx, lt, k])
                        P[0, k] += bl * w0
                        P[1, k] += bl * w1
                        P[2, k] += bl * w2
                # ... and its colour rows, G[c', c, k] = F[c', c, k] P[c, k] (k < rank[c']:
                # the later rows keep few slots)
                for cc in range(3):
                    r = r0 if cc == 0 else (r1 if cc == 1 else r2)
                    for c in range(3):
                        for k in range(r):
                            G[cc, c, k] = Fp[s, ty, tx, cc, c, k] * P[c, k]
            # this corner and every later one of the fragment in the same codec tile use G
            for q2 in range(q, 4):
                if not (msk >> q2) & 1 or (done >> q2) & 1:
                    continue
                li2 = i0 + (q2 >> 1) - oy
                lj2 = j0 + (q2 & 1) - ox
                if li2 // t != ty or lj2 // t != tx:
                    continue
                done |= 1 << q2
                b = _corner_weight(q2, fy, fx)
                z0 = np.float32(0.0)
                z1 = np.float32(0.0)
                z2 = np.float32(0.0)
                for cc in range(3):
                    r = r0 if cc == 0 else (r1 if cc == 1 else r2)
                    for k in range(r):
                        z0 += np.float32(Qp[s, li2, lj2, cc, k]) * G[cc, 0, k]
                    for k in range(r):
                        z1 += np.float32(Qp[s, li2, lj2, cc, k]) * G[cc, 1, k]
                    for k in range(r):
                        z2 += np.float32(Qp[s, li2, lj2, cc, k]) * G[cc, 2, k]
                n0 += b * z0
                n1 += b * z1
                n2 += b * z2
        num[f, 0] = n0
        num[f, 1] = n1
        num[f, 2] = n2
        den[f] = d


@numba.njit(cache=True, parallel=True)
def exec_fragments(p0, p1, n_blocks, pos_frag, pos_slot, frag_op, frag_chunk, frag_mask, op_x, op_y,
                   op_ent, ent_start, ent_light, ent_w, Qp, Bp, Fp, Mp, Rp, nty, ntx, num, den):
    """Execute the fragments at sorted positions p0 <= p < p1 (their chunks resident), in
    n_blocks parallel blocks.

    pos_frag (F,) fragment at each position, pos_slot (F,) the slot of its chunk; frag_op,
    frag_chunk (F,), frag_mask (F,) u1; op_x, op_y (G,) f4; op_ent (G,) i8 the entry group of
    each op (ops may share one); entries and slots as in the module docstring.
    Writes num[f] (F, 3) f8 and den[f] (F,) f8 of every executed fragment f. Corners of one
    fragment in one codec tile share the light sum.
    """
    Ke = Qp.shape[4]
    total = p1 - p0
    for blk in prange(n_blocks):
        P = np.empty((3, Ke), np.float32)
        G = np.empty((3, 3, Ke), np.float32)
        _exec_range(p0 + total * blk // n_blocks, p0 + total * (blk + 1) // n_blocks, pos_frag, pos_slot,
                    frag_op, frag_chunk, frag_mask, op_x, op_y, op_ent, ent_start, ent_light, ent_w,
                    Qp, Bp, Fp, Mp, Rp, nty, ntx, num, den, P, G)


@numba.njit(cache=True)
def exec_fragments_serial(p0, p1, n_blocks, pos_frag, pos_slot, frag_op, frag_chunk, frag_mask, op_x, op_y,
                          op_ent, ent_start, ent_light, ent_w, Qp, Bp, Fp, Mp, Rp, nty, ntx, num, den):
    """:func:`exec_fragments` on one thread (the same per-fragment code; n_blocks is ignored)."""
    Ke = Qp.shape[4]
    P = np.empty((3, Ke), np.float32)
    G = np.empty((3, 3, Ke), np.float32)
    _exec_range(p0, p1, pos_frag, pos_slot, frag_op, frag_chunk, frag_mask, op_x, op_y,
                op_ent, ent_start, ent_light, ent_w, Qp, Bp, Fp, Mp, Rp, nty, ntx, num, den, P, G)


def exec_fragments_ref(p0, p1, n_blocks, pos_frag, pos_slot, frag_op, frag_chunk, frag_mask, op_x, op_y,
                       op_ent, ent_start, ent_light, ent_w, Qp, Bp, Fp, Mp, Rp, nty, ntx, num, den):
    """NumPy twin of :func:`exec_fragments` (n_blocks is ignored)."""
    T = Qp.shape[1]
    t = T // Bp.shape[1]
    f = np.asarray(pos_frag[p0:p1], np.int64)
    s = np.asarray(pos_slot[p0:p1], np.int64)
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
    np.add.at(dd, a, b * Mp[sa, li, lj])
    # (fragment, corner, light entry) triples
    ma = np.asarray(op_ent, np.int64)[m[a]]
    ne = ent_start[ma + 1] - ent_start[ma]
    pair = np.repeat(np.arange(len(a)), ne)
    e = np.arange(len(pair)) - np.repeat(np.cumsum(ne) - ne, ne) + np.repeat(ent_start[ma], ne)
    sp, ip, jp = sa[pair], li[pair], lj[pair]
    # the float decode Z[c, k] = sum_c' q[c', k] F[c', c, k] at each triple's corner
    Z = np.einsum("ndk,ndck->nck", Qp[sp, ip, jp].astype(np.float64), Fp[sp, ip // t, jp // t].astype(np.float64))
    B = Bp[sp, ip // t, jp // t, ent_light[e]].astype(np.float64)  # (n3, Ke)
    v = np.einsum("nck,nk->nc", Z, B) * ent_w[e].astype(np.float64) * b[pair][:, None]
    nn = np.zeros((len(f), 3))
    np.add.at(nn, a[pair], v)
    num[f] = nn
    den[f] = dd


# --------------------------------------------------------------------------------------------
# accumulation into surfels
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def reduce_ops(frag_start, num, den, op_surfel, n_surfels, min_den):
    """Per op: value = sum num / sum den over its fragments frag_start[m] <= f < frag_start[m+1],
    added to radiance[op_surfel[m]] when sum den > min_den (sequential: race-free, float64).
    Returns radiance (n_surfels, 3) f8, the number of ops that contributed nothing and which
    did (G,) bool."""
    G = op_surfel.shape[0]
    out = np.zeros((n_surfels, 3), np.float64)
    ok = np.zeros(G, np.bool_)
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
        if d > min_den:
            sf = op_surfel[m]
            out[sf, 0] += n0 / d
            out[sf, 1] += n1 / d
            out[sf, 2] += n2 / d
            ok[m] = True
        else:
            empty += 1
    return out, empty, ok


def reduce_ops_ref(frag_start, num, den, op_surfel, n_surfels, min_den):
    """NumPy twin of :func:`reduce_ops`."""
    G = len(op_surfel)
    op_of = np.repeat(np.arange(G), np.diff(frag_start))
    d = np.bincount(op_of, weights=den, minlength=G)
    n = np.stack([np.bincount(op_of, weights=num[:, c], minlength=G) for c in range(3)], axis=1)
    ok = d > min_den
    out = np.zeros((n_surfels, 3))
    np.add.at(out, op_surfel[ok], n[ok] / d[ok][:, None])
    return out, int(G - ok.sum()), ok
