"""Compression of reflectance images: tile-based adaptive-rank SVD (design §7).

One view's reflectance images ``R_j(x)``, j < L, are cut into pixel tiles of side T (default 8;
a store chunk, 16 or 32 pixels in the presets, holds whole codec tiles). In each tile:

1. **Color rotation.** The tile's RGB values are rotated onto their principal color axes
   (eigenvectors of the tile's 3 x 3 color moment matrix over pixels and lights). Metals and
   most dyed materials keep one dominant color per tile, so the 2nd and 3rd color components
   carry little energy and keep few (often no) basis rows.
2. **Light basis.** The rows (pixel, color component) against the columns (lights) form
   ``M_b (3 n_b, L)``; its SVD gives one basis over lights shared by the three color components
   and a coefficient per (pixel, color component, basis row).
3. **Rate allocation.** Per view, a Lagrangian rate-distortion search picks for every tile its
   number of basis rows R and, per color component c', how many rows r it uses and how many w
   of those get 8-bit coefficients (the rest get 4-bit ones), minimizing the stored bytes
   within the view's squared-error budget (``target_psnr_db``). The error of a choice is the
   energy left out plus the quantization error of what is kept, computed from the quantized
   values; the encoder then decodes its own output and tightens the budget if the measured PSNR
   falls short, so ``ViewCode.psnr_db`` is what a decoder gets.
4. **Quantization.** Basis entries are int8 (scale per row), coefficients int8 or signed 4-bit
   pairs (scale per tile, color component and row); all scales of a row are folded into one
   float32. Lights that reach no pixel of a tile give exact zeros in its basis rows; the
   payload count stores only lit entries (plus a bit mask), the arrays keep the zeros.

Views are encoded independently (large captures compress view by view, as acquired).

Layout of one view's code (K = ``k_max`` slots / basis rows, zeros beyond the ranks,
nty = ceil(H / T), ntx = ceil(W / T)); the kernels in ``srf._kernels.codec`` document it too::

    coef  (H, W, 3, K)      int8     coefficient slots of pixel (i, j), color component c'
    basis (nty, ntx, K, L)  int8     the tile's basis rows over lights
    scale (nty, ntx, 3, K)  float32  scale of (c', row k): coefficient scale x basis-row scale
    color (nty, ntx, 3, 3)  float16  color[c', c]: RGB channel c of color component c'
    rank  (nty, ntx, 3)     uint8    r: basis rows used by color component c'
    wide  (nty, ntx, 3)     uint8    w <= r: how many of them have 8-bit coefficients

Slot k holds row k's coefficient for k < w; rows w <= k < r are signed 4-bit pairs, row k in
slot w + (k - w) // 2, low nibble when k - w is even, high nibble when odd. Decoding pixel
(i, j) of tile (ti, tj), RGB channel c, under light weights ``w (L,)`` (or RGB weights
``w (L, 3)``, column c for channel c), with q[c', k] the unpacked coefficients::

    p[k]       = basis[ti, tj, k, :] @ w                                    per tile, O(K L)
    R(i, j, c) = sum_c' color[ti, tj, c', c] * sum_{k < rank[ti, tj, c']}
                     scale[ti, tj, c', k] * q[c', k] * p[k]                 per pixel, O(K)

which is linear in w: a light sum happens in code space, before one decode
(:func:`relight_view`, :func:`decode_pixels`, :func:`tile_operator`). Background pixels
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
    "unpack_coef",
    "relight_view",
    "decode_pixels",
    "psnr_db",
    "PSNR_PEAK_PERCENTILE",
    "LAYOUT",
    "CODE_ARRAYS",
    "DEFAULT_TILE",
]

#: PSNR peak: this percentile of the raw values over a view's object pixels (all lights, channels).
PSNR_PEAK_PERCENTILE = 99.5
#: Name of the code layout (for a store's attributes) and the arrays that make up one view's code.
LAYOUT = "tile-svd-color-v1"
CODE_ARRAYS = ("coef", "basis", "scale", "color", "rank", "wide")
#: Codec tile that measured best on the builtin scenes (8 divides the presets' chunk tiles).
DEFAULT_TILE = 8
#: The default codec target (dB, :func:`psnr_db` of a view's decoded object pixels): what
#: ``srf acquire`` and ``srf build`` aim at unless ``--codec-psnr`` says otherwise.
TARGET_PSNR_DB = 40.5

_QMAX = 127.0  # 8-bit coefficients and basis entries, symmetric
_QMAX4 = 7.0  # 4-bit coefficients, symmetric
# Bytes of the per-tile side information counted in code_bytes.
_SCALE_BYTES = 4  # one float32 per kept (color component, slot)
_COLOR_BYTES = 9 * 2  # the 3 x 3 float16 color matrix of a tile that keeps anything
_RANK_BYTES = 6  # rank and wide: three uint8 each per tile


def _mask_bytes(L: int) -> int:
    """Bytes of a tile's bit mask of lit lights (its basis rows store those entries only)."""
    return (L + 7) // 8


@dataclass
class ViewCode:
    """One view's code (layout in the module docstring) and its statistics.

    coef (H, W, 3, K) int8, basis (nty, ntx, K, L) int8, rank (nty, ntx, 3) uint8, tile T,
    scale (nty, ntx, 3, K) float32, color (nty, ntx, 3, 3) float16, wide (nty, ntx, 3) uint8.
    psnr_db: PSNR of the decoded view against the encoder's input (as :func:`psnr_db`);
    raw_bytes: float16 size of the object pixels' raw data (n_obj * L * 3 * 2);
    code_bytes: the meaningful payload: the used coefficient slots on object pixels, the lit
    entries of the kept basis rows, one float32 scale per kept (c', row), the color matrix and
    lit-light bit mask of every non-empty tile, and the rank and wide bytes of every tile.
    Codes read back from a store may carry nan / 0 statistics.
    """

    coef: np.ndarray
    basis: np.ndarray
    rank: np.ndarray
    tile: int
    scale: np.ndarray
    color: np.ndarray
    wide: np.ndarray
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

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of the code by name (:data:`CODE_ARRAYS`), e.g. for a store to write."""
        return {name: getattr(self, name) for name in CODE_ARRAYS}

    @classmethod
    def from_arrays(cls, arrays, tile: int, psnr_db: float = math.nan, raw_bytes: int = 0,
                    code_bytes: int = 0) -> "ViewCode":
        """Rebuild a code from :meth:`arrays` (any mapping with those names), checked."""
        missing = [name for name in CODE_ARRAYS if name not in arrays]
        if missing:
            raise InputError(f"codec: code arrays missing: {', '.join(missing)}")
        code = cls(tile=int(tile), psnr_db=float(psnr_db), raw_bytes=int(raw_bytes), code_bytes=int(code_bytes),
                   **{name: np.asarray(arrays[name]) for name in CODE_ARRAYS})
        code.check()
        return code

    def kernel_args(self) -> tuple:
        """The arrays in the order of the ``srf._kernels.codec`` kernels:
        (coef, basis, scale, color as float32 (Numba has no float16), rank, wide, tile)."""
        return (self.coef, self.basis, self.scale, np.ascontiguousarray(self.color, np.float32),
                self.rank, self.wide, int(self.tile))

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
            ("wide", self.wide, (nty, ntx, 3), (np.uint8,)),
        ):
            if arr.shape != shape or arr.dtype not in dts:
                raise InputError(f"codec: {name} must be {shape} {dts[0].__name__}, got {arr.shape} {arr.dtype}")
        for name in ("scale", "color"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise InputError(f"codec: {name} holds values that are not finite")
        if self.rank.size and int(self.rank.max()) > min(K, b.shape[-1]):
            raise InputError(f"codec: rank {int(self.rank.max())} exceeds the {min(K, b.shape[-1])} "
                             "basis rows a tile can use")
        if np.any(self.wide > self.rank):
            raise InputError("codec: wide (8-bit rows) must not exceed rank")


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


def _allocate(total, g8, g4, n_pix, row_cost, tile_cost, budget, floor=None, kernel=_k.allocate_at):
    """Rate allocation over the tiles of a view (Lagrangian rate-distortion search).

    total (n, 3) f8: energy of each tile's color components; g8, g4 (n, 3, K) f8: error removed
    by keeping basis row k with 8-bit / 4-bit coefficients (its energy minus its quantization
    error); n_pix (n,) object pixels per tile; row_cost (n,) bytes of one basis row; tile_cost
    (n,) fixed bytes of a tile that keeps anything. A color component keeps rows k < r, the
    first w of them at 8 bits, the rest at 4 bits; a tile stores R = max r basis rows.
    For a price lam per byte every tile minimizes error + lam * bytes exactly over (R, r, w) (the
    best w <= r is a running minimum, so this is O(K) per color component); lam is bisected to
    the largest price whose total error is within ``budget`` (all useful rows if even lam = 0
    misses it). ``floor`` (n, 3) f8: error each color component may keep for free (its share of
    the tile's Monte Carlo noise energy): only the error above it counts, so no bytes go into
    fitting noise, and a noisy tile does not use up the budget of the clean ones. Returns R
    (n,), r (n, 3), w (n, 3) ints and the model's total (counted) error. ``kernel``: one price's
    solution, :func:`srf._kernels.codec.allocate_at` or its NumPy twin (the same bits).
    """
    n, _, K = g8.shape
    if n == 0:
        z = np.zeros((0, 3), np.int64)
        return np.zeros(0, np.int64), z, z, 0.0
    zero = np.zeros((n, 3, 1))
    c8 = np.concatenate([zero, np.cumsum(g8, axis=2)], axis=2)  # (n, 3, K + 1)
    c4 = np.concatenate([zero, np.cumsum(g4, axis=2)], axis=2)
    npx = np.ascontiguousarray(n_pix, np.float64)
    row_cost = np.ascontiguousarray(row_cost, np.float64)
    tile_cost = np.ascontiguousarray(tile_cost, np.float64)
    fl = np.zeros((n, 3)) if floor is None else np.ascontiguousarray(floor, np.float64)
    total = np.ascontiguousarray(total, np.float64)

    def solve(lam):
        # per tile and color component: bytes of (r, w) are npx (w + (r - w) / 2) + scale bytes r,
        # the error total - c8[w] - (c4[r] - c4[w]); the best w <= r is a running minimum
        R, r, w, err = kernel(lam, total, c8, c4, npx, row_cost, tile_cost, float(_SCALE_BYTES), fl,
                              floor is not None)
        return R, r, w, float(np.maximum(err, 0.0).sum())

    sol = solve(0.0)
    if sol[3] > budget:
        return sol
    top = max(float(total.sum()), 1e-300)
    lo, hi = math.log(top * 1e-18), math.log(top)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        trial = solve(math.exp(mid))
        if trial[3] <= budget:
            lo, sol = mid, trial
        else:
            hi = mid
    return sol


def encode_view(
    images: np.ndarray,
    mask: np.ndarray,
    tile: int = DEFAULT_TILE,
    k_max: int = 32,
    target_psnr_db: float = TARGET_PSNR_DB,
    noise: np.ndarray | None = None,
) -> ViewCode:
    """Compress one view's reflectance images.

    images (L, H, W, 3) float32 linear HDR, premultiplied by coverage; mask (H, W) float32 in
    [0, 1], object pixels are mask > 0 (the others are encoded as 0). tile: side T of the codec
    tiles (a store chunk should hold whole tiles); k_max: basis rows per tile (at most L are
    used); target_psnr_db: the error budget, with :func:`psnr_db`'s definition, quantization
    included. Returns a :class:`ViewCode`; its ``psnr_db`` is measured on the actual decode and
    meets the target unless the target is out of reach of int8 codes with k_max rows.
    noise (H, W): the images' Monte Carlo noise energy per pixel (the variance of each value,
    summed over lights and channels; a path-traced capture): each tile's error up to its noise
    energy is free, the target applies to the error above it (the psnr_db reported is the
    plain one, noise included).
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
    n_pix = n_obj_t[live]
    # lights that reach no pixel of a tile (unlit, shadowed) give exact zeros in its basis rows,
    # which are not stored: a tile keeps a bit mask of its lit lights and those entries only
    lit = np.any(Xs != 0, axis=(1, 2))  # (n, L)
    n_lit = lit.sum(axis=1)
    tile_noise = None
    if noise is not None:
        nz = np.asarray(noise, np.float64)
        if nz.shape != (H, W) or not np.all(np.isfinite(nz)) or nz.min() < 0:
            raise InputError(f"noise must be a finite non-negative (H, W) = ({H}, {W}) array, got {nz.shape}")
        tile_noise = _to_tiles(np.where(obj, nz, 0.0), T).sum(axis=1)[live]  # (n,)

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
    V[~lit] = 0.0  # exact zeros where the tile is dark (eigh leaves round-off there)
    Vq, sb, _ = _k.quantize(V, _QMAX)  # int8 basis rows with a scale per row
    Vh = (Vq * sb[:, None, :]).astype(np.float32)
    vn2 = np.einsum("blk,blk->bk", Vh, Vh, dtype=np.float64)  # |v_k|^2, 1 up to quantization
    Cf = np.matmul(Yr, Vh).reshape(n * 3, P, Kc)  # coefficients, rows (c', pixel)
    energy = np.einsum("bpk,bpk->bk", Cf, Cf, dtype=np.float64).reshape(n, 3, Kc)
    q8, s8, e8 = _k.quantize(Cf, _QMAX)
    q4, s4, e4 = _k.quantize(Cf, _QMAX4)
    del Cf, G, Yr

    # 3. error removed by keeping a row: a row y loses |y - c v|^2 - |y|^2 = -c^2 (2 - |v|^2)
    #    with c = y . v, and gains the quantization error of c (cross terms between rows vanish to
    #    first order in the basis quantization; the encoder measures the result anyway)
    kept = energy * (2.0 - vn2[:, None, :])
    g8 = kept - e8.reshape(n, 3, Kc)
    g4 = kept - e4.reshape(n, 3, Kc)
    row_cost = n_lit.astype(np.float64)
    tile_cost = np.full(n, float(_COLOR_BYTES + _mask_bytes(L)))
    rows = np.arange(Kc)
    q8 = q8.reshape(n, 3, P, Kc)
    q4 = q4.reshape(n, 3, P, Kc)
    s8 = s8.reshape(n, 3, Kc)
    s4 = s4.reshape(n, 3, Kc)

    floor = None if tile_noise is None else np.repeat(tile_noise[:, None] / 3.0, 3, axis=1)

    def assemble(bud):
        R, r, w, model = _allocate(total, g8, g4, n_pix, row_cost, tile_cost, bud, floor)
        is8 = rows[None, None, :] < w[:, :, None]  # (n, 3, Kc)
        is4 = ~is8 & (rows[None, None, :] < r[:, :, None])
        q = np.where(is8[:, :, None, :], q8, np.where(is4[:, :, None, :], q4, 0))  # (n, 3, P, Kc)
        scale = (np.where(is8, s8, np.where(is4, s4, 0.0)) * sb[:, None, :]).astype(np.float32)
        basis = np.where(rows[None, :, None] < R[:, None, None], Vq.transpose(0, 2, 1), 0).astype(np.int8)
        # measured error of exactly what a decoder computes
        Yh = np.matmul(q.astype(np.float32) * scale[:, :, None, :], basis[:, None].astype(np.float32))
        Xh = np.einsum("bdpl,bdc->bpcl", Yh, D.astype(np.float32))
        e_t = np.einsum("bpcl,bpcl->b", Xs - Xh, Xs - Xh, dtype=np.float64)
        e = float(e_t.sum() if tile_noise is None else np.maximum(e_t - tile_noise, 0.0).sum())
        return R, r, w, q, scale, basis, model, e, float(e_t.sum())

    best = assemble(budget)
    bud = budget
    for _ in range(6):  # the error model is first order in the basis error: close any gap
        model, e = best[-3:-1]
        if e <= budget * 1.0005 or budget <= 0:
            break
        bud = min(bud, model) * budget / e * 0.999  # below the last model error: a new solution
        trial = assemble(bud)
        if trial[-2] < e:
            best = trial
    R, r, w, q, scale, basis, _, _, e = best
    mse = e / (n_obj * L * 3) if n_obj else 0.0

    # scatter the coded tiles into the view's arrays
    coef_t = np.zeros((nt, P, 3, k_max), np.int8)
    coef_t[live] = _k.pack_slots(q.transpose(0, 2, 1, 3), r[:, None, :], w[:, None, :], k_max)
    basis_a = np.zeros((nt, k_max, L), np.int8)
    basis_a[live, :Kc] = basis
    scale_a = np.zeros((nt, 3, k_max), np.float32)
    scale_a[live, :, :Kc] = scale
    color_a = np.zeros((nt, 3, 3), np.float16)
    color_a[live] = D
    rank_a = np.zeros((nt, 3), np.uint8)
    rank_a[live] = r
    wide_a = np.zeros((nt, 3), np.uint8)
    wide_a[live] = w

    slots = w + (r - w + 1) // 2
    code_bytes = int(
        (slots.sum(axis=1) * n_pix).sum()  # coefficients on object pixels
        + _SCALE_BYTES * r.sum()
        + (R * n_lit).sum()  # basis entries of lit lights
        + (_COLOR_BYTES + _mask_bytes(L)) * np.count_nonzero(R)
        + _RANK_BYTES * nt
    )
    return ViewCode(
        coef=np.ascontiguousarray(_from_tiles(coef_t, H, W, T)),
        basis=basis_a.reshape(nty, ntx, k_max, L),
        rank=rank_a.reshape(nty, ntx, 3),
        tile=T,
        scale=scale_a.reshape(nty, ntx, 3, k_max),
        color=color_a.reshape(nty, ntx, 3, 3),
        wide=wide_a.reshape(nty, ntx, 3),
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
    (L, 3). Returns P (3, K, 3) float32 with ``R(x, c) = sum_{c', k} q[x, c', k] P[c', k, c]``
    for the unpacked row coefficients q of every pixel x of the tile (:func:`unpack_coef`):
    forming P is O(K L), applying it O(K) per pixel.
    """
    basis_tile = np.asarray(basis_tile)
    K, L = basis_tile.shape
    wl = _weights_lc(w, L, "tile_operator")
    if wl.shape[1] == 1:
        wl = np.repeat(wl, 3, axis=1)
    return _k.light_operator(basis_tile, np.asarray(scale_tile, np.float32), np.asarray(color_tile),
                           np.asarray(rank_tile), wl)


def unpack_coef(coef, rank, wide) -> np.ndarray:
    """Coefficient slots (..., 3, K) int8 -> integer coefficient of each basis row (..., 3, K)
    int32, zero beyond the rank; rank and wide (..., 3) broadcast against the slots."""
    return _k.unpack_slots(coef, rank, wide)


def decode_tile(coef_tile, basis_tile, w, scale_tile, color_tile, rank_tile, wide_tile) -> np.ndarray:
    """Decode one tile under light weights w (L,) or (L, 3).

    coef_tile (h, w, 3, K) int8 and the tile's basis (K, L), scale (3, K), color (3, 3), rank (3,)
    and wide (3,) (slices of a :class:`ViewCode`'s arrays). Returns (h, w, 3) float32.
    """
    P = tile_operator(basis_tile, scale_tile, color_tile, rank_tile, w)
    q = unpack_coef(coef_tile, rank_tile, wide_tile).astype(np.float32)
    return np.einsum("ijdk,dkc->ijc", q, P).astype(np.float32)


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
    slots = _to_tiles(code.coef, T)[live]  # (n, P, 3, K)
    q = unpack_coef(slots, rank[live][:, None, :], code.wide.reshape(-1, 3)[live][:, None, :])
    Y = np.matmul(q.transpose(0, 2, 1, 3).astype(np.float32) * scale[:, :, None, :], basis[:, None])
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
    return _k.relight(*code.kernel_args(), w)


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
    return _k.decode_pixels(*code.kernel_args(), rows, cols, np.ascontiguousarray(w))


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
