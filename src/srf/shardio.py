"""Direct reads of a local store's zarr v3 chunks: the shard index, a byte range, zstd, crc32c.

The renderer's chunk source (``srf.render.source.CodeChunkSource``) reads a frame's code chunks one
store chunk (pixel tile) at a time. Through zarr's array API each inner chunk of a shard costs
about a millisecond of bookkeeping (selection, event loop, codec pipeline), many times the
0.1-0.2 ms that decompressing it takes; a cold doll-preset frame spent 13 of its 14 seconds
there. This module reads the same bytes itself, for the only layouts srf writes:

* a **sharded** array (``sharding_indexed``, index at the end or the start): the shard file at
  the chunk key of the outer chunk holds its inner chunks back to back and an index of
  ``(offset, nbytes)`` uint64 pairs, little-endian, one per inner chunk in C order, followed
  by the index's crc32c; ``(2**64 - 1, 2**64 - 1)`` marks an inner chunk that was never
  written (it reads as the fill value);
* an **unsharded** array: the chunk file is one encoded chunk.

An encoded chunk is ``bytes`` (little-endian) -> ``zstd`` -> optionally ``crc32c`` (4 bytes,
little-endian, of what precedes them). Checksums are checked on every read; a mismatch, a
truncated file or undecodable bytes raise :class:`srf.errors.StoreError` naming the array and
the chunk. :meth:`ChunkReader.open` returns None for any other layout (another codec, a
transposition, a remote store), and callers go through zarr instead. Tests compare every read
with zarr's.

Callers gather a batch's frames (:meth:`ChunkReader.frame`) and decompress them together on
zstd's own threads (:func:`decompress_many`).

Writes (:func:`write_outer_chunk`) produce the same files for the same layouts: zarr's array API
spends about 0.3 ms of bookkeeping per inner chunk there too, 40 % of a demo acquisition. Inner
chunks that hold only the fill value are left out (marked in the index) as zarr leaves them out,
except in a chunk file that holds nothing else (zarr's ``write_empty_chunks``, which srf sets
for such views so that every view's file exists). The file is written beside its place and
renamed into it.
"""

from __future__ import annotations

import json
import operator
import os
import threading
from collections import OrderedDict
from pathlib import Path

import crc32c as _crc
import numpy as np
import zstandard

from srf.errors import StoreError

__all__ = ["ChunkReader", "write_outer_chunk"]

_EMPTY_INT = 2**64 - 1  # index entry of an inner chunk never written
_UNSEEN = object()
# one decompressor per thread (they are not thread-safe); python-zstandard's costs ~0.3 us per
# call against numcodecs' ~19 us, which dominated reading the small per-tile arrays
_LOCAL = threading.local()


def _decompressor() -> "zstandard.ZstdDecompressor":
    d = getattr(_LOCAL, "zstd", None)
    if d is None:
        d = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return d


def _inner_codecs(codecs: list) -> bool | None:
    """True / False: the codec list is bytes(little) -> zstd -> [crc32c] with / without a
    checksum; None: anything else."""
    names = [c.get("name") for c in codecs]
    if names not in (["bytes", "zstd"], ["bytes", "zstd", "crc32c"]):
        return None
    endian = (codecs[0].get("configuration") or {}).get("endian", "little")
    if endian != "little":
        return None
    return len(names) == 3


class ChunkReader:
    """Reads whole (inner) chunks of one local zarr v3 array by their grid coordinates.

    shape: the array's shape; chunk: the shape of the chunks it reads (the inner chunks of a
    sharded array); dtype; fill: the fill value. ``keep`` > 0 keeps that many decoded chunks
    (LRU), for arrays whose one chunk serves many reads (a view's coverage mask).
    """

    def __init__(self, path: Path, meta: dict, *, keep: int = 0, label: str | None = None):
        self.path = path
        self.label = label or path.name
        self.shape = tuple(int(s) for s in meta["shape"])
        self.dtype = np.dtype(meta["data_type"]).newbyteorder("<")
        outer = tuple(int(s) for s in meta["chunk_grid"]["configuration"]["chunk_shape"])
        enc = meta["chunk_key_encoding"]
        self._sep = (enc.get("configuration") or {}).get("separator", "/")
        codecs = meta["codecs"]
        if codecs[0]["name"] == "sharding_indexed":
            cfg = codecs[0]["configuration"]
            self.chunk = tuple(int(s) for s in cfg["chunk_shape"])
            self._crc = _inner_codecs(cfg["codecs"])
            self._per_shard = tuple(o // c for o, c in zip(outer, self.chunk))
            self._index_at_end = cfg.get("index_location", "end") == "end"
        else:
            self.chunk = outer
            self._crc = _inner_codecs(codecs)
            self._per_shard = None
        self._outer = outer
        self._chunk_bytes = int(np.prod(self.chunk)) * self.dtype.itemsize
        fill = meta.get("fill_value", 0)
        self.fill = np.array(fill if fill is not None else 0, self.dtype)
        self._keep = int(keep)
        self._decoded: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        # open descriptors and shard records (size, index) by outer chunk (see _shard)
        self._fds: dict = {}
        self._shards: dict = {}
        self._max_fds = _fd_cap()
        self._prefix = str(path / "c")

    def __del__(self):
        try:
            self.close()
        except Exception:  # at interpreter shutdown, module globals may already be gone
            pass

    def close(self) -> None:
        """Close the reader's open files (it reopens them when read again)."""
        fds, self._fds, self._shards = getattr(self, "_fds", {}), {}, {}
        for fd in fds.values():
            try:
                os.close(fd)
            except OSError:
                pass

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, array_dir: str | os.PathLike, *, keep: int = 0, label: str | None = None) -> "ChunkReader | None":
        """A reader for the array stored at ``array_dir``, or None when its layout is not one
        this module reads (the caller then uses zarr). label: the array's name in errors
        (default: the folder's name)."""
        path = Path(array_dir)
        try:
            meta = json.loads((path / "zarr.json").read_text())
        except (OSError, ValueError):
            return None
        try:
            if meta.get("zarr_format") != 3 or meta.get("node_type") != "array":
                return None
            if meta["chunk_grid"]["name"] != "regular" or meta.get("storage_transformers"):
                return None
            if meta["chunk_key_encoding"]["name"] != "default":
                return None
            codecs = meta["codecs"]
            if codecs[0]["name"] == "sharding_indexed":
                cfg = codecs[0]["configuration"]
                index = [c.get("name") for c in cfg.get("index_codecs", [])]
                if len(codecs) != 1 or index != ["bytes", "crc32c"] or _inner_codecs(cfg["codecs"]) is None:
                    return None
                if cfg.get("index_location", "end") not in ("start", "end"):
                    return None
                outer = meta["chunk_grid"]["configuration"]["chunk_shape"]
                if any(o % c for o, c in zip(outer, cfg["chunk_shape"])):
                    return None
            elif _inner_codecs(codecs) is None:
                return None
            np.dtype(meta["data_type"])
            return cls(path, meta, keep=keep, label=label)
        except (KeyError, TypeError, IndexError, ValueError):
            return None

    # ------------------------------------------------------------------ reading
    def _file(self, outer: tuple[int, ...]) -> str:
        return self._prefix + self._sep + self._sep.join([str(i) for i in outer])

    def _fail(self, coords, why: str) -> StoreError:
        return StoreError(f"corrupted chunk in '{self.label}' at {list(coords)}: {why}")

    def _shard(self, outer: tuple[int, ...], coords):
        """The record of the chunk file at ``outer``, cached: (descriptor or None, size, index
        as an (n, 2) array of (offset, nbytes) or None when unsharded), or None when it does not exist.
        Descriptors stay open until :meth:`close` (so no thread can read a closed or reused
        one); beyond the cap a record keeps no descriptor and reads reopen the file."""
        rec = self._shards.get(outer, _UNSEEN)
        if rec is not _UNSEEN:
            return rec
        try:
            fd = os.open(self._file(outer), os.O_RDONLY)
        except FileNotFoundError:
            self._shards[outer] = None
            return None
        except OSError as e:
            raise StoreError(f"cannot read '{self.label}' at {list(coords)}: {e}") from None
        try:
            size = os.fstat(fd).st_size
            index = None
            if self._per_shard is not None:
                n = int(np.prod(self._per_shard))
                nb = 16 * n + 4
                if size < nb:
                    raise self._fail(coords, "shard shorter than its index")
                raw = os.pread(fd, nb, size - nb if self._index_at_end else 0)
                if len(raw) != nb or _crc.crc32c(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
                    raise self._fail(coords, "shard index checksum mismatch")
                index = np.frombuffer(raw[:-4], "<u8").reshape(n, 2)
        except BaseException:
            os.close(fd)
            raise
        with self._lock:
            keep = len(self._fds) < self._max_fds and outer not in self._shards
            if keep:
                self._fds[outer] = fd
            rec = (fd if keep else None, size, index)
            self._shards[outer] = rec
        if not keep:
            os.close(fd)
        return rec

    def _checked(self, raw: bytes, coords) -> bytes:
        """The zstd frame of an encoded chunk, its crc32c checked and stripped."""
        if self._crc:
            if len(raw) < 4 or _crc.crc32c(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
                raise self._fail(coords, "checksum mismatch")
            raw = raw[:-4]
        return raw

    def _decode(self, frame: bytes, coords) -> np.ndarray:
        nbytes = self._chunk_bytes
        try:
            buf = _decompressor().decompress(frame, max_output_size=nbytes)
        except zstandard.ZstdError as e:
            raise self._fail(coords, f"zstd: {e}") from None
        return self.array(buf, coords)

    def array(self, buf, coords) -> np.ndarray:
        """A decompressed chunk ``buf`` (bytes-like) as the chunk's array (read-only)."""
        if len(buf) != self._chunk_bytes:
            raise self._fail(coords, f"decoded {len(buf)} bytes, expected {self._chunk_bytes}")
        return np.frombuffer(buf, self.dtype).reshape(self.chunk)

    def read(self, coords) -> np.ndarray:
        """The chunk at grid coordinates ``coords`` (one per dimension, in units of
        :attr:`chunk`), read-only; the fill value where it was never written."""
        coords = tuple(int(c) for c in coords)
        if self._keep:
            with self._lock:
                hit = self._decoded.get(coords)
                if hit is not None:
                    self._decoded.move_to_end(coords)
                    return hit
        frame = self.frame(coords)
        out = self._filled() if frame is None else self._decode(frame, coords)
        if self._keep:
            with self._lock:
                self._decoded[coords] = out
                while len(self._decoded) > self._keep:
                    self._decoded.popitem(last=False)
        return out

    def frame(self, coords) -> bytes | None:
        """The zstd frame of the chunk at ``coords`` (checksum checked), None where it was never
        written; decompress it (several at once: :func:`decompress_many`) and pass it to
        :meth:`array`."""
        per = self._per_shard
        if per is None:
            outer, inner = tuple(coords), None
        else:
            outer = tuple(map(operator.floordiv, coords, per))
            inner = 0
            for c, p in zip(coords, per):  # C-order index of the inner chunk
                inner = inner * p + c % p
        rec = self._shard(outer, coords)
        if rec is None:
            return None
        fd, size, index = rec
        if inner is None:
            off, nb = 0, size
        else:
            off, nb = int(index[inner, 0]), int(index[inner, 1])
            if off == _EMPTY_INT and nb == _EMPTY_INT:
                return None
            if off + nb > size:
                raise self._fail(coords, "inner chunk beyond the end of its shard")
        if fd is None:
            fd = os.open(self._file(outer), os.O_RDONLY)
            try:
                raw = os.pread(fd, nb, off)
            finally:
                os.close(fd)
        else:
            raw = os.pread(fd, nb, off)
        if len(raw) != nb:
            raise self._fail(coords, "shard shorter than its index says")
        return self._checked(raw, coords)

    def filled(self) -> np.ndarray:
        """A chunk of the fill value (read-only, shared)."""
        return self._filled()

    def _filled(self) -> np.ndarray:
        out = getattr(self, "_fill_chunk", None)
        if out is None:
            out = np.full(self.chunk, self.fill, self.dtype)
            out.flags.writeable = False
            self._fill_chunk = out
        return out


def outer_grid(reader: "ChunkReader") -> tuple[list[int], list[int], tuple[int, ...]]:
    """(inner chunks per axis, outer chunks (files) per axis, inner chunks per outer chunk)."""
    per = reader._per_shard or (1,) * len(reader.shape)
    grid = [-(-s // c) for s, c in zip(reader.shape, reader.chunk)]
    return grid, [-(-g // p) for g, p in zip(grid, per)], tuple(per)


def check_file(reader: "ChunkReader", outer) -> None:
    """StoreError unless the chunk file at outer chunk ``outer`` is intact as far as its layout
    says without decoding: a shard's index (its crc32c) and every inner chunk inside the file.
    A missing file passes (callers decide whether it must exist)."""
    outer = tuple(int(o) for o in outer)
    rec = reader._shard(outer, outer)
    if rec is None or rec[2] is None:
        return
    _, size, index = rec
    ok = ~((index[:, 0] == _EMPTY_INT) & (index[:, 1] == _EMPTY_INT))
    if ok.any() and int((index[ok, 0] + index[ok, 1]).max()) > size:
        raise reader._fail(outer, "inner chunk beyond the end of its shard")


def blocks(reader: "ChunkReader"):
    """Every chunk of the array behind ``reader``, decoded (checksums checked), one chunk file
    at a time: yields (outer coordinates, [(inner index, array), ...] of the inner chunks
    written, number of inner chunks inside the array that were never written). A chunk file's
    frames are decompressed together on zstd's threads."""
    grid, og, per = outer_grid(reader)
    n_inner = int(np.prod(per))
    for outer in np.ndindex(*og):
        rec = reader._shard(tuple(outer), outer)
        inside = 1  # inner chunks of this outer chunk that lie inside the array's chunk grid
        for g, p_, o in zip(grid, per, outer):
            inside *= min(p_, g - o * p_)
        frames, which = [], []
        if rec is not None:
            fd, size, index = rec
            if fd is None:
                with open(reader._file(tuple(outer)), "rb") as f:
                    blob = f.read()
            else:
                blob = os.pread(fd, size, 0)
            if index is None:
                frames, which = [reader._checked(blob, outer)], [0]
            else:
                check_file(reader, outer)
                for i in np.flatnonzero(~((index[:, 0] == _EMPTY_INT) & (index[:, 1] == _EMPTY_INT))):
                    o, nb = int(index[i, 0]), int(index[i, 1])
                    frames.append(reader._checked(blob[o:o + nb], outer))
                    which.append(int(i))
        try:
            bufs = decompress_many(frames, [reader._chunk_bytes] * len(frames), os.cpu_count() or 1)
            arrays = [reader.array(b, outer) for b in bufs]
        except zstandard.ZstdError:
            arrays = [reader._decode(f, outer) for f in frames]  # names the bad chunk
        yield tuple(outer), list(zip(which, arrays)), max(0, min(inside, n_inner) - len(arrays))


def array_max(reader: "ChunkReader"):
    """The largest value of the whole array behind ``reader`` (the fill value counts where a
    chunk was never written): every chunk file read once, its frames decompressed together.
    About 0.3 s for the doll preset's ranks (432 shards of 256 inner chunks), where zarr's
    array API takes 18 s."""
    best = None
    for _outer, arrays, unwritten in blocks(reader):
        for _, a in arrays:
            m = a.max()
            best = m if best is None else max(best, m)
        if unwritten:
            best = reader.fill[()] if best is None else max(best, reader.fill[()])
    return best


def decompress_many(frames: list, sizes: list[int], threads: int) -> list:
    """Decompress zstd frames (bytes-like) of known decompressed sizes on ``threads`` threads
    inside zstd (one Python call: the GIL is not held, unlike a pool of Python threads, which
    measured slower than one thread). Returns bytes-like buffers in order; raises
    zstandard.ZstdError if any frame is bad (callers then decode one by one to name it)."""
    if not frames:
        return []
    if threads <= 1 or len(frames) < 4:
        d = _decompressor()
        return [d.decompress(f, max_output_size=n) for f, n in zip(frames, sizes)]
    got = _decompressor().multi_decompress_to_buffer(
        frames, decompressed_sizes=np.asarray(sizes, "<u8").tobytes(), threads=int(threads))
    return [got[i] for i in range(len(frames))]


def _fd_cap() -> int:
    """Files one reader keeps open: a sixteenth of the process's descriptor limit, at most 512."""
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    except (ImportError, OSError, ValueError):
        soft = 1024
    if soft == getattr(__import__("resource"), "RLIM_INFINITY", -1) or soft <= 0:
        soft = 8192
    return max(4, min(512, soft // 16))


def _compressor(level: int) -> "zstandard.ZstdCompressor":
    c = getattr(_LOCAL, "c", None)
    if c is None or _LOCAL.c_level != level:
        c = _LOCAL.c = zstandard.ZstdCompressor(level=level)
        _LOCAL.c_level = level
    return c


def _encode_chunk(block: np.ndarray, level: int, crc: bool) -> bytes:
    frame = _compressor(level).compress(np.ascontiguousarray(block).tobytes())
    return frame + _crc.crc32c(frame).to_bytes(4, "little") if crc else frame


def write_outer_chunk(array_dir: str | os.PathLike, outer: tuple[int, ...], data: np.ndarray) -> bool:
    """Write the chunk file of the outer chunk at grid coordinates ``outer`` of the local zarr v3
    array at ``array_dir``, holding ``data`` (that chunk's region of the array, shape the outer
    chunk's clipped at the array's edge), in the array's own layout. False (nothing written)
    for a layout :class:`ChunkReader` does not read or a zstd codec it cannot match; the caller
    then writes through zarr."""
    r = ChunkReader.open(array_dir)
    if r is None:
        return False
    meta = json.loads((Path(array_dir) / "zarr.json").read_text())
    codecs = meta["codecs"]
    inner = codecs[0]["configuration"]["codecs"] if codecs[0]["name"] == "sharding_indexed" else codecs
    zs = [c for c in inner if c.get("name") == "zstd"]
    if len(zs) != 1 or (zs[0].get("configuration") or {}).get("checksum"):
        return False
    level = int((zs[0].get("configuration") or {}).get("level", 0))
    outer = tuple(int(o) for o in outer)
    lo = [o * c for o, c in zip(outer, r._outer)]
    want = tuple(min(c, s - l) for c, s, l in zip(r._outer, r.shape, lo))
    data = np.asarray(data, r.dtype)
    if data.shape != want:
        raise ValueError(f"outer chunk {list(outer)} of {r.label} has shape {want}, got {data.shape}")

    def block(idx):
        sl = tuple(slice(i * c, min((i + 1) * c, w)) for i, c, w in zip(idx, r.chunk, want))
        b = data[sl]
        if b.shape != r.chunk:  # a partial chunk at the array's edge, filled
            full = np.full(r.chunk, r.fill, r.dtype)
            full[tuple(slice(0, x) for x in b.shape)] = b
            b = full
        return b

    if r._per_shard is None:
        blob = _encode_chunk(block((0,) * len(want)), level, r._crc)
    else:
        n = int(np.prod(r._per_shard))
        index = np.full((n, 2), _EMPTY_INT, "<u8")
        frames, off = [], 0
        any_data = bool(np.any(data != r.fill))
        for i, idx in enumerate(np.ndindex(*r._per_shard)):
            if any(a * c >= w for a, c, w in zip(idx, r.chunk, want)):
                continue  # outside the array
            b = block(idx)
            if any_data and not np.any(b != r.fill):
                continue  # left out, as zarr leaves out a chunk of fill values
            f = _encode_chunk(b, level, r._crc)
            index[i] = (off, len(f))
            frames.append(f)
            off += len(f)
        ib = index.tobytes()
        tail = ib + _crc.crc32c(ib).to_bytes(4, "little")
        if r._index_at_end:
            blob = b"".join(frames) + tail
        else:
            index[index[:, 0] != _EMPTY_INT, 0] += len(tail)
            ib = index.tobytes()
            blob = ib + _crc.crc32c(ib).to_bytes(4, "little") + b"".join(frames)
    path = Path(r._file(outer))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(blob)
    os.replace(tmp, path)
    return True
