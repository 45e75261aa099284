"""Shading operations and their deferred, cache-coherent execution (DESIGN 12, paper V-C, Table II).

A frame first *collects* its reflectance look-ups as shading operations (:class:`ShadingOps`):
(surfel, acquisition camera, acquisition light, pixel position (x, y) in that camera, RGB
weight), the weight folding in ``w_camera * w_light * A * I``. :func:`execute` then

1. **merges** the operations of one (surfel, camera, x, y) that differ only in the light into
   one operation with several light entries (the codec is linear in the light weights, so the
   light sum happens in code space before one decode; entries of the same light are summed);
2. splits each operation's bilinear footprint into **fragments**, one per store chunk (pixel
   tile of one view) its corners touch, and **sorts** the fragments by chunk (a counting sort);
3. runs the chunk accesses through an **LRU cache** of decoded chunks with a fixed byte budget
   (:class:`ChunkCache`): in sorted order every needed chunk is read once per frame, whatever
   the budget; misses are read in batches through a :class:`ChunkSource` and decoded on load;
4. **executes** the fragments against resident chunks, then divides and **accumulates** into
   per-surfel radiance (float64, race-free); only then are surfels splatted (``srf.splat``).

Sampling (DESIGN 10): R[c, j] is sampled bilinearly at continuous image coordinates (pixel (i, j)
has its center at (j + 0.5, i + 0.5)); the images are premultiplied by coverage m, so an
operation's value is ``sum_q b_q R_q / sum_q b_q m_q`` over its in-image corners q with bilinear
weights b (masked pixels drop out, the weights renormalize); an operation whose coverage sum is
at most ``min_coverage`` contributes nothing.

A decoded chunk (a cache slot, ``srf._kernels.shading``) holds, per pixel, the code-space row
values already folded with the codec tile's color rotation and scales,
``Z[i, j, c, k] = sum_c' color[c', c] scale[c', k] q[i, j, c', k]``, the tile's basis rows as
float32 (transposed, k innermost) and the coverage: an operation's corner costs O(K) per channel, the light sum O(K) per
light entry and codec tile. Slots have a fixed size (the store's largest rank Ke), so the budget
is a number of slots.
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numba
import numpy as np

from srf._kernels import shading as _k
from srf.errors import InputError, StoreError
from srf.store import SrfStore

__all__ = [
    "DEFAULT_CACHE_BYTES",
    "MIN_COVERAGE",
    "ShadingOps",
    "collect_ops",
    "ChunkGeometry",
    "CodeChunks",
    "ChunkSource",
    "CodeChunkSource",
    "SourceStats",
    "ChunkCache",
    "ExecStats",
    "execute",
]

#: Default byte budget of the decoded-chunk cache.
DEFAULT_CACHE_BYTES = 64 << 20
#: An operation whose coverage-weighted bilinear sum (sum_q b_q m_q) is at most this is dropped.
MIN_COVERAGE = 1e-3
#: Most chunks one batch asks a source for (bounds a batch's staging memory).
MAX_BATCH_READS = 1024
# Below these sizes a batch runs on one thread: a parallel launch costs ~0.1 to 1 ms (more on a
# loaded machine), about the work of a few thousand fragments or a few chunk decodes.
_SERIAL_FRAGMENTS = 4096
_SERIAL_CHUNKS = 4

_POPCOUNT4 = np.array([bin(i).count("1") for i in range(16)], np.int64)


# --------------------------------------------------------------------------------------------
# shading operations
# --------------------------------------------------------------------------------------------


@dataclass
class ShadingOps:
    """M shading operations (paper Table II), structure of arrays.

    surfel (M,) i4, cam (M,) i4 acquisition camera (view), light (M,) i4 index into that view's
    light set, x, y (M,) f4 continuous image position in camera cam, rgb (M, 3) f4 weight
    (``w_c * w_l * A * I``). Arrays are converted to these dtypes on construction.
    """

    surfel: np.ndarray
    cam: np.ndarray
    light: np.ndarray
    x: np.ndarray
    y: np.ndarray
    rgb: np.ndarray

    def __post_init__(self):
        for name, dt in (("surfel", np.int32), ("cam", np.int32), ("light", np.int32),
                         ("x", np.float32), ("y", np.float32), ("rgb", np.float32)):
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dt))
        M = self.surfel.shape[0] if self.surfel.ndim == 1 else -1
        for name in ("surfel", "cam", "light", "x", "y"):
            if getattr(self, name).shape != (M,):
                raise InputError(f"ShadingOps: {name} must be (M,), got {getattr(self, name).shape} (M = {M})")
        if self.rgb.shape != (M, 3):
            raise InputError(f"ShadingOps: rgb must be ({M}, 3), got {self.rgb.shape}")

    def __len__(self) -> int:
        return int(self.surfel.shape[0])

    @classmethod
    def empty(cls) -> "ShadingOps":
        z = np.zeros(0)
        return cls(z, z, z, z, z, np.zeros((0, 3)))

    @classmethod
    def concat(cls, parts: "list[ShadingOps]") -> "ShadingOps":
        """The operations of several collections (e.g. of several new lights), in order."""
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, n) for p in parts])
                     for n in ("surfel", "cam", "light", "x", "y", "rgb")))

    def take(self, idx) -> "ShadingOps":
        """The operations at idx (an index array or a boolean mask)."""
        return ShadingOps(self.surfel[idx], self.cam[idx], self.light[idx], self.x[idx], self.y[idx],
                          self.rgb[idx])

    def check(self, n_surfels: int, n_views: int, n_lights: int) -> None:
        """Raise :class:`InputError` unless indices are in range and values finite."""
        for name, hi in (("surfel", n_surfels), ("cam", n_views), ("light", n_lights)):
            a = getattr(self, name)
            if a.size and (int(a.min()) < 0 or int(a.max()) >= hi):
                raise InputError(f"shading ops: {name} indices must lie in 0..{hi - 1}, "
                                 f"got {int(a.min())}..{int(a.max())}")
        for name in ("x", "y", "rgb"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise InputError(f"shading ops: {name} contains non-finite values")


@dataclass
class MergedOps:
    """Operations already merged in code space (what :func:`execute` merges ShadingOps into):
    G ops with surfel, cam (G,) i4 and x, y (G,) f4, and light entries ``ent_start[g] <= e <
    ent_start[g + 1]`` (ent_start (G + 1,) i8): light ent_light (E,) i4, RGB weight ent_w (E, 3)
    f4. ``len()`` is E, the number of (surfel, camera, light) look-ups they stand for."""

    surfel: np.ndarray
    cam: np.ndarray
    x: np.ndarray
    y: np.ndarray
    ent_start: np.ndarray
    ent_light: np.ndarray
    ent_w: np.ndarray

    def __len__(self) -> int:
        return int(self.ent_light.shape[0])

    @property
    def n_ops(self) -> int:
        return int(self.surfel.shape[0])

    def check(self, n_surfels: int, n_views: int, n_lights: int) -> None:
        """Raise :class:`InputError` unless indices are in range, values finite and the entry
        ranges consistent."""
        G = self.n_ops
        if self.ent_start.shape != (G + 1,) or int(self.ent_start[-1]) != len(self) or \
                np.any(np.diff(self.ent_start) < 0):
            raise InputError("merged ops: ent_start must be (G + 1,), non-decreasing, ending at E")
        for name, a, hi in (("surfel", self.surfel, n_surfels), ("cam", self.cam, n_views),
                            ("light", self.ent_light, n_lights)):
            if a.size and (int(a.min()) < 0 or int(a.max()) >= hi):
                raise InputError(f"merged ops: {name} indices must lie in 0..{hi - 1}")
        for name in ("x", "y", "ent_w"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise InputError(f"merged ops: {name} contains non-finite values")


def merged_from_dense(dense, cam, w, xy, impl: str = "numba") -> MergedOps:
    """Merged operations of n surfels from their dense light weights (n, L, 3) (one light set
    shared by all views) and camera blends cam, w (n, kc), xy (n, kc, 2): one op per surfel and
    selected camera, its entries the surfel's lit lights (``ent_w = dense * w_camera``). The
    same operations :func:`execute` would merge from the (surfel, camera, light) ShadingOps,
    without making and sorting those."""
    k = _k.dense_merged_ops_ref if impl == "ref" else _k.dense_merged_ops
    args = (np.ascontiguousarray(dense, np.float32), np.ascontiguousarray(cam, np.int32),
            np.ascontiguousarray(w, np.float32), np.ascontiguousarray(xy, np.float32))
    return MergedOps(*k(*args))


def collect_ops(surfel, cams, cam_w, xy, lights, light_w, rgb) -> ShadingOps:
    """The shading operations of N queries (one surfel under one new light, in acquisition space).

    surfel (N,) i4; cams (N, kc) i4 selected acquisition cameras (-1: none), cam_w (N, kc) f4
    their weights, xy (N, kc, 2) f4 the surfel's projection in each (continuous image
    coordinates); lights (N, kl) (one light set for all views) or (N, kc, kl) (per selected
    camera) i4 acquisition lights (-1: none), light_w the same shape f4; rgb (N, 3) f4 the
    query's RGB weight (``A * I``). Operation (n, c, j) has weight ``rgb[n] * cam_w[n, c] *
    light_w[n, (c,) j]``; entries with a -1 index or zero weight are dropped. Operations come in
    query-major order (then camera slot, then light slot). The caller concatenates the
    operations of all new lights (:meth:`ShadingOps.concat`) or passes all queries at once.
    """
    surfel = np.asarray(surfel)
    N = surfel.shape[0] if surfel.ndim == 1 else -1
    cams = np.asarray(cams)
    if surfel.ndim != 1 or cams.ndim != 2 or cams.shape[0] != N:
        raise InputError(f"collect_ops: surfel must be (N,) and cams (N, kc), got {surfel.shape}, {cams.shape}")
    kc = cams.shape[1]
    cam_w = np.asarray(cam_w, np.float32)
    xy = np.asarray(xy, np.float32)
    lights = np.asarray(lights)
    light_w = np.asarray(light_w, np.float32)
    rgb = np.asarray(rgb, np.float32)
    if cam_w.shape != (N, kc) or xy.shape != (N, kc, 2):
        raise InputError(f"collect_ops: cam_w must be ({N}, {kc}) and xy ({N}, {kc}, 2), got {cam_w.shape}, {xy.shape}")
    if lights.ndim == 2:
        if lights.shape[0] != N:
            raise InputError(f"collect_ops: lights must be ({N}, kl) or ({N}, {kc}, kl), got {lights.shape}")
        lights = np.broadcast_to(lights[:, None, :], (N, kc, lights.shape[1]))
        if light_w.shape != (N, lights.shape[2]):
            raise InputError(f"collect_ops: light_w must have the shape of lights, got {light_w.shape}")
        light_w = np.broadcast_to(light_w[:, None, :], lights.shape)
    elif lights.ndim != 3 or lights.shape[:2] != (N, kc) or light_w.shape != lights.shape:
        raise InputError(f"collect_ops: lights must be ({N}, kl) or ({N}, {kc}, kl) with light_w alike, "
                         f"got {lights.shape}, {light_w.shape}")
    if rgb.shape != (N, 3):
        raise InputError(f"collect_ops: rgb must be ({N}, 3), got {rgb.shape}")
    for name, a in (("surfel", surfel), ("cams", cams), ("lights", lights)):
        if a.size and not np.issubdtype(a.dtype, np.integer):
            raise InputError(f"collect_ops: {name} must be integers, got {a.dtype}")
    for name, a in (("cam_w", cam_w), ("light_w", light_w), ("rgb", rgb)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"collect_ops: {name} contains non-finite values")
    w = cam_w[:, :, None] * light_w  # (N, kc, kl)
    keep = (cams[:, :, None] >= 0) & (lights >= 0) & (w != 0) & np.any(rgb != 0, axis=1)[:, None, None]
    n, c, j = np.nonzero(keep)
    pos = xy[n, c]
    if not np.all(np.isfinite(pos)):
        raise InputError("collect_ops: xy contains non-finite values at selected cameras")
    return ShadingOps(surfel=surfel[n], cam=cams[n, c], light=lights[n, c, j], x=pos[:, 0], y=pos[:, 1],
                      rgb=rgb[n] * w[n, c, j][:, None])


# --------------------------------------------------------------------------------------------
# chunk sources
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ChunkGeometry:
    """Chunk layout of a store's codes: V views of H x W pixels, chunks (pixel tiles) of side T
    holding codec tiles of side t, L lights, K coefficient slots stored, Ke <= K the largest rank
    (slots beyond it are empty everywhere). Chunk id = (v * nty + cy) * ntx + cx."""

    n_views: int
    height: int
    width: int
    tile: int
    code_tile: int
    n_lights: int
    k_max: int
    k_eff: int

    @property
    def nty(self) -> int:
        return self.height // self.tile

    @property
    def ntx(self) -> int:
        return self.width // self.tile

    @property
    def nc(self) -> int:
        """Codec tiles per chunk side."""
        return self.tile // self.code_tile

    @property
    def n_chunks(self) -> int:
        return self.n_views * self.nty * self.ntx

    @property
    def chunk_bytes(self) -> int:
        """Stored (uncompressed) bytes of one chunk: its coefficient slots, the codec tiles'
        basis, scales, color matrices (float16), ranks and widths, and its coverage (float16)."""
        T, nc, K, L = self.tile, self.nc, self.k_max, self.n_lights
        return T * T * 3 * K + nc * nc * (K * L + 3 * K * 4 + 9 * 2 + 3 + 3) + T * T * 2

    @property
    def slot_bytes(self) -> int:
        """Bytes of one decoded chunk in the cache (Z, basis rows, coverage, row counts)."""
        T, nc, Ke, L = self.tile, self.nc, self.k_eff, self.n_lights
        return T * T * Ke * 3 * 4 + nc * nc * Ke * L * 4 + T * T * 4 + nc * nc * 4

    def chunk_id(self, view, ty, tx):
        return (np.asarray(view, np.int64) * self.nty + ty) * self.ntx + tx

    def split_id(self, chunk):
        """chunk ids -> (view, ty, tx)."""
        chunk = np.asarray(chunk, np.int64)
        return chunk // (self.nty * self.ntx), (chunk // self.ntx) % self.nty, chunk % self.ntx


@dataclass
class CodeChunks:
    """n chunks of a store's codes, as read (srf.codec's layout, one chunk per leading index).

    coef (n, T, T, 3, Ke) i1, basis (n, nc, nc, Ke, L) i1, scale (n, nc, nc, 3, Ke) f4, color
    (n, nc, nc, 3, 3) f4, rank, wide (n, nc, nc, 3) u1, mask (n, T, T) f4; nbytes: their stored
    size (n * ChunkGeometry.chunk_bytes).
    """

    coef: np.ndarray
    basis: np.ndarray
    scale: np.ndarray
    color: np.ndarray
    rank: np.ndarray
    wide: np.ndarray
    mask: np.ndarray
    nbytes: int

    def __len__(self) -> int:
        return int(self.coef.shape[0])


class ChunkSource(Protocol):
    """Where chunks come from: a store through zarr today, raw shard reads later."""

    geometry: ChunkGeometry

    def read_many(self, chunks, reuse: bool = False) -> CodeChunks:
        """Read the chunks with ids ``chunks`` (n,), in that order. ``reuse``: the result may
        live in buffers that the source's next call overwrites (what :func:`execute` asks)."""
        ...


@dataclass
class SourceStats:
    """What a source did: calls (zarr calls, or batches of direct reads), chunks delivered,
    seconds spent."""

    calls: int = 0
    chunks: int = 0
    seconds: float = 0.0


# array name -> True when chunked in pixels (side T), False in codec tiles (side nc)
# Measured on the demo store: a rectangle costs 7 zarr calls (~0.5 ms each), each chunk inside it
# ~0.6 ms more (~0.1 ms per inner chunk of each of the 6 code arrays; coverage is one per view).
_CALL_CHUNKS = 6
_SOURCE_ARRAYS = {"coef": True, "basis": False, "scale": False, "color": False, "rank": False,
                  "wide": False, "mask": True}
# decoded coverage masks kept by a direct reader (one chunk per view: 0.5 MB at 512 x 512)
_MASK_VIEWS_KEPT = 32
# zstd threads decompressing a batch of direct reads (one per core)
_READ_THREADS = max(1, os.cpu_count() or 1)


class CodeChunkSource:
    """Reads (view, ty, tx) chunks of a store's codes and coverage.

    A local store in srf's own layout is read **directly** (``srf.shardio``: each chunk's
    inner chunks by the shard index and crc32c, zstd on its own threads): about 0.2 ms per
    chunk instead of 7 to 9 ms through zarr's array API. Otherwise (a URL, another layout,
    ``direct=False``) ``read_many`` groups the requested chunks by view and reads each view's
    bounding rectangle of them (split into row bands when the rectangle is mostly unrequested)
    with one zarr call per array: a zarr call costs about 0.3 to 1 ms, far more than the bytes
    of one chunk. Both deliver the same arrays (tested). Slots beyond the store's largest rank
    (empty everywhere) are not delivered. ``preload=True`` reads all codes into memory first
    (reads then only slice), the "codes cached" case.
    """

    def __init__(self, store: SrfStore, preload: bool = False, direct: bool = True):
        if not isinstance(store, SrfStore):
            raise InputError(f"CodeChunkSource: expected an SrfStore, got {type(store).__name__}")
        if not (store.stage("codes") or {}).get("complete") or not store.has("codes/coef"):
            raise StoreError(f"{store.path}: no codes (run `srf build`)")
        g = store.group
        self.store = store
        self._arr = {name: g[f"codes/{name}"] for name in _SOURCE_ARRAYS if name != "mask"}
        self._arr["mask"] = g["masks"]
        K = int(self._arr["coef"].shape[-1])
        self.geometry = ChunkGeometry(
            n_views=store.n_views, height=store.height, width=store.width, tile=store.tile,
            code_tile=store.code_tile, n_lights=store.n_lights, k_max=K,
            k_eff=max(1, store.max_rank()),
        )
        if self.geometry.tile % self.geometry.code_tile:
            raise StoreError(f"{store.path}: codec tile {store.code_tile} does not divide the chunk tile {store.tile}")
        self.stats = SourceStats(calls=1)
        self._mem: dict[str, np.ndarray] | None = None
        self._direct = self._direct_readers(store) if direct and not preload else None
        self._staging: dict[str, np.ndarray] | None = None
        if preload:
            t0 = time.perf_counter()
            V = self.geometry.n_views
            mem = {}
            for name in _SOURCE_ARRAYS:
                mem[name] = np.stack([self._fetch(name, v, slice(None), slice(None)) for v in range(V)])
            self._mem = mem
            self.stats.calls += len(_SOURCE_ARRAYS) * V
            self.stats.seconds += time.perf_counter() - t0

    @property
    def direct(self) -> bool:
        """True when chunks are read directly (``srf.shardio``), not through zarr."""
        return self._direct is not None

    def _direct_readers(self, store: SrfStore) -> dict | None:
        """Direct readers of the source arrays, or None unless every one of them is in a
        layout ``srf.shardio`` reads and each store chunk lies inside one of its chunks."""
        from srf import shardio
        from srf.store import _is_url

        if _is_url(store.path):
            return None
        g = self.geometry
        readers = {}
        for name, pix in _SOURCE_ARRAYS.items():
            arr = self._arr[name]
            # a view's coverage is one chunk that serves all its tiles: keep a few decoded
            label = "masks" if name == "mask" else f"codes/{name}"
            r = shardio.ChunkReader.open(Path(store.path) / label, label=label,
                                         keep=_MASK_VIEWS_KEPT if name == "mask" else 0)
            side = g.tile if pix else g.nc
            if (r is None or r.shape != tuple(arr.shape) or r.dtype != np.dtype(arr.dtype).newbyteorder("<")
                    or r.chunk[0] != 1 or r.chunk[1] % side or r.chunk[2] % side
                    or r.chunk[3:] != tuple(arr.shape[3:])):
                return None
            readers[name] = r
        return readers

    def _read_direct(self, ids: np.ndarray, out: dict) -> None:
        """Fill ``out`` (read_many's arrays) with the chunks ``ids`` by direct reads: every
        chunk's zstd frames first (index, pread, crc32c), then all decompressed at once on
        zstd's threads, then sliced into place."""
        from srf import shardio

        g = self.geometry
        view, cy, cx = g.split_id(ids)
        # (output array, row, reader, coords, y offset, x offset, side) of each frame to decode
        todo, frames, sizes = [], [], []
        for i in range(len(ids)):
            v, y, x = int(view[i]), int(cy[i]), int(cx[i])
            for name, pix in _SOURCE_ARRAYS.items():
                r = self._direct[name]
                side = g.tile if pix else g.nc
                cs = r.chunk
                y0, x0 = y * side, x * side
                coords = (v, y0 // cs[1], x0 // cs[2]) + (0,) * (len(cs) - 3)
                at = (name, i, y0 % cs[1], x0 % cs[2], side)
                if name == "mask":  # one chunk serves a view's tiles: decoded and kept
                    self._place(out, at, r.read(coords))
                    continue
                fr = r.frame(coords)
                if fr is None:
                    self._place(out, at, r.filled())
                    continue
                todo.append((at, r, coords))
                frames.append(fr)
                sizes.append(r._chunk_bytes)
        try:
            bufs = shardio.decompress_many(frames, sizes, _READ_THREADS)
        except Exception:
            # name the bad chunk: decode one by one (a checksum-valid frame zstd rejects)
            bufs = [r._decode(fr, coords) for (_, r, coords), fr in zip(todo, frames)]
        for (at, r, coords), buf in zip(todo, bufs):
            self._place(out, at, buf if isinstance(buf, np.ndarray) else r.array(buf, coords))
        if ids.size:
            self.stats.calls += 1

    def _place(self, out: dict, at: tuple, block: np.ndarray) -> None:
        """Put the part of a read chunk that is store chunk ``at`` into read_many's arrays."""
        name, i, oy, ox, side = at
        block = block[0, oy:oy + side, ox:ox + side]
        Ke = self.geometry.k_eff
        if name in ("coef", "scale"):
            block = block[..., :Ke]
        elif name == "basis":
            block = block[:, :, :Ke]
        out[name][i] = block

    def _selection(self, name: str, v: int, ys: slice, xs: slice) -> tuple:
        """The zarr selection of array ``name`` of view v over (ys, xs): code slots beyond the
        store's largest rank are left out."""
        Ke = self.geometry.k_eff
        if name in ("coef", "scale"):
            return (v, ys, xs, slice(None), slice(0, Ke))
        if name == "basis":
            return (v, ys, xs, slice(0, Ke), slice(None))
        return (v, ys, xs)

    @staticmethod
    def _converted(name: str, a) -> np.ndarray:
        return np.asarray(a, np.float32) if name in ("color", "mask") else np.asarray(a)

    def _fetch(self, name: str, v: int, ys: slice, xs: slice) -> np.ndarray:
        """One zarr call: array ``name`` of view v over (ys, xs), trimmed and converted."""
        return self._converted(name, self._arr[name][self._selection(name, v, ys, xs)])

    def _slices(self, name: str, y0: int, y1: int, x0: int, x1: int) -> tuple[slice, slice]:
        """Pixel (or codec-tile) slices of chunk rows y0:y1 and columns x0:x1."""
        side = self.geometry.tile if _SOURCE_ARRAYS[name] else self.geometry.nc
        return slice(y0 * side, y1 * side), slice(x0 * side, x1 * side)

    def _regions(self, reqs) -> list[np.ndarray]:
        """Many :meth:`_region` reads at once: (name, v, y0, y1, x0, x1) each. From the store,
        all of them go to zarr's event loop together (one round trip instead of one per region:
        measured 1.6x faster on 50 regions)."""
        if self._mem is not None or len(reqs) < 2:
            return [self._region(*r) for r in reqs]
        from zarr.core.sync import sync

        sels = [self._selection(name, v, *self._slices(name, y0, y1, x0, x1))
                for name, v, y0, y1, x0, x1 in reqs]

        async def fetch_all():
            return await asyncio.gather(*[self._arr[r[0]]._async_array.getitem(sel)
                                          for r, sel in zip(reqs, sels)])

        got = sync(fetch_all())
        self.stats.calls += 1
        return [self._converted(r[0], a) for r, a in zip(reqs, got)]

    def _region(self, name: str, v: int, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        ys, xs = self._slices(name, y0, y1, x0, x1)
        if self._mem is not None:
            return self._mem[name][v, ys, xs]
        self.stats.calls += 1
        return self._fetch(name, v, ys, xs)

    def read(self, view: int, ty: int, tx: int) -> CodeChunks:
        """One chunk (as a batch of one)."""
        g = self.geometry
        if not (0 <= view < g.n_views and 0 <= ty < g.nty and 0 <= tx < g.ntx):
            raise InputError(f"CodeChunkSource.read: chunk ({view}, {ty}, {tx}) outside "
                             f"{g.n_views} views x {g.nty} x {g.ntx} tiles")
        return self.read_many(g.chunk_id(view, ty, tx).reshape(1))

    def _buffers(self, n: int, reuse: bool) -> dict[str, np.ndarray]:
        """read_many's output arrays for n chunks: fresh, or (``reuse``) views of staging
        buffers kept across calls. Reusing matters: a batch's ~75 MB of fresh pages cost more
        to map than its reads (glibc returns blocks that large to the system on free)."""
        g = self.geometry
        T, nc, Ke, L = g.tile, g.nc, g.k_eff, g.n_lights
        shapes = {
            "coef": ((T, T, 3, Ke), np.int8), "basis": ((nc, nc, Ke, L), np.int8),
            "scale": ((nc, nc, 3, Ke), np.float32), "color": ((nc, nc, 3, 3), np.float32),
            "rank": ((nc, nc, 3), np.uint8), "wide": ((nc, nc, 3), np.uint8), "mask": ((T, T), np.float32),
        }
        if not reuse:
            return {name: np.empty((n,) + sh, dt) for name, (sh, dt) in shapes.items()}
        if self._staging is None or len(self._staging["coef"]) < n:
            self._staging = {name: np.empty((n,) + sh, dt) for name, (sh, dt) in shapes.items()}
        return {name: a[:n] for name, a in self._staging.items()}

    def read_many(self, chunks, reuse: bool = False) -> CodeChunks:
        """Read chunks by id (n,) (any order, no repeats needed), few zarr calls per view.
        ``reuse``: deliver them in staging buffers that the next ``reuse`` call overwrites."""
        t0 = time.perf_counter()
        g = self.geometry
        ids = np.asarray(chunks, np.int64).reshape(-1)
        n = len(ids)
        T, nc = g.tile, g.nc
        out = self._buffers(n, reuse)
        if self._direct is not None:
            self._read_direct(ids, out)
            self.stats.chunks += n
            self.stats.seconds += time.perf_counter() - t0
            return CodeChunks(**out, nbytes=n * g.chunk_bytes)
        view, cy, cx = g.split_id(ids)
        jobs = [(int(v), idx, rect, name, pix)
                for v in np.unique(view)
                for idx, rect in _rectangles(cy[view == v], cx[view == v], np.flatnonzero(view == v))
                for name, pix in _SOURCE_ARRAYS.items()]
        regions = self._regions([(name, v, *rect) for v, _, rect, name, _ in jobs])
        for (v, idx, (y0, y1, x0, x1), name, pix), reg in zip(jobs, regions):
            side = T if pix else nc
            # (ny * side, nx * side, ...) -> (ny, nx, side, side, ...), one chunk per (ry, rx)
            reg = reg.reshape((y1 - y0, side, x1 - x0, side) + reg.shape[2:]).swapaxes(1, 2)
            out[name][idx] = reg[cy[idx] - y0, cx[idx] - x0]
        self.stats.chunks += n
        self.stats.seconds += time.perf_counter() - t0
        return CodeChunks(**out, nbytes=n * g.chunk_bytes)


def _rectangles(cy: np.ndarray, cx: np.ndarray, idx: np.ndarray):
    """Cover the chunks (cy, cx) of one view with few rectangles of chunk coordinates: their
    bounding box, or one span per chunk row when that is cheaper (a zarr call costs about as
    much as decoding ``_CALL_CHUNKS`` chunks more). Yields (indices of the chunks inside,
    (y0, y1, x0, x1))."""
    y0, y1, x0, x1 = int(cy.min()), int(cy.max()) + 1, int(cx.min()), int(cx.max()) + 1
    rows = np.unique(cy)
    spans = {int(r): (int(cx[cy == r].min()), int(cx[cy == r].max()) + 1) for r in rows}
    box = _CALL_CHUNKS + (y1 - y0) * (x1 - x0)
    split = sum(_CALL_CHUNKS + b - a for a, b in spans.values())
    if box <= split:
        yield idx, (y0, y1, x0, x1)
        return
    for r, (a, b) in spans.items():
        yield idx[cy == r], (r, r + 1, a, b)


# --------------------------------------------------------------------------------------------
# the decoded-chunk cache
# --------------------------------------------------------------------------------------------


class ChunkCache:
    """Decoded chunks in ``n_slots`` fixed-size slots (``geometry.slot_bytes`` each) with LRU
    eviction, for a byte budget ``cache_bytes``. ``cache_bytes=None`` makes an unlimited cache:
    it starts small and :func:`execute` grows it to hold every chunk a frame needs, so nothing
    is ever evicted. A cache can be kept across frames: chunks resident from the last frame are
    hits."""

    def __init__(self, geometry: ChunkGeometry, cache_bytes: int | None = DEFAULT_CACHE_BYTES):
        g = geometry
        self.geometry = g
        self.unlimited = cache_bytes is None
        if self.unlimited:
            S = min(g.n_chunks, 64)
        else:
            if isinstance(cache_bytes, bool) or not isinstance(cache_bytes, (int, np.integer)):
                raise InputError(f"cache_bytes must be an integer or None, got {cache_bytes!r}")
            S = min(g.n_chunks, int(cache_bytes) // g.slot_bytes)
            if S < 1:
                raise InputError(f"cache_bytes={cache_bytes} holds no decoded chunk "
                                 f"(one takes {g.slot_bytes} bytes)")
        self.n_slots = S
        T, nc, Ke, L = g.tile, g.nc, g.k_eff, g.n_lights
        self.Z = np.zeros((S, T, T, 3, Ke), np.float32)
        self.B = np.zeros((S, nc, nc, L, Ke), np.float32)
        self.M = np.zeros((S, T, T), np.float32)
        self.R = np.zeros((S, nc, nc), np.int32)
        if not self.unlimited:
            # reserve the budget now: the pages of a fresh allocation are mapped on first write,
            # which would otherwise land in the first frame's decode (measured 0.7 s for 256 MB
            # in a VM whose host maps guest memory lazily; ~0.1 s elsewhere)
            for a in (self.Z, self.B):
                a.fill(0)
        self.clear()

    def grow(self, n_slots: int) -> None:
        """Make room for n_slots chunks (an unlimited cache only), keeping what is resident; the
        new empty slots go to the LRU end, so they fill before anything is evicted."""
        S, S2 = self.n_slots, min(int(n_slots), self.geometry.n_chunks)
        if S2 <= S:
            return
        if not self.unlimited:
            raise InputError("ChunkCache.grow: a cache with a byte budget has a fixed size")
        S2 = min(max(S2, 2 * S), self.geometry.n_chunks)
        for name in ("Z", "B", "M", "R"):
            a = getattr(self, name)
            b = np.zeros((S2,) + a.shape[1:], a.dtype)
            b[:S] = a
            setattr(self, name, b)
        new = np.arange(S, S2, dtype=np.int32)
        self.slot_chunk = np.concatenate([self.slot_chunk, np.full(S2 - S, -1, np.int32)])
        tail = int(self.ends[1])
        self.next = np.concatenate([self.next, new + 1])
        self.next[tail] = S
        self.next[-1] = -1
        self.prev = np.concatenate([self.prev, new - 1])
        self.prev[S] = tail
        self.ends[1] = S2 - 1
        self.n_slots = S2

    @property
    def nbytes(self) -> int:
        return self.n_slots * self.geometry.slot_bytes

    def clear(self) -> None:
        """Forget every resident chunk."""
        S = self.n_slots
        self.chunk_slot = np.full(self.geometry.n_chunks, -1, np.int32)
        self.slot_chunk = np.full(S, -1, np.int32)
        # list from the head (most recent) S - 1 down to the tail 0: slots fill in order 0, 1, ...
        self.prev = np.arange(1, S + 1, dtype=np.int32)
        self.prev[-1] = -1
        self.next = np.arange(-1, S - 1, dtype=np.int32)
        self.ends = np.array([S - 1, 0], np.int32)

    def lru_state(self) -> tuple[np.ndarray, ...]:
        """Copies of the LRU state (chunk_slot, slot_chunk, prev, next, ends), for simulations."""
        return tuple(a.copy() for a in (self.chunk_slot, self.slot_chunk, self.prev, self.next, self.ends))

    @property
    def resident(self) -> int:
        return int(np.count_nonzero(self.slot_chunk >= 0))


# --------------------------------------------------------------------------------------------
# execution
# --------------------------------------------------------------------------------------------


@dataclass
class ExecStats:
    """What one :func:`execute` did.

    ops: operations given; merged_ops: operations executed after merging (= ops unmerged);
    fragments: (operation, chunk) look-ups; taps: bilinear corners used; empty_ops: executed
    operations with coverage <= min_coverage (contributed nothing); chunks_needed: distinct
    chunks touched; chunk_reads / bytes_read: chunks read from the source and their *stored*
    (uncompressed) size (``ChunkGeometry.chunk_bytes`` each); cache_hits: look-ups served by a
    resident chunk (fragments - chunk_reads); naive_*: the same for the unsorted, unmerged
    operation order with the same budget and starting cache (an LRU simulation for
    order="sorted", the executed figures for order="naive"; -1 when not simulated); cache_slots,
    slot_bytes: the cache's size; batches: load-then-execute rounds; source_calls: zarr calls;
    seconds: wall time, split into plan (merge, fragments, sort, LRU), read (source), decode,
    exec (fragments) and reduce.
    """

    ops: int = 0
    merged_ops: int = 0
    fragments: int = 0
    taps: int = 0
    empty_ops: int = 0
    chunks_needed: int = 0
    chunk_reads: int = 0
    bytes_read: int = 0
    cache_hits: int = 0
    naive_chunk_reads: int = -1
    naive_bytes_read: int = -1
    naive_cache_hits: int = -1
    cache_slots: int = 0
    slot_bytes: int = 0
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
        for name in ("op_fragments", "counting_sort", "merge_ops", "lru_access", "plan_batches",
                     "decode_chunks", "exec_fragments", "reduce_ops"):
            setattr(self, name, getattr(_k, name + suf))
        # one-thread variants (the same per-item code) for batches too small for a parallel launch
        self.decode_chunks_serial = _k.decode_chunks_ref if ref else _k.decode_chunks_serial
        self.exec_fragments_serial = _k.exec_fragments_ref if ref else _k.exec_fragments_serial


_IMPLS = {"numba": _Impl(False), "ref": _Impl(True)}


def _fragments(impl, geom: ChunkGeometry, cam, x, y, chunks_only: bool = False):
    """Fragments of ops in op order: chunk (F,) i4, mask (F,) u1, op (F,) i8, start (M + 1,) i8
    (the chunks alone with chunks_only)."""
    ch, mk, cnt = impl.op_fragments(cam, x, y, geom.height, geom.width, geom.tile, geom.nty, geom.ntx)
    valid = ch >= 0
    if chunks_only:
        return ch[valid]
    start = np.zeros(len(cam) + 1, np.int64)
    np.cumsum(cnt, out=start[1:])
    return ch[valid], mk[valid], np.repeat(np.arange(len(cam), dtype=np.int64), cnt), start


def _resident_first(cache: "ChunkCache", pos_frag, access, run_start):
    """Reorder a sorted access sequence so that the chunks already resident come first.

    In plain chunk order, a frame evicts chunks the last frame left resident before it reaches
    them (an LRU scan); visiting them first makes each a hit. Still every needed chunk is
    accessed once. Returns (pos_frag, access, run_start) reordered."""
    res = cache.chunk_slot[access] >= 0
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


def execute(ops: ShadingOps, source: ChunkSource, n_surfels: int,
            cache_bytes: int | None = DEFAULT_CACHE_BYTES, order: str = "sorted", *,
            merge: bool = True, cache: ChunkCache | None = None, simulate_naive: bool = True,
            min_coverage: float = MIN_COVERAGE, impl: str = "numba") -> tuple[np.ndarray, ExecStats]:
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
    the kernels (tests).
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
    st = ExecStats(ops=len(ops), slot_bytes=geom.slot_bytes)
    ops.check(int(n_surfels), geom.n_views, geom.n_lights)
    if cache is None:
        cache = ChunkCache(geom, cache_bytes)
    elif cache.geometry != geom:
        raise InputError("execute: the cache was made for another store layout")
    calls0 = getattr(getattr(source, "stats", None), "calls", 0)

    # 1. operations to execute: merged in code space, or as given
    if premerged:
        op_surfel, op_cam, op_x, op_y = ops.surfel, ops.cam, ops.x, ops.y
        ent_start, ent_light, ent_w = ops.ent_start, ops.ent_light, ops.ent_w
    elif order == "sorted" and merge and len(ops):
        first, ent_start, ent_light, ent_w = kern.merge_ops(
            ops.surfel, ops.cam, ops.x, ops.y, ops.light, ops.rgb, int(n_surfels), geom.n_views, geom.n_lights)
        op_surfel, op_cam, op_x, op_y = ops.surfel[first], ops.cam[first], ops.x[first], ops.y[first]
    else:
        op_surfel, op_cam, op_x, op_y = ops.surfel, ops.cam, ops.x, ops.y
        ent_start, ent_light, ent_w = np.arange(len(ops) + 1, dtype=np.int64), ops.light, ops.rgb
    st.merged_ops = len(op_surfel)

    # 2. fragments and their order
    frag_chunk, frag_mask, frag_op, frag_start = _fragments(kern, geom, op_cam, op_x, op_y)
    F = len(frag_chunk)
    st.fragments = F
    st.taps = int(_POPCOUNT4[frag_mask].sum())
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
    if cache.unlimited:
        cache.grow(cache.resident + int(np.count_nonzero(cache.chunk_slot[needed] < 0)))
    st.cache_slots = cache.n_slots

    # 3. cache traffic: the naive order's (simulated, from the same starting state), then ours
    if order == "sorted" and simulate_naive:
        # premerged ops: the naive order visits a surfel's cameras once per light, in turn; those
        # repeats hit in any cache of kc x 4 chunks, so the sequence of the merged ops (surfel
        # order, no sort) has the same misses
        nchunk = _fragments(kern, geom, ops.cam, ops.x, ops.y, chunks_only=True)
        naccess, _ = _runs(nchunk)
        _, nmiss = kern.lru_access(naccess, *cache.lru_state())
        st.naive_chunk_reads = int(np.count_nonzero(nmiss))
        st.naive_bytes_read = st.naive_chunk_reads * geom.chunk_bytes
        st.naive_cache_hits = len(nchunk) - st.naive_chunk_reads
    run_slot, run_miss = kern.lru_access(access, cache.chunk_slot, cache.slot_chunk, cache.prev,
                                         cache.next, cache.ends)
    st.chunk_reads = int(np.count_nonzero(run_miss))
    st.bytes_read = st.chunk_reads * geom.chunk_bytes
    st.cache_hits = F - st.chunk_reads
    if order == "naive":
        st.naive_chunk_reads, st.naive_bytes_read, st.naive_cache_hits = st.chunk_reads, st.bytes_read, st.cache_hits
    bstart = kern.plan_batches(run_slot, access, run_miss, cache.n_slots, MAX_BATCH_READS)
    st.batches = len(bstart) - 1
    pos_slot = np.repeat(run_slot, np.diff(run_start)).astype(np.int32)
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
                       np.ascontiguousarray(run_slot[load]), cache.Z, cache.B, cache.M, cache.R)
                t2 = time.perf_counter()
                st.seconds_read += t1 - t0
                st.seconds_decode += t2 - t1
            t2 = time.perf_counter()
            p0, p1 = int(run_start[a0]), int(run_start[a1])
            run = kern.exec_fragments if p1 - p0 >= _SERIAL_FRAGMENTS else kern.exec_fragments_serial
            run(p0, p1, max(1, min(p1 - p0, 8 * nthreads)), pos_frag, pos_slot, frag_op, frag_chunk, frag_mask,
                op_x, op_y, ent_start, ent_light, ent_w, cache.Z, cache.B, cache.M, cache.R, geom.nty,
                geom.ntx, num, den)
            st.seconds_exec += time.perf_counter() - t2
    except BaseException:
        cache.clear()  # its LRU state already reflects loads that did not happen
        raise

    # 5. divide and accumulate into surfels
    t0 = time.perf_counter()
    rad, st.empty_ops = kern.reduce_ops(frag_start, num, den, op_surfel, int(n_surfels), float(min_coverage))
    t1 = time.perf_counter()
    st.seconds_reduce = t1 - t0
    st.source_calls = getattr(getattr(source, "stats", None), "calls", 0) - calls0
    st.seconds = t1 - t_start
    return rad.astype(np.float32), st
