"""Compression of reflectance images: tile-based adaptive-rank SVD (DESIGN section 7).

One view's reflectance images ``R_j(x)``, j < L, are cut into pixel tiles of side T. In each tile:

1. **Color rotation.** The tile's RGB values are rotated onto their principal color axes
   (eigenvectors of the tile's 3 x 3 color moment matrix, over pixels and lights). Metals and
   most dyed materials keep one dominant color per tile, so the 2nd and 3rd color components
   carry little energy and get few (often no) components.
2. **Light basis.** The rows (pixel, color component) against the columns (lights) form
   ``M_b (3 n_b, L)``; its SVD gives one basis over lights shared by the three color components
   and a coefficient per (pixel, color component, component).
3. **Rate allocation.** Per view, a Lagrangian rate-distortion search picks for every tile the
   number of basis rows and, per color component, how many of them it uses, minimizing the
   stored bytes subject to the view's squared-error budget (``target_psnr_db``). The error of a
   choice is the energy left out plus the quantization error of what is kept, both computed
   exactly from the quantized values.
4. **Quantization.** Basis rows and coefficients are int8 with a scale per (tile, color
   component, component); the encoder decodes its own output and tightens the budget if the
   measured PSNR falls short of the target, so ``psnr_db`` is what a decoder gets.

All views are encoded independently (large captures compress view by view, as acquired).

Layout of one view's code (K = ``k_max`` slots, zeros beyond a rank, nty = ceil(H / T),
ntx = ceil(W / T)); a store chunk of side ``m T`` holds whole codec tiles::

    coef  (H, W, 3, K)      int8     coefficient of pixel (i, j), color component c', slot k
    basis (nty, ntx, K, L)  int8     the tile's basis over lights (unit rows, quantized)
    scale (nty, ntx, 3, K)  float32  scale of (c', k): coefficient scale x basis-row scale
    color (nty, ntx, 3, 3)  float16  color[c', c]: RGB channel c of color component c'
    rank  (nty, ntx, 3)     uint8    slots used by each color component; basis rows used = max

Decoding pixel (i, j) of tile (ti, tj), RGB channel c, under light weights ``w (L,)`` (or RGB
weights ``w (L, 3)``, column c for channel c)::

    p[k]       = basis[ti, tj, k, :] @ w                                    per tile, O(K L)
    R(i, j, c) = sum_c' color[ti, tj, c', c] * sum_{k < rank[ti, tj, c']}
                     scale[ti, tj, c', k] * coef[i, j, c', k] * p[k]         per pixel, O(K)

which is linear in w: a light sum happens in code space, before one decode. Background pixels
(mask == 0) have zero coefficients and decode to 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from srf._kernels import codec as _k
from srf.errors import InputError

__all__ = [
    "ViewCode",
    "encode_view",
    "decode_view",
    "decode_tile",
    "tile_operator",
    "relight_view",
    "decode_pixels",
    "psnr_db",
    "PSNR_PEAK_PERCENTILE",
]

#: PSNR peak: this percentile of the raw values over a view's object pixels (all lights, channels).
PSNR_PEAK_PERCENTILE = 99.5

_QMAX = 127.0  # int8, symmetric
# Bytes of the per-tile side information counted in code_bytes.
_SCALE_BYTES = 4  # one float32 per kept (color component, slot)
_COLOR_BYTES = 9 * 2  # the 3 x 3 float16 color matrix of a tile that keeps anything
_RANK_BYTES = 3  # three uint8 ranks per tile


@dataclass
class ViewCode:
    """One view's code (layout in the module docstring) and its statistics.

    coef (H, W, 3, K) int8, basis (nty, ntx, K, L) int8, rank (nty, ntx, 3) uint8, tile T,
    scale (nty, ntx, 3, K) float32, color (nty, ntx, 3, 3) float16.
    psnr_db: PSNR of the decoded view against the encoder's input (as :func:`psnr_db`);
    raw_bytes: float16 size of the object pixels' raw data (n_obj * L * 3 * 2);
    code_bytes: the meaningful payload: kept coefficients on object pixels, kept basis rows,
    their scales, the color matrices of non-empty tiles and the ranks. Codes read back from a
    store may carry nan / 0 statistics.
    """

    coef: np.ndarray
    basis: np.ndarray
    rank: np.ndarray
    tile: int
    scale: np.ndarray
    color: np.ndarray
    psnr_db: float = math.nan
    raw_bytes: int = 0
    code_bytes: int = 0

    @property
    def shape(self) -> tuple[int, int]:
        """Image size (H, W)."""
        return int(self.coef.shape[0]), int(self.coef.shape[1])

    @property
    def n_lights(self) -> int:
        return int(self.basis.shape[3])

    @property
    def k_max(self) -> int:
        return int(self.coef.shape[3])

    @property
    def ratio(self) -> float:
        """Compression ratio raw_bytes / code_bytes (nan when unknown)."""
        return self.raw_bytes / self.code_bytes if self.code_bytes else math.nan

    def check(self) -> None:
        """Raise :class:`InputError` if the arrays do not form a valid code."""
        c, T = self.coef, self.tile
        if c.ndim != 4 or c.shape[2] != 3 or c.dtype != np.int8:
            raise InputError(f"codec: coef must be (H, W, 3, K) int8, got {c.shape} {c.dtype}")
        H, W, _, K = c.shape
        if not isinstance(T, (int, np.integer)) or T < 1:
            raise InputError(f"codec: tile must be a positive integer, got {T!r}")
        nty, ntx = -(-H // T), -(-W // T)
        b = self.basis
        if b.ndim != 4 or b.shape[:3] != (nty, ntx, K) or b.dtype != np.int8:
            raise InputError(f"codec: basis must be ({nty}, {ntx}, {K}, L) int8, got {b.shape} {b.dtype}")
        for name, arr, shape, dts in (
            ("scale", self.scale, (nty, ntx, 3, K), (np.float32,)),
            ("color", self.color, (nty, ntx, 3, 3), (np.float16, np.float32)),
            ("rank", self.rank, (nty, ntx, 3), (np.uint8,)),
        ):
            if arr.shape != shape or arr.dtype not in dts:
                raise InputError(f"codec: {name} must be {shape} {dts[0].__name__}, got {arr.shape} {arr.dtype}")
        if self.rank.size and int(self.rank.max()) > K:
            raise InputError(f"codec: rank {int(self.rank.max())} exceeds the {K} component slots")


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _to_tiles(x: np.ndarray, T: int) -> np.ndarray:
    """(H, W, *rest) -> (nty * ntx, T * T, *rest), zero-padded to whole tiles, row-major tiles."""
    H, W = x.shape[:2]
    nty, ntx = -(-H // T), -(-W // T)
    if (nty * T, ntx * T) != (H, W):
        x = np.pad(x, [(0, nty * T - H), (0, ntx * T - W)] + [(0, 0)] * (x.ndim - 2))
    rest = x.shape[2:]
    return x.reshape((nty, T, ntx, T) + rest).swapaxes(1, 2).reshape((nty * ntx, T * T) + rest)


def _from_tiles(t: np.ndarray, H: int, W: int, T: int) -> np.ndarray:
    """Inverse of :func:`_to_tiles`: (nty * ntx, T * T, *rest) -> (H, W, *rest)."""
    nty, ntx = -(-H // T), -(-W // T)
    rest = t.shape[2:]
    x = t.reshape((nty, ntx, T, T) + rest).swapaxes(1, 2).reshape((nty * T, ntx * T) + rest)
    return x[:H, :W]


def _peak(values: np.ndarray) -> float:
    return float(np.percentile(values, PSNR_PEAK_PERCENTILE)) if values.size else 0.0


def _psnr_from(mse: float, peak: float) -> float:
    if mse <= 0:
        return math.inf
    if peak <= 0:
        return -math.inf
    return 10.0 * math.log10(peak * peak / mse)


def _weights_lc(weights, L: int, what: str) -> np.ndarray:
    """(L,) or (L, 3) -> contiguous (L, C) float32, C in {1, 3}."""
    w = np.asarray(weights, np.float32)
    if w.ndim == 1:
        w = w[:, None]
    if w.ndim != 2 or w.shape[0] != L or w.shape[1] not in (1, 3):
        raise InputError(f"{what}: weights must have shape ({L},) or ({L}, 3), got {np.shape(weights)}")
    if not np.all(np.isfinite(w)):
        raise InputError(f"{what}: weights contain non-finite values")
    return np.ascontiguousarray(w)


# --------------------------------------------------------------------------------------------
# encoder
# --------------------------------------------------------------------------------------------


def _check_inputs(images, mask, tile, k_max, target_psnr_db):
    images = np.asarray(images)
    mask = np.asarray(mask)
    if images.ndim != 4 or images.shape[3] != 3:
        raise InputError(f"encode_view: images must have shape (L, H, W, 3), got {images.shape}")
    L, H, W, _ = images.shape
    if L < 1 or H < 1 or W < 1:
        raise InputError(f"encode_view: empty images {images.shape}")
    if mask.shape != (H, W):
        raise InputError(f"encode_view: mask must have shape ({H}, {W}), got {mask.shape}")
    if not (np.issubdtype(images.dtype, np.floating) or np.issubdtype(images.dtype, np.integer)):
        raise InputError(f"encode_view: images must be numeric, got {images.dtype}")
    images = images.astype(np.float32, copy=False)
    mask = mask.astype(np.float32, copy=False)
    if not np.all(np.isfinite(images)):
        raise InputError("encode_view: images contain non-finite values")
    if not np.all(np.isfinite(mask)) or mask.min(initial=0) < 0 or mask.max(initial=0) > 1:
        raise InputError("encode_view: mask values must lie in [0, 1]")
    if isinstance(tile, bool) or not isinstance(tile, (int, np.integer)) or tile < 1:
        raise InputError(f"encode_view: tile must be a positive integer, got {tile!r}")
    if isinstance(k_max, bool) or not isinstance(k_max, (int, np.integer)) or not 1 <= k_max <= 255:
        raise InputError(f"encode_view: k_max must be an integer in 1..255, got {k_max!r}")
    if not np.isfinite(target_psnr_db):
        raise InputError(f"encode_view: target_psnr_db must be finite, got {target_psnr_db}")
    return images, mask, int(tile), int(k_max)


def _allocate(err: np.ndarray, coef_cost: np.ndarray, row_cost: float, tile_cost: float,
              budget: float) -> tuple[np.ndarray, np.ndarray]:
    """Rate allocation over the tiles of a view (Lagrangian rate-distortion search).

    err (n, 3, K + 1) f8: squared error of tile b's color component c' when it keeps its first
    r components; coef_cost (n,) bytes of one kept (c', k) column of a tile (its coefficients and
    scale); row_cost: bytes of one basis row; tile_cost: fixed bytes of a tile that keeps anything.
    For a price lam per byte every tile minimizes error + lam * bytes over its basis rows R and
    its ranks r[c'] <= R (exactly, by enumeration); lam is bisected to the largest price whose
    total error is within ``budget`` (all useful components if even that is not enough).
    Returns R (n,) int and r (n, 3) int.
    """
    n, _, K1 = err.shape
    r = np.arange(K1)
    col = coef_cost[:, None, None] * r  # (n, 1, K1) bytes of r columns
    rows = row_cost * r + tile_cost * (r > 0)

    def solve(lam: float):
        Jc = err + lam * col  # (n, 3, K1)
        Jbest = np.minimum.accumulate(Jc, axis=2)  # best rank <= R per color component
        R = np.argmin(Jbest.sum(axis=1) + lam * rows, axis=1)  # (n,)
        Jc = np.where(r[None, None, :] <= R[:, None, None], Jc, np.inf)
        rc = np.argmin(Jc, axis=2)
        rc = np.where(R[:, None] > 0, rc, 0)
        e = float(np.take_along_axis(err, rc[:, :, None], axis=2).sum())
        return e, rc.max(axis=1), rc

    if n == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3), np.int64)
    e0, R0, r0 = solve(0.0)
    if e0 > budget:
        return R0, r0
    lo, hi = math.log(1e-18 * max(float(err[:, :, 0].sum()), 1e-300)), math.log(max(float(err[:, :, 0].sum()), 1e-300))
    best = (R0, r0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        e, R, rc = solve(math.exp(mid))
        if e <= budget:
            lo, best = mid, (R, rc)
        else:
            hi = mid
    return best


def encode_view(
    images: np.ndarray,
    mask: np.ndarray,
    tile: int = 8,
    k_max: int = 24,
    target_psnr_db: float = 41.0,
) -> ViewCode:
    """Compress one view's reflectance images.

    images (L, H, W, 3) float32 linear HDR, premultiplied by coverage; mask (H, W) float32 in
    [0, 1], object pixels are mask > 0 (the others are encoded as 0). tile: side T of the codec
    tiles (a store chunk should hold whole tiles); k_max: component slots per tile (at most L
    are used); target_psnr_db: the error budget, with :func:`psnr_db`'s definition, quantization
    included. Returns a :class:`ViewCode`; its ``psnr_db`` is measured on the actual decode and
    meets the target unless the target is out of reach of int8 codes with k_max components.
    """
    images, mask, T, k_max = _check_inputs(images, mask, tile, k_max, target_psnr_db)
    L, H, W, _ = images.shape
    nty, ntx = -(-H // T), -(-W // T)
    nt = nty * ntx
    P = T * T
    Kc = min(k_max, L)
    obj = mask > 0
    n_obj = int(obj.sum())
    peak = _peak(images[:, obj, :])
    budget = n_obj * L * 3 * peak * peak * 10.0 ** (-target_psnr_db / 10.0)

    # (pixel, channel, light) per tile; only tiles with object pixels are coded
    X = np.where(obj[:, :, None, None], images.transpose(1, 2, 3, 0), np.float32(0.0))
    n_obj_t = _to_tiles(obj, T).sum(axis=1)
    live = np.flatnonzero(n_obj_t > 0)
    Xs = np.ascontiguousarray(_to_tiles(X, T)[live])  # (n, P, 3, L) f32
    del X
    n = len(live)

    # 1. color rotation: rows of D are the tile's principal colors (float16, as stored)
    cm = np.einsum("bpcl,bpdl->bcd", Xs, Xs, dtype=np.float64)
    _, A = np.linalg.eigh(cm)
    D = np.ascontiguousarray(A[:, :, ::-1].transpose(0, 2, 1)).astype(np.float16)
    Dinv = np.linalg.inv(D.astype(np.float64)).astype(np.float32)
    Y = np.einsum("bpcl,bcd->bdpl", Xs, Dinv)  # (n, 3, P, L): x = y D exactly (D as stored)
    Yr = Y.reshape(n, 3 * P, L)
    total = np.einsum("bdpl,bdpl->bd", Y, Y, dtype=np.float64)  # (n, 3)

    # 2. light basis: principal directions of the tile's (pixel, color component) rows
    G = np.matmul(Yr.transpose(0, 2, 1), Yr).astype(np.float64)
    _, V = np.linalg.eigh(G)
    V = np.ascontiguousarray(V[:, :, ::-1][:, :, :Kc]).astype(np.float32)  # (n, L, Kc)
    Vq, sb, _ = _k.quantize(V, _QMAX)  # int8 basis rows with a scale per row
    Vh = (Vq * sb[:, None, :]).astype(np.float32)
    vn2 = np.einsum("blk,blk->bk", Vh, Vh, dtype=np.float64)  # |v_k|^2, 1 up to quantization
    Cf = np.matmul(Yr, Vh).reshape(n * 3, P, Kc)  # coefficients, rows (c', pixel)
    energy = np.einsum("bpk,bpk->bk", Cf, Cf, dtype=np.float64)
    q, sc, qerr = _k.quantize(Cf, _QMAX)
    del Cf, G, Yr

    # 3. error of keeping r components per color component: a row y loses
    #    |y - c v|^2 - |y|^2 = -c^2 (2 - |v|^2) with c = y . v, plus the quantization error of c
    #    (cross terms between components vanish to first order in the basis quantization)
    gain = energy.reshape(n, 3, Kc) * (2.0 - vn2[:, None, :]) - qerr.reshape(n, 3, Kc)
    err = np.concatenate([total[:, :, None], total[:, :, None] - np.cumsum(gain, axis=2)], axis=2)
    err = np.maximum(err, 0.0)
    coef_cost = n_obj_t[live].astype(np.float64) + _SCALE_BYTES
    q = q.reshape(n, 3, P, Kc)
    sc = sc.reshape(n, 3, Kc)
    slots = np.arange(Kc)

    def assemble(bud):
        R, r = _allocate(err, coef_cost, float(L), float(_COLOR_BYTES), bud)
        keep = slots[None, None, :] < r[:, :, None]  # (n, 3, Kc)
        qk = np.where(keep[:, :, None, :], q, 0).astype(np.int8)
        scale = np.where(keep, sc * sb[:, None, :], 0.0).astype(np.float32)
        basis = np.where(slots[None, :, None] < R[:, None, None], Vq.transpose(0, 2, 1), 0).astype(np.int8)
        # measured error of exactly what a decoder computes
        Yh = np.matmul(qk.astype(np.float32) * scale[:, :, None, :], basis[:, None].astype(np.float32))
        Xh = np.einsum("bdpl,bdc->bpcl", Yh, D.astype(np.float32))
        e = float(np.einsum("bpcl,bpcl->", Xs - Xh, Xs - Xh, dtype=np.float64))
        return R, r, qk, scale, basis, e

    R, r, qk, scale, basis, e = assemble(budget)
    for _ in range(4):  # the error model is first order in the basis error: close any gap
        if e <= budget * 1.0005 or budget <= 0:
            break
        trial = assemble(budget * budget / e * 0.995)
        if trial[-1] >= e:
            break
        R, r, qk, scale, basis, e = trial
    mse = e / (n_obj * L * 3) if n_obj else 0.0

    # scatter the coded tiles into the view's arrays
    coef_t = np.zeros((nt, P, 3, k_max), np.int8)
    coef_t[live, :, :, :Kc] = qk.transpose(0, 2, 1, 3)
    basis_a = np.zeros((nt, k_max, L), np.int8)
    basis_a[live, :Kc] = basis
    scale_a = np.zeros((nt, 3, k_max), np.float32)
    scale_a[live, :, :Kc] = scale
    color_a = np.zeros((nt, 3, 3), np.float16)
    color_a[live] = D
    rank_a = np.zeros((nt, 3), np.uint8)
    rank_a[live] = r

    code_bytes = int(
        (r.sum(axis=1) * coef_cost).sum() + (R * L).sum() + _COLOR_BYTES * np.count_nonzero(R) + _RANK_BYTES * nt
    )
    return ViewCode(
        coef=np.ascontiguousarray(_from_tiles(coef_t, H, W, T)),
        basis=basis_a.reshape(nty, ntx, k_max, L),
        rank=rank_a.reshape(nty, ntx, 3),
        tile=T,
        scale=scale_a.reshape(nty, ntx, 3, k_max),
        color=color_a.reshape(nty, ntx, 3, 3),
        psnr_db=_psnr_from(mse, peak),
        raw_bytes=n_obj * L * 3 * 2,
        code_bytes=code_bytes,
    )


# --------------------------------------------------------------------------------------------
# decoders
# --------------------------------------------------------------------------------------------


def tile_operator(basis_tile, scale_tile, color_tile, rank_tile, w) -> np.ndarray:
    """The code-space operator of a light sum on one tile.

    basis_tile (K, L) int8, scale_tile (3, K), color_tile (3, 3), rank_tile (3,), w (L,) or
    (L, 3). Returns P (3, K, 3) float32 with ``R(x, c) = sum_{c', k} coef[x, c', k] P[c', k, c]``
    for every pixel x of the tile: forming P is O(K L), applying it O(K) per pixel.
    """
    basis_tile = np.asarray(basis_tile)
    K, L = basis_tile.shape
    wl = _weights_lc(w, L, "tile_operator")
    if wl.shape[1] == 1:
        wl = np.repeat(wl, 3, axis=1)
    return _k._operator_ref(basis_tile, np.asarray(scale_tile, np.float32), np.asarray(color_tile),
                            np.asarray(rank_tile), wl)


def decode_tile(coef_tile, basis_tile, w, scale_tile, color_tile, rank_tile) -> np.ndarray:
    """Decode one tile under light weights w (L,) or (L, 3).

    coef_tile (h, w, 3, K) int8 and the tile's basis (K, L), scale (3, K), color (3, 3) and
    rank (3,) (slices of a :class:`ViewCode`'s arrays). Returns (h, w, 3) float32.
    """
    P = tile_operator(basis_tile, scale_tile, color_tile, rank_tile, w)
    return np.einsum("ijdk,dkc->ijc", np.asarray(coef_tile, np.float32), P).astype(np.float32)


def decode_view(code: ViewCode, mask: np.ndarray | None = None) -> np.ndarray:
    """All L reflectance images of a view, (L, H, W, 3) float32; zero where mask == 0 (if given)."""
    code.check()
    H, W = code.shape
    T, K, L = code.tile, code.k_max, code.n_lights
    nty, ntx = code.rank.shape[:2]
    rank = code.rank.reshape(-1, 3)
    live = np.flatnonzero(rank.max(axis=1) > 0)
    keep = np.arange(K)[None, None, :] < rank[live][:, :, None]
    scale = np.where(keep, code.scale.reshape(-1, 3, K)[live], 0.0).astype(np.float32)
    basis = code.basis.reshape(-1, K, L)[live].astype(np.float32)
    q = _to_tiles(code.coef, T)[live].astype(np.float32)  # (n, P, 3, K)
    Y = np.matmul(q.transpose(0, 2, 1, 3) * scale[:, :, None, :], basis[:, None])  # (n, 3, P, L)
    Xt = np.zeros((nty * ntx, T * T, 3, L), np.float32)
    Xt[live] = np.einsum("bdpl,bdc->bpcl", Y, code.color.reshape(-1, 3, 3)[live].astype(np.float32))
    out = np.ascontiguousarray(_from_tiles(Xt, H, W, T).transpose(3, 0, 1, 2))
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (H, W):
            raise InputError(f"decode_view: mask must have shape ({H}, {W}), got {mask.shape}")
        out[:, ~(mask > 0)] = 0.0
    return out


def relight_view(code: ViewCode, weights) -> np.ndarray:
    """``sum_j w_j R_j`` formed in code space: weights (L,) or (L, 3) RGB -> (H, W, 3) float32."""
    code.check()
    w = _weights_lc(weights, code.n_lights, "relight_view")
    return _k.relight(code.coef, code.basis, code.scale, code.color, code.rank, code.tile, w)


def decode_pixels(code: ViewCode, rows, cols, weights) -> np.ndarray:
    """Per-query light sums at pixels (rows[n], cols[n]) with weights[n] over the view's lights.

    rows, cols (N,) int; weights (N, L) or (N, L, 3) RGB. Returns (N, 3) float32.
    """
    code.check()
    H, W = code.shape
    L = code.n_lights
    rows = np.asarray(rows)
    cols = np.asarray(cols)
    if rows.ndim != 1 or rows.shape != cols.shape:
        raise InputError(f"decode_pixels: rows and cols must be (N,), got {rows.shape}, {cols.shape}")
    if rows.size and not (np.issubdtype(rows.dtype, np.integer) and np.issubdtype(cols.dtype, np.integer)):
        raise InputError("decode_pixels: rows and cols must be integers")
    rows = rows.astype(np.int64)
    cols = cols.astype(np.int64)
    if rows.size and (rows.min() < 0 or rows.max() >= H or cols.min() < 0 or cols.max() >= W):
        raise InputError(f"decode_pixels: pixel indices outside the {H} x {W} image")
    w = np.asarray(weights, np.float32)
    if w.ndim == 2:
        w = w[:, :, None]
    if w.ndim != 3 or w.shape[:2] != (rows.size, L) or w.shape[2] not in (1, 3):
        raise InputError(
            f"decode_pixels: weights must have shape ({rows.size}, {L}) or ({rows.size}, {L}, 3),"
            f" got {np.shape(weights)}"
        )
    if not np.all(np.isfinite(w)):
        raise InputError("decode_pixels: weights contain non-finite values")
    return _k.decode_pixels(code.coef, code.basis, code.scale, code.color, code.rank, code.tile,
                            rows, cols, np.ascontiguousarray(w))


def psnr_db(raw: np.ndarray, decoded: np.ndarray, mask: np.ndarray) -> float:
    """PSNR over a view's object pixels (mask > 0).

    raw, decoded (L, H, W, 3); peak = the 99.5th percentile of raw over the object pixels (all
    lights and channels); MSE over object pixels x lights x channels. inf for an exact match.
    """
    raw = np.asarray(raw, np.float32)
    decoded = np.asarray(decoded, np.float32)
    if raw.shape != decoded.shape or raw.ndim != 4:
        raise InputError(f"psnr_db: raw {raw.shape} and decoded {decoded.shape} must be equal (L, H, W, 3)")
    obj = np.asarray(mask) > 0
    if obj.shape != raw.shape[1:3]:
        raise InputError(f"psnr_db: mask must have shape {raw.shape[1:3]}, got {obj.shape}")
    a = raw[:, obj, :]
    if a.size == 0:
        return math.inf
    d = a.astype(np.float64) - decoded[:, obj, :]
    return _psnr_from(float(np.mean(d * d)), _peak(a))
