"""Property-based fuzzing (hypothesis) of the readers where data enters srf.

The law: any mutation of a valid input either loads and works, or raises an
:class:`srf.errors.SrfError` (a subclass) whose message is one non-empty line; never any other
exception (KeyError, TypeError, ValueError, IndexError, RecursionError, OverflowError, zarr or
numcodecs errors, ...), never a crash or a hang. Through the CLI: exit status 0 or 2, and on 2
exactly one line of output and no traceback.

Readers and their mutations:

- the store (``SrfStore.open`` and what a render reads: ``.rig``, ``.surfels()``, ``.mask(v)``,
  ``.code(v)``, ``.max_rank()``; and the whole ``srf info STORE`` and
  ``srf render STORE -o out.png --size 64x64``): a fresh copy of the ``tiny_store`` fixture with
  one mutation: an edited attribute of a group's ``zarr.json``, an edited array ``zarr.json``,
  a chunk file with flipped / overwritten / appended bytes, truncated, deleted or replaced by a
  directory, or values written through zarr (NaN, infinities, extreme and out-of-range values);
- the rig (``Rig.from_dict`` and ``Rig.from_json``): the explicit (shared or per-view lights) and
  turntable forms of the ``tiny`` preset with up to three edits (deleted keys, other types,
  nesting, NaN, infinities, huge and negative numbers, other list lengths, rotations that are
  not orthonormal), the JSON text also corrupted;
- the scene file (``srf.animate.load_scene``, then what a render of it evaluates: the camera,
  lights, environment and render options at the first, middle and last frame, and the warp on
  a few surfels): ``examples/*.toml`` and a look-at / directional / environment scene with
  edits of keys, values and types, written back as TOML, the text also corrupted.

"One line" means no line break a terminal honours (\\n, \\r, \\v, \\f, NEL, U+2028, U+2029).
Every example runs under a time limit and an address-space limit (a hang or a runaway
allocation fails the example, naming where it was, instead of stalling or killing the machine).

The default run takes under a minute on 2 cores when the law holds (the ``tiny_store`` fixture
included; shrinking failures takes longer). A longer run:

    SRF_FUZZ_EXAMPLES=2000 .venv/bin/python -m pytest tests/test_fuzz.py

(``SRF_FUZZ_EXAMPLES`` sets max_examples of the fast tests; ``srf info`` gets a tenth of it and
``srf render`` a twentieth, at least their defaults; 2000 takes about 15 minutes.)
``--hypothesis-show-statistics`` shows the outcomes (works / refused (ErrorClass) / exit code)
and mutation kinds. Failing examples are kept in ``.hypothesis/`` and replayed first by the
next run (hypothesis then reports them without searching further: once they are fixed the
search goes on).
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import re
import resource
import shutil
import signal
import tomllib
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, event, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from srf.errors import SrfError
from tests.helpers import dump_toml

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


def _examples(default: int, share: float = 1.0) -> int:
    """max_examples: ``default``, or SRF_FUZZ_EXAMPLES * share when that is larger."""
    env = os.environ.get("SRF_FUZZ_EXAMPLES")
    if not env:
        return default
    return max(default, int(int(env) * share))


def _settings(default: int, share: float = 1.0):
    return settings(
        max_examples=_examples(default, share),
        # the default run (make test, CI) draws the same examples every time; a longer run
        # (SRF_FUZZ_EXAMPLES) searches afresh
        derandomize=not os.environ.get("SRF_FUZZ_EXAMPLES"),
        deadline=None,
        print_blob=True,
        # no explain phase: it reruns a failure hundreds of times to annotate it
        phases=[Phase.explicit, Phase.reuse, Phase.generate, Phase.target, Phase.shrink],
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                               HealthCheck.data_too_large, HealthCheck.filter_too_much],
    )


# --------------------------------------------------------------------------------------------
# The law, and the guard against hangs and runaway allocations
# --------------------------------------------------------------------------------------------


# what ends a line on a terminal (str.splitlines also splits at the information separators
# \x1c-\x1e, which terminals print as nothing)
_LINE_BREAK = re.compile("[\n\r\x0b\x0c\x85\u2028\u2029]")


def one_line(text: str) -> bool:
    return bool(text.strip()) and not _LINE_BREAK.search(text.strip())


def obeys_law(fn, *args, **kw) -> str:
    """Call fn(*args, **kw): "works", or "refused (ErrorClass)" when it raised an SrfError with
    a one-line message. Any other exception propagates (hypothesis reports it with its
    traceback). The outcome is also a hypothesis event (--hypothesis-show-statistics)."""
    try:
        fn(*args, **kw)
        outcome = "works"
    except SrfError as e:
        msg = str(e)
        assert msg.strip(), f"{type(e).__name__} with an empty message"
        assert one_line(msg), f"{type(e).__name__} message of several lines: {msg!r}"
        outcome = f"refused ({type(e).__name__})"
    event(outcome)
    return outcome


class _Timeout(BaseException):
    """Raised by the alarm; a BaseException so that no ``except Exception`` in srf swallows it."""


_GIB = 1 << 30


def _vm_bytes() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


@contextlib.contextmanager
def guarded(seconds: float, headroom_gib: float = 6.0):
    """Run the body under a wall-clock limit (an AssertionError naming where it was when the time
    ran out) and an address-space limit of the current size plus ``headroom_gib`` (a runaway
    allocation is a MemoryError, not the machine's OOM killer)."""
    old_limit = None
    vm = _vm_bytes()
    if vm:
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        want = vm + int(headroom_gib * _GIB)
        if hard != resource.RLIM_INFINITY:
            want = min(want, hard)
        if soft == resource.RLIM_INFINITY or soft > want:
            old_limit = (soft, hard)
            resource.setrlimit(resource.RLIMIT_AS, (want, hard))

    def alarm(signum, frame):
        raise _Timeout()

    old_handler = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    except _Timeout as e:
        frames = [f for f in traceback.extract_tb(e.__traceback__) if "/srf/" in f.filename.replace(os.sep, "/")]
        where = f" (in {frames[-1].filename}:{frames[-1].lineno} {frames[-1].name})" if frames else ""
        raise AssertionError(f"did not finish within {seconds:g} s{where}") from None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old_handler)
        if old_limit is not None:
            resource.setrlimit(resource.RLIMIT_AS, old_limit)


# --------------------------------------------------------------------------------------------
# JSON-like documents: values, deep nesting, edits
# --------------------------------------------------------------------------------------------

HUGE = [2**31, 2**32, 2**53 + 1, 2**63 - 1, 2**63, 2**64, 10**30, -(2**63) - 1, 10**400]
NAN_LIKE = [math.nan, math.inf, -math.inf, "NaN", "nan", "inf", "-inf", "Infinity", "-Infinity", "1e999", "", " "]


@dataclass(frozen=True)
class Deep:
    """A value nested ``depth`` lists deep (written without recursion)."""

    depth: int
    leaf: Any = 1

    def materialize(self):
        x = materialize(self.leaf)
        for _ in range(self.depth):
            x = [x]
        return x


def materialize(x):
    """The plain Python value of a document holding Deep markers."""
    if isinstance(x, Deep):
        return x.materialize()
    if isinstance(x, dict):
        return {k: materialize(v) for k, v in x.items()}
    if isinstance(x, list):
        return [materialize(v) for v in x]
    return x


def dump_json(doc, indent=None) -> str:
    """json.dumps (NaN and infinities as their JS tokens), Deep markers written as text."""
    deep: dict[str, Deep] = {}

    def mark(x):
        if isinstance(x, Deep):
            key = f"@@deep{len(deep)}@@"
            deep[key] = x
            return key
        if isinstance(x, dict):
            return {k: mark(v) for k, v in x.items()}
        if isinstance(x, list):
            return [mark(v) for v in x]
        return x

    text = json.dumps(mark(doc), indent=indent)
    for key, d in deep.items():
        text = text.replace(json.dumps(key), "[" * d.depth + dump_json(d.leaf) + "]" * d.depth)
    return text


json_scalars = (st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8)
                | st.sampled_from(HUGE) | st.sampled_from(NAN_LIKE))
json_values = st.recursive(
    json_scalars,
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=3),
    max_leaves=8,
)
toml_scalars = (st.booleans() | st.integers(min_value=-(2**63), max_value=2**63 - 1) | st.floats()
                | st.text(max_size=8) | st.sampled_from([h for h in HUGE if abs(h) < 2**63])
                | st.sampled_from(NAN_LIKE) | st.datetimes() | st.dates() | st.times())
toml_values = st.recursive(
    toml_scalars,
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=3),
    max_leaves=8,
)


def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def _retyped(old, choice: int):
    """``old`` as another type."""
    options = [
        str(old) if not isinstance(old, (dict, list)) else json.dumps(old, default=str),
        [old],
        {"value": old},
        None,
        (not old) if isinstance(old, bool) else bool(old) if isinstance(old, (int, float)) else True,
        float(old) if isinstance(old, int) and not isinstance(old, bool) and abs(old) < 2**1000
        else int(old) if isinstance(old, float) and math.isfinite(old) else 0,
        [] if not isinstance(old, list) else {},
    ]
    return options[choice % len(options)]


def _negative(old):
    if isinstance(old, bool):
        return -1
    if isinstance(old, (int, float)):
        return -old if old > 0 else old - 1
    return -1


@dataclass(frozen=True)
class Edit:
    """One edit of a JSON-like document at ``path`` ('' for the root)."""

    path: tuple
    op: str
    value: Any = None

    def __repr__(self) -> str:
        where = "/".join(str(p) for p in self.path) or "<root>"
        return f"Edit({where}: {self.op}" + ("" if self.value is None and self.op in ("delete",) else f" -> {self.value!r}") + ")"

    def apply(self, doc):
        doc = copy.deepcopy(doc)
        if not self.path:
            return self.value if self.op != "delete" else {}
        parent = _get(doc, self.path[:-1])
        k = self.path[-1]
        if self.op == "delete":
            del parent[k]
        elif self.op == "rename":
            parent[self.value] = parent.pop(k)
        else:
            parent[k] = self.value
        return doc


@st.composite
def edits(draw, doc, values=json_values, root=(), allow_root=True, rename=False):
    """An Edit of ``doc`` below ``root``: walk down (stop with probability 1/4 at each level),
    then delete, replace (a random value, a huge int, a negative, NaN-like), retype, nest, or
    change a list's length."""
    path = list(root)
    node = _get(doc, path)
    while isinstance(node, (dict, list)) and len(node):
        at_root = len(path) == len(root)
        if (allow_root or not at_root) and draw(st.integers(0, 15 if at_root else 3)) == 0:
            break
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        k = draw(st.sampled_from(keys))
        path.append(k)
        node = node[k]
    if not path:
        # the root itself: replace it
        return Edit((), "replace", draw(values))
    old = node
    ops = ["delete", "replace", "huge", "negative", "nan-like", "retype", "nest", "deep", "length"]
    if rename and isinstance(_get(doc, path[:-1]), dict):
        ops.append("rename")
    op = draw(st.sampled_from(ops))
    p = tuple(path)
    if op == "delete":
        return Edit(p, "delete")
    if op == "replace":
        return Edit(p, "replace", draw(values))
    if op == "huge":
        return Edit(p, "replace", draw(st.sampled_from(HUGE)))
    if op == "negative":
        return Edit(p, "replace", _negative(old))
    if op == "nan-like":
        return Edit(p, "replace", draw(st.sampled_from(NAN_LIKE)))
    if op == "retype":
        return Edit(p, "replace", _retyped(old, draw(st.integers(0, 6))))
    if op == "nest":
        v = old
        for _ in range(draw(st.integers(1, 3))):
            v = [v]
        return Edit(p, "replace", v)
    if op == "deep":
        return Edit(p, "replace", Deep(draw(st.sampled_from([64, 1000, 100_000])), 1))
    if op == "rename":
        new = draw(st.text(min_size=1, max_size=6) | st.sampled_from([str(path[-1]).upper(), str(path[-1]) + "s", " " + str(path[-1])]))
        return Edit(p, "rename", new)
    # length
    if not isinstance(old, list):
        return Edit(p, "replace", [old, old] if draw(st.booleans()) else [])
    how = draw(st.sampled_from(["drop-last", "drop-first", "dup-last", "append", "clear", "first-only"]))
    new = list(old)
    if how == "drop-last":
        new = new[:-1]
    elif how == "drop-first":
        new = new[1:]
    elif how == "dup-last":
        new = new + new[-1:] if new else [0]
    elif how == "append":
        new = new + [draw(values)]
    elif how == "clear":
        new = []
    else:
        new = new[:1]
    return Edit(p, f"length:{how}", new)


# --------------------------------------------------------------------------------------------
# Text and byte corruption
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Corruption:
    op: str
    at: float  # position as a fraction of the length
    data: bytes = b""
    n: int = 0

    def apply(self, b: bytes) -> bytes:
        i = min(len(b), int(self.at * len(b)))
        if self.op == "flip":
            if not b:
                return b
            i = min(i, len(b) - 1)
            out = bytearray(b)
            for j, x in enumerate(self.data or b"\xff"):
                if i + j < len(out):
                    out[i + j] ^= x or 0xFF
            return bytes(out)
        if self.op == "overwrite":
            return b[:i] + self.data + b[i + len(self.data):]
        if self.op == "truncate":
            return b[:i]
        if self.op == "insert":
            return b[:i] + self.data + b[i:]
        if self.op == "delete":
            return b[:i] + b[i + self.n:]
        if self.op == "append":
            return b + self.data
        raise AssertionError(self.op)


corruptions = st.builds(
    Corruption,
    op=st.sampled_from(["flip", "overwrite", "truncate", "insert", "delete", "append"]),
    at=st.floats(0, 1),
    data=st.binary(min_size=1, max_size=16) | st.sampled_from([b"\xff\xfe", b"\x00", b"[", b"{", b"\"", b"\n[x]\n", b"=", b"\xc3("]),
    n=st.integers(1, 64),
)


# --------------------------------------------------------------------------------------------
# Store mutations
# --------------------------------------------------------------------------------------------

GROUP_FILES = ("zarr.json", "codes/zarr.json", "rig/zarr.json", "impostor/zarr.json")
# arrays whose first axis is the view
PER_VIEW = ("masks", "images", "codes/coef", "codes/basis", "codes/scale", "codes/color",
            "codes/rank", "codes/wide")


@dataclass(frozen=True)
class StoreLayout:
    chunks: tuple[str, ...]  # chunk files, relative
    arrays: dict  # array name -> (shape, dtype)
    group_docs: dict  # group zarr.json -> parsed document
    array_docs: dict  # array zarr.json -> parsed document


_LAYOUT: dict[str, StoreLayout] = {}


def layout(store: Path) -> StoreLayout:
    key = str(store)
    if key not in _LAYOUT:
        chunks, arrays, array_docs = [], {}, {}
        for p in sorted(store.rglob("*")):
            rel = p.relative_to(store).as_posix()
            if p.is_file() and "/c/" in "/" + rel:
                chunks.append(rel)
            elif p.name == "zarr.json":
                doc = json.loads(p.read_text())
                if doc.get("node_type") == "array":
                    name = p.parent.relative_to(store).as_posix()
                    arrays[name] = (tuple(doc["shape"]), doc["data_type"])
                    array_docs[rel] = doc
        group_docs = {f: json.loads((store / f).read_text()) for f in GROUP_FILES}
        _LAYOUT[key] = StoreLayout(tuple(chunks), arrays, group_docs, array_docs)
    return _LAYOUT[key]


@dataclass(frozen=True)
class StoreMutation:
    kind: str  # attr, meta, chunk, values
    target: str  # file or array name, relative to the store
    edit: Any = None  # Edit, Corruption, or a chunk file op name
    where: Any = None  # values: "all", ("flat", i), ("row", i)
    value: Any = None

    def __repr__(self) -> str:
        if self.kind in ("attr", "meta"):
            return f"{self.kind}({self.target}, {self.edit!r})"
        if self.kind == "chunk":
            return f"chunk({self.target}, {self.edit!r})"
        return f"values({self.target}[{self.where}] = {self.value!r})"

    def apply(self, store: Path) -> None:
        import zarr

        if self.kind in ("attr", "meta"):
            f = store / self.target
            if self.edit == "delete-file":
                f.unlink()
                return
            doc = json.loads(f.read_text())
            f.write_text(dump_json(self.edit.apply(doc), indent=2))
            return
        if self.kind == "chunk":
            f = store / self.target
            if self.edit == "delete":
                f.unlink()
            elif self.edit == "directory":
                f.unlink()
                f.mkdir()
                (f / "0").write_bytes(b"\0")
            elif self.edit == "empty":
                f.write_bytes(b"")
            else:
                f.write_bytes(self.edit.apply(f.read_bytes()))
            return
        arr = zarr.open_array(str(store / self.target), mode="r+")
        if self.where == "all":
            arr[...] = self.value
        elif self.where[0] == "row":
            arr[self.where[1]] = self.value
        else:
            idx = np.unravel_index(self.where[1], arr.shape)
            arr[tuple(int(i) for i in idx)] = self.value


def _as_float(x: float, d: np.dtype) -> float:
    with np.errstate(over="ignore"):
        return float(np.float64(x).astype(d))


def _array_values(dtype: str):
    d = np.dtype(dtype)
    if d.kind == "f":
        fi = np.finfo(d)
        return st.sampled_from([math.nan, math.inf, -math.inf, -1.0, 0.0, 1e30, -1e30, float(fi.max),
                                float(fi.tiny), 2.0, 0.5]) | st.floats().map(lambda x: _as_float(x, d))
    if d.kind in "iu":
        ii = np.iinfo(d)
        special = [int(ii.min), int(ii.max), 0, 1, 33] + ([-1] if d.kind == "i" else [])
        return st.sampled_from([s for s in special if ii.min <= s <= ii.max]) | st.integers(int(ii.min), int(ii.max))
    if d.kind == "b":
        return st.booleans()
    raise AssertionError(dtype)


@st.composite
def store_mutations(draw, store: Path):
    lay = layout(store)
    kind = draw(st.sampled_from(["attr", "chunk", "values", "meta"]))
    if kind == "attr":
        f = draw(st.sampled_from(GROUP_FILES))
        e = draw(edits(lay.group_docs[f], root=("attributes",)))
        return StoreMutation("attr", f, e)
    if kind == "meta":
        f = draw(st.sampled_from(sorted(lay.array_docs)))
        if draw(st.integers(0, 15)) == 0:
            return StoreMutation("meta", f, "delete-file")
        e = draw(edits(lay.array_docs[f], allow_root=False))
        return StoreMutation("meta", f, e)
    if kind == "chunk":
        f = draw(st.sampled_from(lay.chunks))
        op = draw(st.sampled_from(["bytes", "bytes", "bytes", "delete", "directory", "empty"]))
        return StoreMutation("chunk", f, draw(corruptions) if op == "bytes" else op)
    name = draw(st.sampled_from(sorted(lay.arrays)))
    shape, dtype = lay.arrays[name]
    size = int(np.prod(shape))
    how = draw(st.sampled_from(["all", "row", "flat"]))
    if how == "all" or size == 0 or not shape:
        where = "all"
    elif how == "row":
        where = ("row", draw(st.integers(0, shape[0] - 1)))
    else:
        where = ("flat", draw(st.integers(0, size - 1)))
    return StoreMutation("values", name, where=where, value=draw(_array_values(dtype)))


def views_of(m: StoreMutation, store: Path) -> set[int]:
    """The views a mutation touches (read besides view 0)."""
    if m.kind == "chunk":
        name, _, idx = m.target.partition("/c/")
        if name in PER_VIEW:
            return {int(idx.split("/")[0])}
    if m.kind == "values" and m.target in PER_VIEW and isinstance(m.where, tuple):
        if m.where[0] == "row":
            return {m.where[1]}
        return {int(np.unravel_index(m.where[1], layout(store).arrays[m.target][0])[0])}
    return set()


@contextlib.contextmanager
def store_copy(src: Path, factory):
    d = factory.mktemp("fuzz")
    dst = d / "s.srf"
    shutil.copytree(src, dst)
    try:
        yield dst
    finally:
        shutil.rmtree(d, ignore_errors=True)


def read_like_a_render(path: Path, views) -> None:
    from srf.store import SrfStore

    s = SrfStore.open(path, require=("acquire", "codes", "impostor"))
    _ = s.rig
    s.surfels()
    for v in sorted(views):
        s.mask(v)
        s.code(v)
    s.max_rank()


@_settings(80)
@given(data=st.data())
def test_store_reader(tiny_store, tmp_path_factory, data):
    """Open a mutated store and read what a render reads: loads, or an SrfError of one line."""
    m = data.draw(store_mutations(tiny_store), label="mutation")
    event(f"mutation {m.kind}")
    with store_copy(tiny_store, tmp_path_factory) as path:
        m.apply(path)
        with guarded(30):
            obeys_law(read_like_a_render, path, {0} | views_of(m, tiny_store))


_runner = CliRunner()


def cli_obeys_law(args) -> None:
    from srf.cli import app

    res = _runner.invoke(app, [str(a) for a in args])
    event(f"exit {res.exit_code}")
    if res.exit_code not in (0, 2) and res.exception is not None and not isinstance(res.exception, SystemExit):
        raise res.exception
    assert res.exit_code in (0, 2), (res.exit_code, res.output)
    if res.exit_code == 2:
        text = res.output.strip()
        assert "Traceback" not in text, text
        assert one_line(text), f"not one line: {text!r}"


@_settings(15, 0.1)
@given(data=st.data())
def test_cli_info(tiny_store, tmp_path_factory, data):
    """`srf info STORE` on a mutated store: exit 0, or 2 with one line."""
    m = data.draw(store_mutations(tiny_store), label="mutation")
    with store_copy(tiny_store, tmp_path_factory) as path:
        m.apply(path)
        with guarded(60):
            cli_obeys_law(["info", path])


@_settings(10, 0.05)
@given(data=st.data())
def test_cli_render(tiny_store, tmp_path_factory, data):
    """`srf render STORE -o out.png --size 64x64` on a mutated store: exit 0, or 2 with one line."""
    m = data.draw(store_mutations(tiny_store), label="mutation")
    with store_copy(tiny_store, tmp_path_factory) as path:
        m.apply(path)
        with guarded(60):
            cli_obeys_law(["render", path, "-o", path.parent / "out.png", "--size", "64x64"])


# --------------------------------------------------------------------------------------------
# Rig
# --------------------------------------------------------------------------------------------


def _rig_bases() -> dict[str, dict]:
    from srf.rig import RIG_FORMAT, get_preset

    p = get_preset("tiny")
    explicit = p.rig().to_dict()
    per_view = copy.deepcopy(explicit)
    lights = per_view.pop("lights")
    per_view["lights"] = {"per_view": [copy.deepcopy(lights) for _ in per_view["cameras"]]}
    # a small one too: edits reach its keys more often
    small = copy.deepcopy(explicit)
    small["cameras"] = small["cameras"][:2]
    small["lights"] = {"directions": lights["directions"][:3]}
    small.pop("meta", None)
    return {
        "explicit": explicit,
        "per_view": per_view,
        "small": small,
        "turntable": {"srf_rig": RIG_FORMAT, "turntable": p.turntable.to_dict()},
    }


RIG_BASES = _rig_bases()


@dataclass(frozen=True)
class RotationEdit:
    """Camera ``cam``'s R made not orthonormal (or a reflection)."""

    cam: int
    how: str
    eps: float

    def apply(self, doc):
        doc = copy.deepcopy(doc)
        cams = doc.get("cameras") if isinstance(doc, dict) else None
        if not isinstance(cams, list) or not cams:
            return doc
        c = cams[self.cam % len(cams)]
        try:
            R = np.array(c["R"], np.float64)
        except (KeyError, TypeError, ValueError):
            return doc
        if R.shape != (3, 3):
            return doc
        if self.how == "scale":
            R = R * (1 + self.eps)
        elif self.how == "noise":
            R = R + self.eps * np.arange(9).reshape(3, 3) / 9
        elif self.how == "reflect":
            R[0] = -R[0]
        elif self.how == "swap":
            R = R[[1, 0, 2]]
        elif self.how == "zero":
            R = np.zeros((3, 3))
        elif self.how == "shear":
            R[0, 1] += self.eps
        c["R"] = R.tolist()
        return doc


rotation_edits = st.builds(
    RotationEdit, cam=st.integers(0, 30),
    how=st.sampled_from(["scale", "noise", "reflect", "swap", "zero", "shear"]),
    eps=st.sampled_from([1e-9, 1e-7, 1e-6, 2e-6, 1e-3, 0.5, 1e300]) | st.floats(-2, 2),
)


def _rig_doc(data):
    name = data.draw(st.sampled_from(["small", "turntable", "explicit", "per_view"]), label="base")
    doc = RIG_BASES[name]
    for i in range(data.draw(st.integers(1, 3), label="edits")):
        rot = data.draw(st.integers(0, 5), label=f"edit {i} kind") == 0
        e = data.draw(rotation_edits if rot else edits(doc), label=f"edit {i}")
        doc = e.apply(doc)
    return doc


@_settings(300)
@given(data=st.data())
def test_rig_from_dict(data):
    from srf.rig import Rig

    doc = materialize(_rig_doc(data))
    with guarded(10):
        obeys_law(Rig.from_dict, doc)


@_settings(200)
@given(data=st.data())
def test_rig_from_json(tmp_path_factory, data):
    from srf.rig import Rig

    doc = _rig_doc(data)
    raw = dump_json(doc, indent=1).encode()
    if data.draw(st.integers(0, 2), label="corrupt?") == 0:
        raw = data.draw(corruptions, label="corruption").apply(raw)
    f = _scratch(tmp_path_factory) / "rig.json"
    f.write_bytes(raw)
    with guarded(10):
        obeys_law(Rig.from_json, f)


_SCRATCH: list[Path] = []


def _scratch(factory) -> Path:
    if not _SCRATCH:
        _SCRATCH.append(factory.mktemp("fuzz_scratch"))
    return _SCRATCH[0]


# --------------------------------------------------------------------------------------------
# Scene files
# --------------------------------------------------------------------------------------------

LOOK_AT_SCENE = """
store = "doll.srf"

[output]
size = [64, 48]
fps = 12
frames = [0, 8]
formats = ["png", "exr"]
exposure = 1.5
tone = "clip"
background = [0.1, 0.2, 0.3]
contact_sheet = false

[render]
lookup = "inverse-jacobian"
lowpass_px = 0.5
k_cameras = 3
k_lights = 2
cache_mb = 64.0
env_samples = 32
sampling = "nearest"
allow_degenerate = true

[camera]
type = "look_at"
eye = [[0.0, [3.0, 0.0, 1.0]], [0.5, [0.0, 3.0, 1.0]]]
target = [0.0, 0.0, 0.2]
up = [0.0, 0.0, 1.0]
fov = [[0.0, 30.0], [0.6, 40.0]]

[[light]]
type = "directional"
direction = [0.3, -0.4, 0.866]
rgb = [[0.0, [1.0, 1.0, 1.0]], [0.6, [2.0, 1.0, 0.5]]]
intensity = 2.0

[[light]]
type = "point"
position = [1.0, 1.0, 2.0]
attenuation = [1.0, 0.1, 0.5]

[environment]
map = "sunset"
rotate = [[0.0, 0.0], [0.6, 90.0]]
scale = 0.5

[[warp]]
name = "twist"
angle = [[0.0, 0.0], [0.6, 45.0]]

[[warp]]
name = "scale"
s = 1.2
"""


def _scene_bases() -> dict[str, dict]:
    bases = {p.name: tomllib.loads(p.read_text()) for p in sorted((ROOT / "examples").glob("*.toml"))}
    bases["look_at"] = tomllib.loads(LOOK_AT_SCENE)
    return bases


SCENE_BASES = _scene_bases()

# a few surfels on a sphere of radius 0.5 (rest space) for evaluating the warp
_rng = np.random.default_rng(0)
_P = _rng.normal(size=(32, 3))
_P = 0.5 * _P / np.linalg.norm(_P, axis=1, keepdims=True)
_U = np.cross(_P, [0.0, 0.0, 1.0]) + 1e-3
_U /= np.linalg.norm(_U, axis=1, keepdims=True)
_V = np.cross(_P, _U)
_V /= np.linalg.norm(_V, axis=1, keepdims=True)


def evaluate_scene(anim) -> None:
    """What rendering the scene's frames evaluates, without the store: render options, camera,
    lights, environment and the warp on a few surfels at the first, middle and last frame."""
    from srf import warps

    anim.render_options()
    fr = anim.frames
    frames = {fr.start, fr.stop - 1, (fr.start + fr.stop) // 2} if fr.start < fr.stop else {0}
    for f in sorted(frames):
        t = anim.time_of(f)
        anim.camera(t)
        anim.lights(t)
        anim.environment(t)
        if anim.warp is not None:
            d = warps.deform_surfels(anim.warp, _P, _U, _V, t)
            warps.check_degenerate(d, warps.describe(anim.warp), allow=anim.scene.render.allow_degenerate,
                                   warn=lambda m: None)


def _load_and_evaluate(path: Path) -> None:
    from srf.animate import load_scene

    anim = load_scene(path)
    evaluate_scene(anim)


def test_scene_bases_load_and_evaluate(tmp_path):
    """The unmutated bases are valid (and the TOML writer round-trips them)."""
    for name, doc in SCENE_BASES.items():
        text = dump_toml(doc)
        assert tomllib.loads(text) == doc, name
        f = tmp_path / f"{name}.toml"
        f.write_text(text)
        _load_and_evaluate(f)
    from srf.rig import Rig

    for name, doc in RIG_BASES.items():
        Rig.from_dict(copy.deepcopy(doc))


@_settings(300)
@given(data=st.data())
def test_scene_file(tmp_path_factory, data):
    """A mutated scene file loads and evaluates, or is refused with an SrfError of one line."""
    name = data.draw(st.sampled_from(sorted(SCENE_BASES)), label="base")
    doc = SCENE_BASES[name]
    n = data.draw(st.integers(0, 3), label="edits")
    for i in range(n):
        doc = data.draw(edits(doc, values=toml_values, allow_root=False, rename=True), label=f"edit {i}").apply(doc)
    raw = dump_toml(doc).encode("utf-8")
    if n == 0 or data.draw(st.integers(0, 3), label="corrupt?") == 0:
        raw = data.draw(corruptions, label="corruption").apply(raw)
    f = _scratch(tmp_path_factory) / "scene.toml"
    f.write_bytes(raw)
    with guarded(10):
        obeys_law(_load_and_evaluate, f)
