"""Direct chunk reads (srf.shardio) against zarr: the same arrays, corruption detected."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from srf import shardio
from srf.render import source as rsource
from srf.errors import StoreError
from srf.store import SrfStore

ARRAYS = ("codes/coef", "codes/basis", "codes/scale", "codes/color", "codes/rank", "codes/wide", "masks",
          "images")


def _grid(reader: shardio.ChunkReader):
    return [range(-(-s // c)) for s, c in zip(reader.shape, reader.chunk)]


@pytest.mark.parametrize("name", ARRAYS)
def test_every_chunk_equals_zarr(tiny_store, name):
    r = shardio.ChunkReader.open(tiny_store / name)
    assert r is not None, f"{name}: layout not read directly"
    z = zarr.open_array(str(tiny_store / name), mode="r")
    assert r.shape == z.shape and r.chunk == z.chunks
    full = np.asarray(z[...])
    n_fill = 0
    for coords in np.ndindex(*[len(g) for g in _grid(r)]):
        got = r.read(coords)
        assert not got.flags.writeable
        sl = tuple(slice(i * c, (i + 1) * c) for i, c in zip(coords, r.chunk))
        want = full[sl]
        # edge chunks are stored whole: compare the part inside the array
        np.testing.assert_array_equal(got[tuple(slice(0, s) for s in want.shape)], want)
        n_fill += not np.any(got)
    if name == "codes/coef":
        assert n_fill > 0  # background tiles: never-written inner chunks read as the fill value


def test_source_direct_equals_zarr(tiny_store):
    st = SrfStore.open(tiny_store, require=("codes",))
    direct, via_zarr = rsource.CodeChunkSource(st), rsource.CodeChunkSource(st, direct=False)
    assert direct.direct and not via_zarr.direct
    g = direct.geometry
    rng = np.random.default_rng(3)
    for n in (1, 7, g.n_chunks):
        ids = rng.choice(g.n_chunks, n, replace=False)
        a, b = direct.read_many(ids, reuse=True), via_zarr.read_many(ids)
        for f in ("coef", "basis", "scale", "color", "rank", "wide", "mask"):
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == y.dtype and x.shape == y.shape, f
            np.testing.assert_array_equal(x, y, err_msg=f)
        assert a.nbytes == b.nbytes


def test_reused_buffers_are_overwritten_not_shared(tiny_store):
    st = SrfStore.open(tiny_store, require=("codes",))
    src = rsource.CodeChunkSource(st)
    g = src.geometry
    m = st.masks().reshape(g.n_views, g.nty, g.tile, g.ntx, g.tile).max(axis=(2, 4)).reshape(-1)
    obj = np.flatnonzero(m > 0)
    first = src.read_many(obj[:3], reuse=True)
    kept = first.coef.copy()
    fresh = src.read_many(obj[:3])  # without reuse: its own arrays
    second = src.read_many(obj[3:6], reuse=True)
    assert np.shares_memory(first.coef, second.coef)  # the staging buffers
    assert not np.shares_memory(fresh.coef, second.coef)
    np.testing.assert_array_equal(fresh.coef, kept)


def _shard_of_first_written_inner_chunk(store: Path, name: str):
    """(shard file, offset, nbytes) of the first inner chunk actually written in ``name``."""
    r = shardio.ChunkReader.open(store / name)
    for f in sorted((store / name / "c").rglob("*")):
        if not f.is_file():
            continue
        b = f.read_bytes()
        n = int(np.prod(r._per_shard))
        idx = np.frombuffer(b[-(16 * n + 4):-4], "<u8").reshape(n, 2)
        ok = np.flatnonzero(idx[:, 0] != np.uint64(2**64 - 1))
        if len(ok):
            return f, int(idx[ok[0], 0]), int(idx[ok[0], 1])
    raise AssertionError("no written inner chunk")


def _read_all(store: Path):
    st = SrfStore.open(store, require=("codes",))
    src = rsource.CodeChunkSource(st)
    assert src.direct
    src.read_many(np.arange(src.geometry.n_chunks))


def test_corrupted_inner_chunk_is_a_store_error(store_copy):
    f, off, nb = _shard_of_first_written_inner_chunk(store_copy, "codes/coef")
    b = bytearray(f.read_bytes())
    b[off + nb // 2] ^= 0x5A
    f.write_bytes(bytes(b))
    with pytest.raises(StoreError, match=r"corrupted chunk in 'codes/coef' at \[.*checksum mismatch"):
        _read_all(store_copy)


def test_corrupted_shard_index_is_a_store_error(store_copy):
    f, _, _ = _shard_of_first_written_inner_chunk(store_copy, "codes/basis")
    b = bytearray(f.read_bytes())
    b[-10] ^= 0x01
    f.write_bytes(bytes(b))
    # found when the store opens (every shard's index is checked), else when read
    with pytest.raises(StoreError, match="codes/basis.*index checksum"):
        _read_all(store_copy)


def test_truncated_shard_is_a_store_error(store_copy):
    f, _, _ = _shard_of_first_written_inner_chunk(store_copy, "codes/scale")
    f.write_bytes(f.read_bytes()[:10])
    with pytest.raises(StoreError, match="codes/scale.*(damaged|corrupted)"):
        _read_all(store_copy)


def test_other_layouts_fall_back_to_zarr(store_copy):
    # an array written with another codec (gzip, still checksummed) is not read directly; the
    # source uses zarr
    st = SrfStore.open(store_copy, require=("codes",))
    before = rsource.CodeChunkSource(st, direct=False).read_many(np.arange(5))
    z = zarr.open_array(str(store_copy / "codes" / "wide"), mode="r")
    data = np.asarray(z[...])
    meta = json.loads((store_copy / "codes" / "wide" / "zarr.json").read_text())
    import shutil

    shutil.rmtree(store_copy / "codes" / "wide")
    g = zarr.open_group(str(store_copy / "codes"), mode="a")
    a = g.create_array("wide", shape=data.shape, dtype=data.dtype, chunks=meta["chunk_grid"]["configuration"]["chunk_shape"],
                       compressors=(zarr.codecs.GzipCodec(), zarr.codecs.Crc32cCodec()))
    a[...] = data
    assert shardio.ChunkReader.open(store_copy / "codes" / "wide") is None
    src = rsource.CodeChunkSource(SrfStore.open(store_copy, require=("codes",)))
    assert not src.direct
    after = src.read_many(np.arange(5))
    np.testing.assert_array_equal(after.wide, before.wide)
    assert shardio.ChunkReader.open(store_copy / "no_such_array") is None


def test_few_open_files_still_read_right(tiny_store):
    r = shardio.ChunkReader.open(tiny_store / "codes/coef")
    r._max_fds = 1  # beyond the cap, files are opened and closed per read
    z = zarr.open_array(str(tiny_store / "codes/coef"), mode="r")
    for v in range(min(4, r.shape[0])):
        np.testing.assert_array_equal(r.read((v, 1, 1, 0, 0)), z[v:v + 1, r.chunk[1]:2 * r.chunk[1],
                                                                   r.chunk[2]:2 * r.chunk[2]])
    assert len(r._fds) == 1
    r.close()
    assert not r._fds


@pytest.mark.parametrize("name", ARRAYS)
def test_array_max_equals_zarr(tiny_store, name):
    r = shardio.ChunkReader.open(tiny_store / name)
    want = np.asarray(zarr.open_array(str(tiny_store / name), mode="r")[...]).max()
    assert shardio.array_max(r) == want


def test_max_rank_is_recorded_and_recomputed(store_copy):
    st = SrfStore.open(store_copy, require=("codes",))
    want = int(np.asarray(st.group["codes/rank"][...]).max())
    assert want > 0
    assert st.stage("codes")["max_rank"] == want == st.max_rank()
    # a store written before the figure was recorded: computed from the ranks
    w = SrfStore.open(store_copy, mode="r+", require=("codes",))
    info = dict(w.stage("codes"))
    info.pop("max_rank")
    w.set_stage("codes", info)
    again = SrfStore.open(store_copy, require=("codes",))
    assert "max_rank" not in again.stage("codes") and again.max_rank() == want
    assert rsource.CodeChunkSource(again).geometry.k_eff == want


@pytest.mark.parametrize("name", ARRAYS)
def test_direct_writes_read_back_as_zarr_writes(tiny_store, tmp_path, name):
    """A view written by write_outer_chunk into a copy of an array reads back (through zarr and
    directly) as the same view written by zarr, with the same inner chunks left out; an all-zero
    view's file exists with every chunk; a random view (no chunk of fill values) too."""
    import shutil

    src = zarr.open_array(str(tiny_store / name), mode="r")
    views = {"stored": np.asarray(src[1]), "zero": np.zeros(src.shape[1:], src.dtype),
             "random": np.random.default_rng(0).integers(1, 100, src.shape[1:]).astype(src.dtype)}
    for label, view in views.items():
        paths = {}
        for how in ("zarr", "direct"):
            dst = tmp_path / label / how
            shutil.copytree(tiny_store / name, dst)
            if how == "zarr":
                with zarr.config.set({"array.write_empty_chunks": not np.any(view)}):
                    zarr.open_array(str(dst), mode="r+")[0] = view
            else:
                assert shardio.write_outer_chunk(dst, (0,) * src.ndim, view[None])
            paths[how] = dst
        a, b = (zarr.open_array(str(paths[h]), mode="r") for h in ("zarr", "direct"))
        np.testing.assert_array_equal(np.asarray(b[0]), view)
        np.testing.assert_array_equal(np.asarray(a[...]), np.asarray(b[...]))  # the other views untouched
        ra, rb = shardio.ChunkReader.open(paths["zarr"]), shardio.ChunkReader.open(paths["direct"])
        outer = (0,) * src.ndim
        sa, sb = ra._shard(outer, outer), rb._shard(outer, outer)
        assert (sa is None) == (sb is None)
        if sa is not None and sa[2] is not None:  # the same inner chunks left out
            np.testing.assert_array_equal(sa[2][:, 0] == 2**64 - 1, sb[2][:, 0] == 2**64 - 1)
        for coords in np.ndindex(*[len(g) for g in _grid(rb)][: 1] + [len(g) for g in _grid(rb)][1:]):
            if coords[0] != 0:
                break
            np.testing.assert_array_equal(ra.read(coords), rb.read(coords))


def test_direct_write_refuses_other_layouts(store_copy):
    g = zarr.open_group(str(store_copy), mode="a")
    g.create_array("gz", shape=(2, 4), dtype="i2", chunks=(1, 4),
                   compressors=(zarr.codecs.GzipCodec(), zarr.codecs.Crc32cCodec()))
    assert not shardio.write_outer_chunk(store_copy / "gz", (0, 0), np.ones((1, 4), "i2"))
    with pytest.raises(ValueError):
        shardio.write_outer_chunk(store_copy / "masks", (0, 0, 0), np.ones((1, 3, 3), "f2"))
