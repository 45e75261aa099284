"""The SRF store: one zarr v3 group holding a whole surface reflectance field (design §4).

Layout (V views, L lights, H x W images, T pixel tile, K code components, N surfels)::

    attrs   srf_format, created_by, created, scene, preset, settings, bounds, stages, provenance
    rig/K (V,3,3) f8   rig/R (V,3,3) f8   rig/t (V,3) f8   rig/size (V,2) i4 (width, height)
    rig/light_dir (V,L,3) f8   rig/light_rgb (V,L,3) f8
    masks   (V,H,W) f2                       coverage in [0,1], one chunk per view
    images  (V,L,H,W,3) f2                   optional raw reflectance; chunk (1,L,T,T,3), shard a view
    codes/coef  (V,H,W,3,K) i1               per-(pixel, color component) coefficients;
                                             chunk (1,T,T,3,K), shard a view
    codes/basis (V,H/t,W/t,K,L) i1           per codec tile t: basis rows over lights
    codes/scale (V,H/t,W/t,3,K) f4           per codec tile: row scales
    codes/color (V,H/t,W/t,3,3) f2           per codec tile: color rotation
    codes/rank, codes/wide (V,H/t,W/t,3) u1  per codec tile: rows used, rows with 8-bit coefficients
    codes/psnr_db, codes/raw_bytes, codes/code_bytes (V,)    per-view codec statistics
    progress/acquired (V,) u1                1 once every array of that view is written
    impostor/p0 u0 v0 r0 (N,3) f4   impostor/vis (N, ceil(V/8)) u1   impostor/vis_own (optional, as vis)
    impostor/hull_vertices (Nv,3) f4   impostor/hull_faces (F,3) i4

Every chunk is zstd-compressed and carries a crc32c checksum, so corruption is detected on read.
``attrs["stages"]`` records which stages are complete; opening validates the format version, the
arrays each complete stage promises, their shapes and dtypes, and raises :class:`StoreError`
naming the first problem.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from srf import __version__, integrity
from srf.errors import InputError, StoreError, summary
from srf.rig import Rig

SRF_FORMAT = 1

_COMPRESSORS = (ZstdCodec(level=3), Crc32cCodec())

RIG_ARRAYS = ("K", "R", "t", "size", "light_dir", "light_rgb")
IMPOSTOR_ARRAYS = ("p0", "u0", "v0", "r0", "vis", "hull_vertices", "hull_faces", "vis_own")  # vis_own optional
CODE_STATS = ("psnr_db", "raw_bytes", "code_bytes")


def is_url(path: str | os.PathLike) -> bool:
    return "://" in str(path)


def dir_bytes(path: str | os.PathLike) -> int:
    """Total size in bytes of the files below ``path`` (0 for URLs)."""
    if is_url(path):
        return 0
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total


class SrfStore:
    """A handle on an SRF store. Construct with :meth:`create` or :meth:`open`.

    Thin facade: it validates, caches the rig, and delegates array access to zarr.
    """

    def __init__(self, path: str | os.PathLike, group: zarr.Group, writable: bool):
        self.path = str(path)
        self.group = group
        self.writable = writable
        self._rig: Rig | None = None

    # ---------------------------------------------------------------- creation / opening
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        rig: Rig,
        *,
        scene: dict[str, Any],
        preset: str | None,
        settings: dict[str, Any],
        keep_raw: bool,
        tile: int,
    ) -> "SrfStore":
        """Create an empty store for ``rig`` at ``path`` (which must not exist)."""
        if Path(path).exists():
            raise StoreError(f"{path} already exists")
        W, H = rig.width, rig.height
        if H % tile or W % tile:
            raise StoreError(f"image size {W}x{H} is not a multiple of the tile size {tile}")
        with zarr.config.set(integrity.WRITE_EMPTY):
            return cls._create(path, rig, scene=scene, preset=preset, settings=settings,
                               keep_raw=keep_raw, tile=tile)

    @classmethod
    def _create(cls, path, rig: Rig, *, scene, preset, settings, keep_raw: bool, tile: int) -> "SrfStore":
        V, L, W, H = rig.n_views, rig.n_lights, rig.width, rig.height
        g = zarr.open_group(str(path), mode="w-")
        g.attrs.update(
            {
                "srf_format": SRF_FORMAT,
                "created_by": f"srf {__version__}",
                "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                "scene": scene,
                "preset": preset,
                "settings": {**settings, "tile": tile, "keep_raw": keep_raw},
                "bounds": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]],
                "stages": {},
                "provenance": "virtual light stage" if scene.get("builtin") or scene.get("mesh") else "imported",
            }
        )
        rg = g.create_group("rig")
        for name in RIG_ARRAYS + (("light_pos",) if rig.near else ()):
            a = getattr(rig, name)
            arr = rg.create_array(name, shape=a.shape, dtype=a.dtype, chunks=a.shape,
                                  compressors=_COMPRESSORS)
            arr[...] = a
        rg.attrs.update({"name": rig.name, "meta": rig.meta})
        g.create_array("masks", shape=(V, H, W), dtype="f2", chunks=(1, H, W),
                       compressors=_COMPRESSORS, fill_value=0)
        if keep_raw:
            g.create_array("images", shape=(V, L, H, W, 3), dtype="f2",
                           chunks=(1, L, tile, tile, 3), shards=(1, L, H, W, 3),
                           compressors=_COMPRESSORS, fill_value=0)
        pg = g.create_group("progress")
        pg.create_array("acquired", shape=(V,), dtype="u1", chunks=(V,), fill_value=0,
                        compressors=_COMPRESSORS)
        return cls(path, g, writable=True)

    @classmethod
    def open(cls, path: str | os.PathLike, mode: str = "r",
             require: tuple[str, ...] = ("acquire",)) -> "SrfStore":
        """Open and validate a store. ``require`` names the stages that must be complete."""
        spath = str(path)
        if not is_url(spath):
            p = Path(spath)
            if not p.exists():
                raise StoreError(f"{spath}: no such store")
            if not (p / "zarr.json").is_file():
                raise StoreError(f"{spath} is not an SRF store (no zarr.json)")
        try:
            g = zarr.open_group(spath, mode=mode)
        except Exception as e:  # zarr raises many types for a foreign or broken group
            raise StoreError(f"{spath} is not an SRF store ({type(e).__name__}: {e})") from None
        store = cls(spath, g, writable=(mode != "r"))
        store.validate(require=require)
        return store

    # ---------------------------------------------------------------- validation
    def validate(self, require: tuple[str, ...] = ("acquire",)) -> None:
        """Check format, arrays, shapes and dtypes; raise StoreError naming what is wrong."""
        a = self.group.attrs
        fmt = a.get("srf_format")
        if fmt is None:
            raise StoreError(f"{self.path} is not an SRF store (no srf_format attribute)")
        if type(fmt) is not int or fmt != SRF_FORMAT:  # True == 1, but is no format
            raise StoreError(
                f"{self.path}: unsupported srf_format {fmt!r} (this srf reads format {SRF_FORMAT})"
            )
        for name in RIG_ARRAYS:
            self._require_array(f"rig/{name}")
        try:
            rig = self.rig
        except Exception as e:
            raise StoreError(f"{self.path}: invalid rig: {e}") from None
        V, L, H, W = rig.n_views, rig.n_lights, rig.height, rig.width
        integrity.check_attrs(self.path, dict(a), V, H, W)
        self._check("masks", (V, H, W), ("float16",))
        self._check("progress/acquired", (V,), ("uint8",))
        if self.has("images"):
            self._check("images", (V, L, H, W, 3), ("float16",))
        stages = a.get("stages", {})
        if stages.get("acquire", {}).get("complete") and not self.views_done().all():
            missing = int(np.argmin(self.views_done()))
            raise StoreError(f"{self.path}: the acquisition is marked complete, but view {missing} "
                             "is not flagged as written (progress/acquired)")
        if stages.get("codes", {}).get("complete"):
            self._validate_codes(V, L, H, W)
        if stages.get("impostor", {}).get("complete"):
            n = self._require_array("impostor/p0").shape[0]
            if n == 0:
                raise StoreError(f"{self.path}: the impostor has no surfels (the masks carve "
                                 "nothing: rebuild with `srf build --force`, or check the cameras)")
            for name in ("p0", "u0", "v0", "r0"):
                self._check(f"impostor/{name}", (n, 3), ("float32",))
            self._check("impostor/vis", (n, (V + 7) // 8), ("uint8",))
            if self.has("impostor/vis_own"):
                self._check("impostor/vis_own", (n, (V + 7) // 8), ("uint8",))
            for name, dt in (("hull_vertices", "float32"), ("hull_faces", "int32")):
                shape = self._require_array(f"impostor/{name}").shape
                self._check(f"impostor/{name}", (shape[0] if shape else 0, 3), (dt,))
            integrity.check_impostor_attrs(self.path, dict(self._require_group("impostor").attrs))
            self.hull()  # small: its face indices and vertices are checked here, once
        if not is_url(self.path):
            problem = integrity.missing_chunks(self.path, self._written())
            if problem:
                raise StoreError(f"{self.path}: {problem}")
        for st in require:
            if not stages.get(st, {}).get("complete"):
                if st == "acquire":
                    done = int(np.count_nonzero(self.read("progress/acquired")))
                    raise StoreError(
                        f"{self.path}: incomplete store, acquisition finished {done}/{V} views "
                        "(rerun the same `srf acquire` command to resume)"
                    )
                raise StoreError(f"{self.path}: stage '{st}' is not complete (run `srf build`)")

    def _validate_codes(self, V: int, L: int, H: int, W: int) -> None:
        from srf.codec import CODE_ARRAYS, LAYOUT

        cg = self._require_array("codes/coef")
        layout = self._require_group("codes").attrs.get("layout")
        if layout != LAYOUT:
            raise StoreError(f"{self.path}: codes have layout {layout!r}, this srf reads {LAYOUT!r}")
        K = int(cg.shape[-1])
        if cg.ndim != 5:
            raise StoreError(f"{self.path}: array 'codes/coef' has shape {tuple(cg.shape)}, expected (V, H, W, 3, K)")
        integrity.check_codes_attrs(self.path, dict(self.group["codes"].attrs), self.tile, K)
        t = int(self.group["codes"].attrs["tile"])
        nty, ntx = -(-H // t), -(-W // t)
        shapes = {
            "coef": ((V, H, W, 3, K), ("int8",)),
            "basis": ((V, nty, ntx, K, L), ("int8",)),
            "scale": ((V, nty, ntx, 3, K), ("float32",)),
            "color": ((V, nty, ntx, 3, 3), ("float16",)),
            "rank": ((V, nty, ntx, 3), ("uint8",)),
            "wide": ((V, nty, ntx, 3), ("uint8",)),
        }
        for name in CODE_ARRAYS:
            shape, dts = shapes[name]
            self._check(f"codes/{name}", shape, dts)
        for name in CODE_STATS:
            self._check(f"codes/{name}", (V,), None)
        rec = (self.stage("codes") or {}).get("max_rank")
        if rec is not None and rec > min(K, L):
            raise StoreError(f"{self.path}: the codes stage records a largest rank of {rec}, "
                             f"beyond the {min(K, L)} basis rows a tile can use")

    def _written(self) -> list[tuple[str, Any, np.ndarray | None]]:
        """(name, array, views) of every array whose chunk files the store says were written:
        views None = all chunks (see :func:`srf.integrity.missing_chunks`)."""
        stages = self.group.attrs.get("stages", {})
        done = np.flatnonzero(self.views_done())
        out: list = [(f"rig/{n}", self.group[f"rig/{n}"], None) for n in RIG_ARRAYS]
        if done.size:
            out.append(("progress/acquired", self.group["progress/acquired"], None))
            out.append(("masks", self.group["masks"], done))
            if self.has("images"):
                out.append(("images", self.group["images"], done))
            if self.has("noise"):
                out.append(("noise", self.group["noise"], done))
        if self.has("codes/coef"):
            from srf.codec import CODE_ARRAYS

            if stages.get("codes", {}).get("complete"):
                coded = np.arange(self.n_views)
            else:  # views coded by a build, and by an acquisition that encodes as it goes
                coded = set(int(v) for v in self.group.attrs.get("codes_done", []))
                if self.settings.get("encode"):
                    coded |= set(done.tolist())
                coded = np.array(sorted(coded), np.int64)
            if coded.size:
                out += [(f"codes/{n}", self.group[f"codes/{n}"], coded) for n in CODE_ARRAYS]
                out += [(f"codes/{n}", self.group[f"codes/{n}"], None) for n in CODE_STATS]
        if stages.get("impostor", {}).get("complete"):
            out += [(f"impostor/{n}", self.group[f"impostor/{n}"], None) for n in IMPOSTOR_ARRAYS
                    if n != "vis_own" or self.has("impostor/vis_own")]
        return out

    def _member(self, name: str, kind: type, what: str):
        """The group's member ``name``, which must be a ``kind`` (zarr.Group or zarr.Array)."""
        try:
            m = self.group[name]
        except KeyError:
            raise StoreError(f"{self.path}: missing {what} '{name}'") from None
        except Exception as e:  # zarr raises many kinds for malformed metadata
            raise StoreError(f"{self.path}: cannot read {what} '{name}' ({summary(e, 120)})") from None
        if not isinstance(m, kind):
            raise StoreError(f"{self.path}: '{name}' is not {'an' if what == 'array' else 'a'} {what}")
        return m

    def _require_group(self, name: str):
        return self._member(name, zarr.Group, "group")

    def _require_array(self, name: str):
        arr = self._member(name, zarr.Array, "array")
        integrity.check_codecs(self.path, name, arr)
        return arr

    def _check(self, name: str, shape: tuple[int, ...], dtypes: tuple[str, ...] | None) -> None:
        arr = self._require_array(name)
        if tuple(arr.shape) != tuple(shape):
            raise StoreError(f"{self.path}: array '{name}' has shape {tuple(arr.shape)}, expected {tuple(shape)}")
        if dtypes is not None and str(arr.dtype) not in dtypes:
            raise StoreError(f"{self.path}: array '{name}' has dtype {arr.dtype}, expected {' or '.join(dtypes)}")

    def read(self, name: str, sel=Ellipsis) -> np.ndarray:
        """``array[sel]`` of the store's array ``name`` as NumPy; a chunk that fails its checksum
        or does not decode is a StoreError naming the array (zarr raises many kinds)."""
        try:
            return np.asarray(self.group[name][sel])
        except (StoreError, KeyboardInterrupt):
            raise
        except Exception as e:
            raise StoreError(f"{self.path}: cannot read '{name}' ({summary(e)})") from None

    def read_view(self, name: str, v: int) -> np.ndarray:
        """``array[v]`` of an array whose first axis is the view (chunks of one view each), read
        directly from its shards where the layout allows (:mod:`srf.shardio`: about 4 times
        faster than zarr for a view's codes), else through zarr. Same values and errors as
        :meth:`read`."""
        from srf import shardio

        r = None if is_url(self.path) else shardio.ChunkReader.open(Path(self.path) / name, label=name)
        if r is None or r.chunk[0] != 1 or not 0 <= int(v) < r.shape[0]:
            return self.read(name, v)
        try:
            shape, chunk = r.shape[1:], r.chunk[1:]
            out = np.empty(shape, r.dtype)
            for idx in np.ndindex(*(-(-s // c) for s, c in zip(shape, chunk))):
                sl = tuple(slice(i * c, min((i + 1) * c, s)) for i, c, s in zip(idx, chunk, shape))
                block = r.read((int(v), *idx))[0]
                out[sl] = block[tuple(slice(0, q.stop - q.start) for q in sl)]
            return out.astype(r.dtype.newbyteorder("="), copy=False)
        finally:
            r.close()

    def has(self, name: str) -> bool:
        """True when the store holds ``name``; StoreError when its metadata cannot be read."""
        try:
            self.group[name]
            return True
        except KeyError:
            return False
        except Exception as e:  # zarr raises many kinds for malformed metadata
            raise StoreError(f"{self.path}: cannot read '{name}' ({summary(e, 120)})") from None

    def check_writable(self) -> None:
        """StoreError unless this process may write everywhere in the (local) store: every
        folder writable, every file replaceable."""
        if is_url(self.path):
            return
        for root, _dirs, _files in os.walk(self.path):
            if not os.access(root, os.W_OK | os.X_OK):
                raise StoreError(f"{self.path}: the store is read-only ({root} is not writable)")

    def verify(self, progress=None) -> None:
        """Read every chunk of every array, so checksums are checked; StoreError on corruption."""
        names: list[str] = []

        def walk(g: zarr.Group, prefix: str) -> None:
            for k, v in g.members():
                full = f"{prefix}{k}"
                if isinstance(v, zarr.Group):
                    walk(v, full + "/")
                else:
                    names.append(full)

        walk(self.group, "")
        names.sort()  # codes/rank before codes/wide, whose check needs the ranks
        self._rank_hi = None
        from srf import shardio

        rank_blocks: dict = {}
        for name in names:
            r = None if is_url(self.path) else shardio.ChunkReader.open(Path(self.path) / name, label=name)
            if r is not None:  # srf's own layout: direct reads, ~20x faster than zarr's
                try:
                    n0 = r.shape[0] if r.shape else 1
                    for outer, arrays, _ in shardio.blocks(r):
                        s0 = outer[0] * r._outer[0] if r.shape else 0
                        for i, a in arrays:
                            if name == "codes/rank":
                                rank_blocks[(outer, i)] = a
                            # a rank chunk missing from its shard holds only zeros (the fill value)
                            self._check_values(name, a, s0, rank=rank_blocks.get((outer, i), np.zeros_like(a))
                                               if name == "codes/wide" else None)
                        if progress is not None:
                            progress(name, s0, n0)
                except StoreError as e:
                    msg = str(e)
                    raise StoreError(msg if msg.startswith(self.path) else f"{self.path}: {msg}") from None
                finally:
                    r.close()
                continue
            arr = self.group[name]
            n0 = arr.shape[0] if arr.ndim else 1
            step = max(1, arr.chunks[0] if arr.ndim else 1)
            for s in range(0, n0, step):
                try:
                    block = arr[s:s + step] if arr.ndim else arr[...]
                except Exception as e:
                    raise StoreError(f"{self.path}: corrupted chunk in '{name}' near index {s} "
                                     f"({summary(e).split(': ', 1)[-1]})") from None
                self._check_values(name, np.asarray(block), s)
                if progress is not None:
                    progress(name, s, n0)

    def _rank_limit(self) -> int:
        """The largest rank a codec tile may have: its slots, the lights, the codes stage's record."""
        if getattr(self, "_rank_hi", None) is None:
            K = int(self.group["codes/coef"].shape[-1])
            rec = (self.stage("codes") or {}).get("max_rank")
            self._rank_hi = min(K, self.n_lights, rec if rec is not None else K)
        return self._rank_hi

    def _check_values(self, name: str, block: np.ndarray, s: int, rank: np.ndarray | None = None) -> None:
        """The value checks of :meth:`verify` on a block of array ``name`` as read (from row s;
        ``rank``: the ranks of the same block, for codes/wide): what kernels index with within
        range, what they compute with finite (design §16)."""
        p = self.path
        if name in ("masks", "images"):
            hi = 1.0 if name == "masks" else np.inf
            integrity.check_finite(p, f"{name} near view {s}:", block.astype(np.float32), 0.0, hi, row="row")
        elif name in ("codes/scale", "codes/color"):
            integrity.check_finite(p, f"{name} near view {s}:", block.astype(np.float32), row="row")
        elif name == "codes/rank":
            integrity.check_finite(p, f"{name} near view {s}:", block, 0, self._rank_limit(), row="row")
        elif name == "codes/wide":
            if rank is None:
                rank = self.read("codes/rank", slice(s, s + len(block)))
            if np.any(block > rank):
                raise StoreError(f"{p}: codes/wide near view {s} holds more 8-bit rows than the rank")
        elif name in ("impostor/p0", "impostor/u0", "impostor/v0", "impostor/r0"):
            integrity.check_finite(p, f"{name} near surfel {s}:", block, row="row")

    # ---------------------------------------------------------------- attributes
    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    @property
    def settings(self) -> dict[str, Any]:
        return dict(self.group.attrs.get("settings", {}))

    @property
    def tile(self) -> int:
        return int(self.settings["tile"])

    @property
    def code_tile(self) -> int:
        """Side of the codec's tiles (divides the chunk tile)."""
        return int(self.group["codes"].attrs["tile"])

    def stage(self, name: str) -> dict[str, Any] | None:
        return self.group.attrs.get("stages", {}).get(name)

    def set_stage(self, name: str, info: dict[str, Any]) -> None:
        stages = dict(self.group.attrs.get("stages", {}))
        stages[name] = info
        self.group.attrs["stages"] = stages

    def clear_stage(self, name: str) -> None:
        stages = dict(self.group.attrs.get("stages", {}))
        stages.pop(name, None)
        self.group.attrs["stages"] = stages

    # ---------------------------------------------------------------- rig and shape
    @property
    def rig(self) -> Rig:
        if self._rig is None:
            rg = self.group["rig"]
            arrs = {n: self.read(f"rig/{n}") for n in RIG_ARRAYS}
            if self.has("rig/light_pos"):  # near point lights (srf.rig.Rig.light_pos)
                arrs["light_pos"] = self.read("rig/light_pos")
            self._rig = Rig(**arrs, name=str(rg.attrs.get("name", "custom")),
                            meta=dict(rg.attrs.get("meta", {})))
        return self._rig

    @property
    def n_views(self) -> int:
        return self.rig.n_views

    @property
    def n_lights(self) -> int:
        return self.rig.n_lights

    @property
    def height(self) -> int:
        return self.rig.height

    @property
    def width(self) -> int:
        return self.rig.width

    # ---------------------------------------------------------------- per-view data
    def views_done(self) -> np.ndarray:
        """(V,) bool: views whose arrays are completely written."""
        return self.read("progress/acquired") > 0

    def masks(self) -> np.ndarray:
        """(V, H, W) float32 coverage in [0, 1] (StoreError naming a view with other values)."""
        m = self.read("masks").astype(np.float32)
        integrity.check_finite(self.path, "masks (coverage)", m, 0.0, 1.0, row="of view")
        return m

    def noise(self, v: int) -> np.ndarray | None:
        """(H, W) float32 Monte Carlo noise energy per pixel of view v (the variance of each
        value summed over lights and channels; a path-traced capture), or None."""
        if not self.has("noise"):
            return None
        n = self.read("noise", v).astype(np.float32)
        integrity.check_finite(self.path, f"noise of view {v},", n, 0.0)
        return n

    def mask(self, v: int) -> np.ndarray:
        """(H, W) float32 coverage of view v, in [0, 1]."""
        m = self.read_view("masks", v).astype(np.float32)
        integrity.check_finite(self.path, f"masks (coverage) of view {v},", m, 0.0, 1.0)
        return m

    def images(self, v: int) -> np.ndarray:
        """(L, H, W, 3) float32 raw reflectance images of view v (only with keep_raw)."""
        if not self.has("images"):
            raise StoreError(f"{self.path}: store keeps no raw images (acquired without --keep-raw)")
        return self.read("images", v).astype(np.float32)

    def _ensure_code_arrays(self, code) -> None:
        from srf.codec import LAYOUT

        if self.has("codes/coef"):
            return
        V, T = self.n_views, self.tile
        t = int(code.tile)
        if T % t:
            raise StoreError(f"codec tile {t} does not divide the chunk tile {T}")
        cg = self.group.require_group("codes")
        for name, a in code.arrays().items():
            # every array is chunked by the same pixel tiles (T x T pixels; T/t codec tiles), so
            # one (view, tile) chunk of each holds everything needed to decode those pixels;
            # one shard per view keeps the file count sane
            side = T if name == "coef" else T // t
            chunks, shards = (1, side, side) + a.shape[2:], (1,) + a.shape
            cg.create_array(name, shape=(V,) + a.shape, dtype=a.dtype, chunks=chunks,
                            shards=shards, compressors=_COMPRESSORS, fill_value=0)
        for name, dt in (("psnr_db", "f4"), ("raw_bytes", "i8"), ("code_bytes", "i8")):
            cg.create_array(name, shape=(V,), dtype=dt, chunks=(V,), fill_value=0,
                            compressors=_COMPRESSORS)
        cg.attrs.update({"k_max": int(code.coef.shape[-1]), "tile": t, "layout": LAYOUT})

    def _put_view(self, name: str, v: int, a: np.ndarray) -> None:
        """Write view v of the view-chunked array ``name``. Its chunk file must exist once
        written (opening checks it): zarr skips a chunk that holds only the fill value, so a view
        that is all zero is written with empty chunks kept (any other view's shard is written
        anyway, its empty inner chunks marked in the index at no cost)."""
        from srf import shardio

        arr = self.group[name]
        chunks = tuple(arr.chunks) if not getattr(arr, "shards", None) else tuple(arr.shards)
        # one view is one chunk file: written directly (the same file zarr writes, 5x faster)
        if (not is_url(self.path) and chunks[0] == 1 and tuple(chunks[1:]) == tuple(arr.shape[1:])
                and shardio.write_outer_chunk(Path(self.path) / name, (int(v),) + (0,) * (arr.ndim - 1), np.asarray(a)[None])):
            return
        with zarr.config.set({"array.write_empty_chunks": not np.any(a)}):
            arr[v] = a

    def write_code(self, v: int, code) -> None:
        """Write one view's codec output (a :class:`srf.codec.ViewCode`)."""
        self._ensure_code_arrays(code)
        for name, a in code.arrays().items():
            self._put_view(f"codes/{name}", v, a)
        with zarr.config.set(integrity.WRITE_EMPTY):
            cg = self.group["codes"]
            cg["psnr_db"][v] = code.psnr_db
            cg["raw_bytes"][v] = code.raw_bytes
            cg["code_bytes"][v] = code.code_bytes

    def write_view(self, v: int, mask: np.ndarray, images: np.ndarray | None, code,
                   noise: np.ndarray | None = None) -> None:
        """Write every array of view v, then mark the view done (the flag is written last).
        ``noise`` (H, W): a path-traced view's Monte Carlo noise energy per pixel (array
        ``noise``, made with the first such view), the codec's floor when it is rebuilt."""
        self._put_view("masks", v, mask.astype(np.float16))
        if images is not None and self.has("images"):
            self._put_view("images", v, images.astype(np.float16))
        if noise is not None:
            if not self.has("noise"):
                with zarr.config.set(integrity.WRITE_EMPTY):
                    self.group.create_array("noise", shape=(self.n_views, self.rig.height, self.rig.width),
                                            dtype="f4", chunks=(1, self.rig.height, self.rig.width),
                                            compressors=_COMPRESSORS, fill_value=0)
            self._put_view("noise", v, np.asarray(noise, np.float32))
        if code is not None:
            self.write_code(v, code)
        with zarr.config.set(integrity.WRITE_EMPTY):
            self.group["progress/acquired"][v] = 1

    def code(self, v: int):
        """Read one view's code back as a :class:`srf.codec.ViewCode`."""
        from srf.codec import CODE_ARRAYS, ViewCode

        try:
            return ViewCode.from_arrays(
                {name: self.read_view(f"codes/{name}", v) for name in CODE_ARRAYS},
                tile=self.code_tile,
                psnr_db=float(self.read("codes/psnr_db", v)),
                raw_bytes=int(self.read("codes/raw_bytes", v)),
                code_bytes=int(self.read("codes/code_bytes", v)),
            )
        except InputError as e:
            raise StoreError(f"{self.path}: codes of view {v}: {str(e).removeprefix('codec: ')}") from None

    def max_rank(self) -> int:
        """The largest rank of any codec tile (``codes/rank``), 0 without codes: from the codes
        stage's record, else read (directly when the layout allows: a full zarr read of the
        ranks takes 18 s at the doll preset, the direct one 0.3 s)."""
        info = self.stage("codes") or {}
        if "max_rank" in info:
            return int(info["max_rank"])
        if not self.has("codes/rank"):
            return 0
        from srf import shardio

        r = None if is_url(self.path) else shardio.ChunkReader.open(Path(self.path) / "codes" / "rank",
                                                                     label="codes/rank")
        if r is not None:
            m = shardio.array_max(r)
            r.close()
            return int(m) if m is not None else 0
        return int(self.read("codes/rank").max(initial=0))

    def codec_stats(self) -> dict[str, float] | None:
        if not self.has("codes/psnr_db"):
            return None
        psnr = self.read("codes/psnr_db").astype(np.float64)
        raw = float(np.sum(self.read("codes/raw_bytes")))
        code = float(np.sum(self.read("codes/code_bytes")))
        disk = dir_bytes(os.path.join(self.path, "codes"))
        return {
            "codec_psnr_db": float(np.mean(psnr)),
            "codec_psnr_min_db": float(np.min(psnr)),
            "raw_object_bytes_f16": raw,
            "code_payload_bytes": code,
            "code_disk_bytes": float(disk),
            "compression_ratio": raw / code if code > 0 else float("nan"),
            "compression_ratio_disk": raw / disk if disk > 0 else float("nan"),
        }

    # ---------------------------------------------------------------- impostor
    def write_impostor(self, surfels, hull_vertices: np.ndarray, hull_faces: np.ndarray) -> None:
        """Write (replacing) the impostor arrays. The caller marks the stage complete after."""
        with zarr.config.set(integrity.WRITE_EMPTY):
            self._write_impostor(surfels, hull_vertices, hull_faces)

    def _write_impostor(self, surfels, hull_vertices: np.ndarray, hull_faces: np.ndarray) -> None:
        if self.has("impostor"):
            del self.group["impostor"]
        ig = self.group.create_group("impostor")
        arrays = {
            "p0": surfels.p0, "u0": surfels.u0, "v0": surfels.v0, "r0": surfels.r0,
            "vis": surfels.vis,
            "hull_vertices": np.asarray(hull_vertices, np.float32),
            "hull_faces": np.asarray(hull_faces, np.int32),
        }
        if getattr(surfels, "vis_own", None) is not None:
            arrays["vis_own"] = surfels.vis_own
        for name, a in arrays.items():
            a = np.ascontiguousarray(a)
            chunks = (min(len(a), 1 << 16),) + a.shape[1:] if len(a) else a.shape
            arr = ig.create_array(name, shape=a.shape, dtype=a.dtype, chunks=chunks,
                                  compressors=_COMPRESSORS)
            if a.size:
                arr[...] = a
        ig.attrs["spacing"] = float(surfels.spacing)

    def surfels(self):
        """The impostor's surfels (a :class:`srf.impostor.surfels.Surfels`)."""
        from srf.impostor.surfels import Surfels

        ig = self.group["impostor"]
        arrays = {name: self.read(f"impostor/{name}") for name in ("p0", "u0", "v0", "r0")}
        for name, a in arrays.items():
            # a NaN position or frame would move or blank splats without a word
            integrity.check_finite(self.path, f"impostor/{name}", a, row="surfel")
        for name in ("u0", "v0"):  # a zero tangent axis is a splat of no area
            n2 = np.einsum("ij,ij->i", arrays[name], arrays[name])
            if len(n2) and n2.min() <= 0:
                raise StoreError(f"{self.path}: impostor/{name} surfel {int(np.argmin(n2))} has a zero tangent axis")
        own = self.read("impostor/vis_own") if self.has("impostor/vis_own") else None
        return Surfels(**arrays, vis=self.read("impostor/vis"), spacing=float(ig.attrs["spacing"]), vis_own=own)

    def hull(self) -> tuple[np.ndarray, np.ndarray]:
        """The visual hull's mesh: vertices (Nv, 3) f4, finite; faces (F, 3) i4 into them."""
        hv, hf = self.read("impostor/hull_vertices"), self.read("impostor/hull_faces")
        integrity.check_finite(self.path, "impostor/hull_vertices", hv, row="vertex")
        integrity.check_finite(self.path, "impostor/hull_faces", hf, 0, len(hv) - 1, row="face")
        return hv, hf

    # ---------------------------------------------------------------- user scene
    def write_scene(self, scene) -> None:
        """Write (replacing) the group ``scene``: a user mesh's stage Scene, so that its ground
        truth (srf eval, srf export --truth) needs nothing but the store. Arrays: rest
        vertices, faces, face material and part ids, vertex tangents, and where the mesh has
        them uv, color, tangent_sign and the materials' 8-bit image maps ``maps/m{id}_{kind}``;
        the attributes hold the name, part names, materials and ``normals_carried``. The
        vertex normals are stored as the mesh had them (its own, not recomputed)."""
        with zarr.config.set(integrity.WRITE_EMPTY):
            if self.has("scene"):
                del self.group["scene"]
            sg = self.group.create_group("scene")
            arrays = {"vertices": scene.rest_vertices, "faces": scene.faces, "face_material": scene.face_material,
                      "face_part": scene.face_part, "vertex_normals": scene.vertex_normals,
                      "vertex_tangents": scene.vertex_tangents}
            mp = scene.maps
            maps_attrs = {}
            if mp is not None:
                arrays["tangent_sign"] = mp.tangent_sign.astype(np.int8)
                if mp.uv is not None:
                    arrays["uv"] = mp.uv
                if mp.color is not None:
                    arrays["color"] = mp.color
                for mid, mm in mp.materials.items():
                    maps_attrs[str(mid)] = {"normal_scale": float(mm.normal_scale),
                                            "kinds": [k for k, _ in mm.items()]}
                    for kind, img in mm.items():
                        arrays[f"maps/m{mid}_{kind}"] = img
            for name, a in arrays.items():
                a = np.ascontiguousarray(a)
                arr = sg.create_array(name, shape=a.shape, dtype=a.dtype, chunks=a.shape, compressors=_COMPRESSORS)
                if a.size:
                    arr[...] = a
            from dataclasses import asdict

            sg.attrs.update({"name": scene.name, "part_names": list(scene.part_names),
                             "normals_carried": bool(scene.normals_carried),
                             "materials": [asdict(m) for m in scene.materials], "maps": maps_attrs})

    def read_scene(self):
        """The user scene the store records (:meth:`write_scene`) as a stage Scene; StoreError
        when the store has none or it does not hold together."""
        from srf.capture.maps import MaterialMaps, SurfaceMaps
        from srf.capture.materials import Material
        from srf.capture.scenes import Scene
        from srf.errors import SceneError

        if not self.has("scene"):
            raise StoreError(f"{self.path}: the store records no scene mesh (group 'scene')")
        sg = self._require_group("scene")
        at = dict(sg.attrs)
        try:
            v = self.read("scene/vertices").astype(np.float64)
            f = self.read("scene/faces").astype(np.int32)
            mats = [Material(**{k: tuple(x) if isinstance(x, list) else x for k, x in m.items()})
                    for m in at["materials"]]
            maps = None
            if self.has("scene/tangent_sign"):
                mm = {}
                for mid, d in (at.get("maps") or {}).items():
                    m = MaterialMaps(normal_scale=float(d["normal_scale"]))
                    for kind in d["kinds"]:
                        setattr(m, kind, self.read(f"scene/maps/m{mid}_{kind}"))
                    mm[int(mid)] = m
                maps = SurfaceMaps(uv=self.read("scene/uv") if self.has("scene/uv") else None,
                                   color=self.read("scene/color") if self.has("scene/color") else None,
                                   tangent_sign=self.read("scene/tangent_sign").astype(np.float64), materials=mm)
            scene = Scene(name=str(at["name"]), vertices=v, rest_vertices=v.copy(), faces=f,
                          face_material=self.read("scene/face_material").astype(np.int32),
                          face_part=self.read("scene/face_part").astype(np.int32),
                          part_names=[str(x) for x in at["part_names"]], materials=mats,
                          vertex_normals=self.read("scene/vertex_normals").astype(np.float64),
                          vertex_tangents=self.read("scene/vertex_tangents").astype(np.float64), maps=maps,
                          normals_carried=bool(at.get("normals_carried", False)))
            scene.validate()
        except (KeyError, TypeError, ValueError, InputError, SceneError) as e:
            raise StoreError(f"{self.path}: the recorded scene mesh is invalid ({summary(e, 160)})") from None
        return scene

    @property
    def n_surfels(self) -> int:
        return int(self.group["impostor/p0"].shape[0]) if self.has("impostor/p0") else 0

    def store_bytes(self) -> int:
        return dir_bytes(self.path)


def partial_path(path: str | os.PathLike) -> Path:
    """The temporary sibling an acquisition writes into before it is renamed into place."""
    p = Path(path)
    return p.with_name(p.name + ".partial")


def commit(partial: Path, final: Path) -> None:
    """Atomically move a completed store into place (same file system: a rename)."""
    os.replace(partial, final)


def is_srf_store(path: str | os.PathLike) -> bool:
    """True when ``path`` is a directory holding an SRF store (complete or partial): a zarr
    group whose attributes carry ``srf_format``."""
    meta = Path(path) / "zarr.json"
    try:
        doc = json.loads(meta.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and "srf_format" in (doc.get("attributes") or {})


def remove(path: str | os.PathLike) -> None:
    """Delete the SRF store at ``path`` (nothing if there is none). Anything else there (a file,
    a directory srf did not write) is a StoreError and is left as it is: srf never deletes what
    it did not create."""
    p = Path(path)
    if not p.exists() and not p.is_symlink():
        return
    if p.is_symlink() or not p.is_dir() or not is_srf_store(p):
        raise StoreError(f"refusing to delete {p}: it is not an SRF store")
    shutil.rmtree(p)
