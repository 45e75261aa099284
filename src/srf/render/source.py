"""Chunk sources: reading a store's codes chunk by chunk for deferred execution (design §12).

A chunk is one (view, pixel tile) of the store's code arrays and coverage (:class:`ChunkGeometry`
gives the layout). :class:`CodeChunkSource` delivers batches of chunks as :class:`CodeChunks`:
directly from the shard files for a local store in srf's own layout (``srf.shardio``), else
through zarr.
"""

from __future__ import annotations

import asyncio
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from srf import shardio
from srf.errors import InputError, StoreError
from srf.store import SrfStore, is_url

__all__ = ["ChunkGeometry", "CodeChunks", "ChunkSource", "SourceStats", "CodeChunkSource"]


#: Cache slots start at multiples of this many bytes (their float parts need 4).
SLOT_ALIGN = 16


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
        """Bytes of the largest decoded chunk in the cache, every row at the store's largest
        rank (``srf.render.cache.slot_sizes``: 8-bit coefficients and basis rows, the float
        colour factors, coverage, ranks)."""
        T, nc, Ke, L = self.tile, self.nc, self.k_eff, self.n_lights
        n = T * T * 3 * Ke + nc * nc * (Ke * L + 9 * Ke * 4 + 3 * 4) + T * T * 4
        return (n + SLOT_ALIGN - 1) // SLOT_ALIGN * SLOT_ALIGN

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
    """Where chunks come from (:class:`CodeChunkSource`: direct shard reads, or zarr)."""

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
        self._widths: np.ndarray | None = None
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

    def row_widths(self) -> np.ndarray:
        """Each chunk's row widths (n_chunks, 3) i4: per colour row, the largest rank among its
        codec tiles (how wide a cache slot keeps that row, ``srf.render.cache``). Read once, from
        the store's rank array (V, H / t, W / t, 3)."""
        if self._widths is None:
            g = self.geometry
            if self._mem is not None:
                r = self._mem["rank"]
            elif self._direct is not None:
                r = self._ranks_direct()
            else:
                r = np.asarray(self._arr["rank"][...])
            nc = g.nc
            w = r.reshape(g.n_views, g.nty, nc, g.ntx, nc, 3).max(axis=(2, 4))
            self._widths = np.ascontiguousarray(np.minimum(w.reshape(-1, 3), g.k_eff), np.int32)
        return self._widths

    def _ranks_direct(self) -> np.ndarray:
        """The whole rank array, every chunk file read once and its frames decompressed
        together (``shardio.blocks``): about 0.5 s at the doll preset, where zarr's array API
        takes 28 s (432 shards of 256 inner chunks)."""
        rd = self._direct["rank"]
        out = np.full(rd.shape, rd.fill[()], rd.dtype)
        _, _, per = shardio.outer_grid(rd)
        for outer, arrays, _ in shardio.blocks(rd):
            for i, a in arrays:
                at = tuple((o * p + q) * c for o, p, q, c in zip(outer, per, np.unravel_index(i, per), rd.chunk))
                out[tuple(slice(s, s + n) for s, n in zip(at, a.shape))] = a
        return out

    @property
    def direct(self) -> bool:
        """True when chunks are read directly (``srf.shardio``), not through zarr."""
        return self._direct is not None

    def _direct_readers(self, store: SrfStore) -> dict | None:
        """Direct readers of the source arrays, or None unless every one of them is in a
        layout ``srf.shardio`` reads and each store chunk lies inside one of its chunks."""
        if is_url(store.path):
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
            self._check(ids, out)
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
        self._check(ids, out)
        self.stats.chunks += n
        self.stats.seconds += time.perf_counter() - t0
        return CodeChunks(**out, nbytes=n * g.chunk_bytes)


    def _check(self, ids: np.ndarray, out: dict) -> None:
        """The values the decode kernels index with or trust, as read: ranks within the code
        slots delivered, widths within ranks, coverage in [0, 1], scales and colors finite.
        StoreError naming the first bad chunk (a kernel would read out of bounds, or draw
        wrong pixels without a word)."""
        if not len(ids):
            return
        g, m = self.geometry, out["mask"]
        # one reduction each on the whole batch (this is on every frame's path); per chunk only
        # to name a bad one
        if (out["rank"].max() <= g.k_eff and np.all(out["wide"] <= out["rank"])
                and m.min() >= 0 and m.max() <= 1  # NaN fails both
                and np.isfinite(out["scale"]).all() and np.isfinite(out["color"]).all()):
            return
        n = len(ids)
        with np.errstate(invalid="ignore"):
            checks = (
                ("codes/rank", (out["rank"] <= g.k_eff).reshape(n, -1).all(axis=1),
                 f"a rank beyond the store's largest rank {g.k_eff}"),
                ("codes/wide", (out["wide"] <= out["rank"]).reshape(n, -1).all(axis=1),
                 "more 8-bit rows than the rank"),
                ("masks", ((m >= 0) & (m <= 1)).reshape(n, -1).all(axis=1),
                 "coverage that is not finite in [0, 1]"),
                ("codes/scale", np.isfinite(out["scale"]).reshape(n, -1).all(axis=1), "scales that are not finite"),
                ("codes/color", np.isfinite(out["color"]).reshape(n, -1).all(axis=1), "colors that are not finite"),
            )
        for name, ok, what in checks:
            if not ok.all():
                v, ty, tx = (int(x[0]) for x in g.split_id(ids[np.argmin(ok)].reshape(1)))
                raise StoreError(f"{self.store.path}: {name} of view {v}, pixel tile ({ty}, {tx}) holds {what}")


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


