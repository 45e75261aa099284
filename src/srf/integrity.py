"""Store integrity: what a store must hold before srf trusts it (design §4, §15).

:meth:`srf.store.SrfStore.open` checks, cheapest first, and raises
:class:`srf.errors.StoreError` naming the first problem:

1. **attributes** (:func:`check_attrs`, :func:`check_codes_attrs`, :func:`check_impostor_attrs`):
   the root group's, the codes group's and the impostor group's attributes against a schema
   (types, ranges, finite numbers), so no later read of an attribute can fail or mislead;
2. **chunk files** (:func:`missing_chunks`): every chunk file that the store's progress says
   was written exists, is a file and is not empty (a local store; one ``stat`` per file, and a
   shard's index read). srf makes sure every chunk file it writes exists: zarr skips one that
   holds only the fill value, so the few arrays of one chunk write empty chunks too
   (:data:`WRITE_EMPTY`), and a view that is all zero is written with its empty chunks
   (``SrfStore._put_view``). A missing file is then always damage.

Values are checked where they are read (:mod:`srf.store`'s readers, the renderer's chunk source):
ranks and widths against the code slots a kernel indexes, surfel geometry and coverage finite,
hull faces inside the vertex list.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Annotated, Any, Iterator

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, StrictStr, ValidationError

from srf.errors import StoreError, short_repr
from srf.settings import CODEC_PSNR_RANGE

__all__ = ["WRITE_EMPTY", "check_codecs", "check_attrs", "check_codes_attrs", "check_impostor_attrs", "missing_chunks",
           "check_finite", "first_bad"]

#: zarr configuration under which srf writes arrays of one or few chunks (rig, progress, codec
#: statistics, impostor): chunks equal to the fill value are written too (zarr skips them by
#: default), so "no chunk file" means "never written" or "deleted".
WRITE_EMPTY = {"array.write_empty_chunks": True}

Finite = Annotated[float, Field(allow_inf_nan=False), Field(strict=True)]


class _Attrs(BaseModel):
    """Scalars are strict (no "16" for 16, no 16.0 for an integer, no 1 for true); keys srf does
    not know are kept (provenance a newer srf or another tool wrote)."""

    model_config = ConfigDict(strict=True, extra="allow")


class _Settings(_Attrs):
    spp: Annotated[StrictInt, Field(ge=1, le=64)] | None = None
    hull_resolution: Annotated[StrictInt, Field(ge=16, le=1024)] | None = None
    surfel_spacing_px: Annotated[Finite, Field(ge=0.05, le=20)] | None = None
    tile: Annotated[StrictInt, Field(ge=1, le=4096)]
    codec_tile: Annotated[StrictInt, Field(ge=1, le=4096)] | None = None
    k_max: Annotated[StrictInt, Field(ge=1, le=255)] | None = None
    target_psnr_db: Annotated[Finite, Field(ge=CODEC_PSNR_RANGE[0], le=CODEC_PSNR_RANGE[1])] | None = None
    carve_tolerance: Annotated[Finite, Field(ge=0, lt=0.5)] | None = None
    keep_raw: StrictBool = False
    encode: StrictBool | None = None


class _Stage(_Attrs):
    complete: StrictBool = False


class _CodesStage(_Stage):
    max_rank: Annotated[StrictInt, Field(ge=0, le=255)] | None = None
    target_psnr_db: Finite | None = None


class _ImpostorStage(_Stage):
    surfels: Annotated[StrictInt, Field(ge=0)] | None = None
    spacing: Annotated[Finite, Field(gt=0)] | None = None


class _Stages(_Attrs):
    acquire: _Stage | None = None
    codes: _CodesStage | None = None
    impostor: _ImpostorStage | None = None


Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]


class _Mesh(_Attrs):
    """What ``srf acquire --mesh`` records of a user's model (srf.capture.mesh)."""

    source: StrictStr
    sha256: StrictStr
    format: StrictStr
    up: StrictStr
    center: Vec3
    scale: Annotated[Finite, Field(gt=0)]


class _Scene(_Attrs):
    name: StrictStr | None = None
    builtin: StrictBool = False
    mesh: _Mesh | None = None


class _Frame(_Attrs):
    center: Vec3
    scale: Annotated[Finite, Field(gt=0)]


class _Import(_Attrs):
    """What ``srf import`` records (srf.ingest.pipeline); export and info read it."""

    format: StrictStr
    image_size: Annotated[list[Annotated[StrictInt, Field(ge=1)]], Field(min_length=2, max_length=2)]
    units: StrictStr = "unknown"
    frame: _Frame | None = None


class _Root(_Attrs):
    scene: _Scene = _Scene()
    import_: _Import | None = Field(None, alias="import")
    preset: StrictStr | None = None
    settings: _Settings
    bounds: Annotated[list[Vec3], Field(min_length=2, max_length=2)] | None = None
    stages: _Stages = _Stages()
    codes_done: list[Annotated[StrictInt, Field(ge=0)]] = []


class _Codes(_Attrs):
    k_max: Annotated[StrictInt, Field(ge=1, le=255)]
    tile: Annotated[StrictInt, Field(ge=1, le=4096)]
    layout: StrictStr


class _Impostor(_Attrs):
    spacing: Annotated[Finite, Field(gt=0)]


def _validated(model: type[BaseModel], attrs: Any, where: str, prefix: str = "") -> BaseModel:
    if not isinstance(attrs, dict):
        raise StoreError(f"{where}: attributes must be a JSON object")
    try:
        return model.model_validate(attrs)
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join(str(p) for p in err["loc"]) or "attributes"
        got = short_repr(err.get("input"))
        msg = err["msg"].removeprefix("Value error, ")
        raise StoreError(f"{where}: attribute {prefix}{key}: {msg} (got {got})") from None
    except RecursionError:
        raise StoreError(f"{where}: attributes nested too deeply") from None


def check_attrs(path: str, attrs: dict, n_views: int, height: int, width: int) -> None:
    """The root group's attributes (srf_format is checked before): schema, then what they say
    about the rig: the chunk tile divides the image, codes_done names views that exist, the
    bounds are a box."""
    root = _validated(_Root, attrs, path)
    from srf.capture import SCENES

    if root.scene.builtin and root.scene.name not in SCENES:
        raise StoreError(f"{path}: attribute scene.name: {root.scene.name!r} is not a builtin scene "
                         f"({', '.join(SCENES)})")
    T = root.settings.tile
    if height % T or width % T:
        raise StoreError(f"{path}: attribute settings.tile = {T} does not divide the image size {width}x{height}")
    bad = [v for v in root.codes_done if v >= n_views]
    if bad:
        raise StoreError(f"{path}: attribute codes_done names view {bad[0]}, the rig has {n_views}")
    if root.bounds is not None and not all(lo < hi for lo, hi in zip(*root.bounds)):
        raise StoreError(f"{path}: attribute bounds is not a box (min {root.bounds[0]}, max {root.bounds[1]})")
    imp = root.import_
    if imp is not None and not (imp.image_size[0] <= width and imp.image_size[1] <= height):
        raise StoreError(f"{path}: attribute import.image_size {imp.image_size} is larger than the "
                         f"store's images ({width}x{height})")


def check_codes_attrs(path: str, attrs: dict, tile: int, k_slots: int) -> None:
    """The codes group's attributes: schema; the codec tile divides the chunk tile; k_max is the
    number of coefficient slots the arrays hold."""
    c = _validated(_Codes, attrs, path, "codes.")
    if tile % c.tile:
        raise StoreError(f"{path}: attribute codes.tile = {c.tile} does not divide the chunk tile {tile}")
    if c.k_max != k_slots:
        raise StoreError(f"{path}: attribute codes.k_max = {c.k_max}, but codes/coef holds {k_slots} slots")


def check_impostor_attrs(path: str, attrs: dict) -> None:
    _validated(_Impostor, attrs, path, "impostor.")


def check_codecs(path: str, name: str, arr) -> None:
    """StoreError unless the array's chunks carry a crc32c checksum (srf writes every chunk
    with one, design §4: without it, a damaged chunk could decode to wrong values unnoticed) and
    its fill value is 0 (what srf writes)."""
    try:
        codecs = arr.metadata.to_dict().get("codecs", [])
        names = [c.get("name") for c in codecs]
        if names and names[0] == "sharding_indexed":
            cfg = codecs[0].get("configuration", {})
            inner = [c.get("name") for c in cfg.get("codecs", [])]
            index = [c.get("name") for c in cfg.get("index_codecs", [])]
            ok = bool(inner) and inner[-1] == "crc32c" and bool(index) and index[-1] == "crc32c"
        else:
            ok = bool(names) and names[-1] == "crc32c"
    except (AttributeError, TypeError, ValueError):
        ok = False
    if not ok:
        raise StoreError(f"{path}: array '{name}' is stored without crc32c checksums (not written by srf)")
    try:
        fill = arr.metadata.fill_value
        zero = bool(np.all(np.asarray(fill) == 0))
    except (AttributeError, TypeError, ValueError, OverflowError):
        zero = False
    if not zero:  # srf writes 0; another fill value would change what an empty chunk reads as
        raise StoreError(f"{path}: array '{name}' has a fill value other than 0 (srf writes 0)")


def _grid(arr) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(outer chunk shape, chunks per axis) of a zarr array."""
    chunk = tuple(int(c) for c in arr.metadata.chunk_grid.chunk_shape)
    return chunk, tuple(-(-int(s) // c) for s, c in zip(arr.shape, chunk))


def _keys(arr, views: np.ndarray | None) -> Iterator[tuple[tuple[int, ...], str]]:
    """(chunk coordinates, chunk key) of the chunk files of ``arr`` that must exist: all of
    them, or (``views``) those of the given indices along the first axis."""
    chunk, n = _grid(arr)
    if arr.ndim == 0 or 0 in arr.shape:
        return
    enc = arr.metadata.chunk_key_encoding
    firsts = range(n[0]) if views is None else sorted({int(v) // chunk[0] for v in views})
    for c0 in firsts:
        for rest in np.ndindex(*n[1:]):
            coords = (c0,) + tuple(int(r) for r in rest)
            yield coords, enc.encode_chunk_key(coords)


def missing_chunks(path: str, arrays: list[tuple[str, Any, np.ndarray | None]]) -> str | None:
    """The first problem with the chunk files of a local store, or None: ``arrays`` lists
    (name, zarr array, views) with ``views`` the first-axis indices written (None: all)."""
    from srf import shardio

    root = Path(path)
    for name, arr, views in arrays:
        if views is not None and len(views) == 0:
            continue
        reader = shardio.ChunkReader.open(root / name, label=name)
        sharded = reader is not None and reader._per_shard is not None
        try:
            problem = _array_files(root, name, arr, views, reader if sharded else None)
        finally:
            if reader is not None:
                reader.close()
        if problem:
            return problem
    return None


def _array_files(root: Path, name: str, arr, views, reader) -> str | None:
    """The first problem with the chunk files of one array (see :func:`missing_chunks`);
    ``reader``: a shard reader, whose index is checked too (a truncated shard loses it)."""
    from srf import shardio

    for coords, key in _keys(arr, views):
        f = root / name / key
        try:
            st = os.stat(f)
        except FileNotFoundError:
            what = f" of view {coords[0] * _grid(arr)[0][0]}" if views is not None else ""
            return f"chunk file {name}/{key}{what} is missing, but the store says it was written"
        except OSError as e:
            return f"chunk file {name}/{key} cannot be read ({e.strerror})"
        if not os.path.isfile(f):
            return f"chunk file {name}/{key} is not a file"
        if st.st_size == 0:
            return f"chunk file {name}/{key} is empty (0 bytes)"
        if reader is not None:
            try:
                shardio.check_file(reader, coords)
            except StoreError as e:
                return f"chunk file {name}/{key} is damaged ({str(e).split(': ', 1)[-1]})"
    return None


def first_bad(ok: np.ndarray) -> int:
    """Index (into the flattened array's leading axis) of the first False of ``ok``."""
    return int(np.argmin(ok.reshape(len(ok), -1).all(axis=1))) if ok.ndim > 1 else int(np.argmin(ok))


def check_finite(path: str, name: str, a: np.ndarray, lo: float = -math.inf, hi: float = math.inf,
                 row: str = "row") -> None:
    """StoreError unless every value of ``a`` is finite and in [lo, hi]: names the first bad row."""
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(a) & (a >= lo) & (a <= hi)
    if not ok.all():
        i = first_bad(ok)
        rng = "finite" if math.isinf(lo) and math.isinf(hi) else f"finite and in [{lo:g}, {hi:g}]"
        raise StoreError(f"{path}: {name} {row} {i} holds a value that is not {rng}")
