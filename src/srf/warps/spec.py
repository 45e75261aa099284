"""Warps by name (design §8, docs/warps.md): the registry :data:`WARPS`, construction from
parameters, the command-line syntax ``name:key=value,...``, JSON / TOML warp files, and
descriptions for messages and ``--help``.

Command line syntax (shell-safe, nothing to quote)::

    rigid:axis=0/0/1,angle=30,center=0/0/0.1       vectors: components joined by '/'
    twist:rate=0@0,90@1                            keyframes: value@time, joined by ','
    rigid:translate=0/0/0@0,0.2/0/0@1              keyframed vector
    stretch:axis=y,factor=2                        axes also as x, y, z, -x, -y, -z
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np

from srf.errors import InputError
from srf.files import read_text
from srf.warps.base import Compose, Identity, Warp
from srf.warps.library import FFD, RBF, Bend, Rigid, Scale, Shear, Sinusoid, Stretch, Taper, Twist
from srf.warps.params import Keyframes, fmt, where_of
from srf.warps.skinning import Skin

#: Warps one stack may compose (command line and files together count per source).
MAX_WARPS = 64

# Registry, construction, parsing
# --------------------------------------------------------------------------------------------

#: The warp library: registry name -> class.
WARPS: dict[str, type] = {c.name: c for c in (Identity, Rigid, Scale, Stretch, Shear, Twist, Bend,
                                               Taper, Sinusoid, FFD, RBF, Skin)}


def build_warp(name: str, params: dict | None = None) -> Warp:
    """The warp ``name`` of :data:`WARPS` with ``params`` (CLI strings or JSON/TOML values);
    InputError naming the warp and key for unknown names, keys and bad values."""
    name = str(name).strip().lower()
    if name not in WARPS:
        raise InputError(f"unknown warp {name!r}; choose one of {', '.join(WARPS)}")
    params = dict(params or {})
    if "name" in params:
        raise InputError(f"{where_of(name)}: key 'name' given twice")
    return WARPS[name](**params)


def parse_warp(spec: str) -> Warp:
    """A warp from its command line form ``name:key=value,key=value`` (module docstring).

    Vectors are ``x/y/z``; keyframes ``value@time`` items joined by ``,`` (an item without '='
    continues the previous key's value): ``rigid:angle=0@0,90@1,axis=0/0/1``.
    """
    spec = str(spec).strip()
    name, _, rest = spec.partition(":")
    name = name.strip().lower()
    if not name:
        raise InputError(f"a warp spec needs a name (name:key=value,...), got {spec!r}")
    if name not in WARPS:
        raise InputError(f"unknown warp {name!r}; choose one of {', '.join(WARPS)}")
    params: dict[str, str] = {}
    last = None
    if rest.strip():
        for tok in rest.split(","):
            if "=" in tok:
                key, _, val = tok.partition("=")
                key = key.strip().lower()
                if not key:
                    raise InputError(f"{where_of(name)}: empty key in {spec!r}")
                if key in params:
                    raise InputError(f"{where_of(name)}: key {key!r} given twice")
                params[key] = val.strip()
                last = key
            elif last is not None and tok.strip():
                params[last] += "," + tok.strip()
            else:
                raise InputError(f"{where_of(name)}: expected key=value, got {tok!r} in {spec!r}")
    return build_warp(name, params)


def parse_warps(specs) -> Warp:
    """Warps of command line specs composed in order; :class:`Identity` for none, the warp
    itself for one."""
    specs = list(specs)
    if len(specs) > MAX_WARPS:
        raise InputError(f"{len(specs)} warps, more than srf composes ({MAX_WARPS})")
    ws = [parse_warp(s) for s in specs]
    if not ws:
        return Identity()
    return ws[0] if len(ws) == 1 else Compose(ws)


def warps_from_dict(doc, source: str = "warps") -> Warp:
    """Warps of a parsed file ``{"warp": [{"name": ..., key: value}, ...]}`` composed in order."""
    if isinstance(doc, list):
        doc = {"warp": doc}
    if not isinstance(doc, dict) or "warp" not in doc:
        raise InputError(f"{source}: expected a list of warps under 'warp' ([[warp]] in TOML)")
    extra = [k for k in doc if k not in ("warp", "srf_warps")]
    if extra:
        raise InputError(f"{source}: unknown top-level key {extra[0]!r} (expected 'warp')")
    if doc.get("srf_warps", 1) != 1:
        raise InputError(f"{source}: unsupported srf_warps version {doc['srf_warps']!r} (expected 1)")
    items = doc["warp"]
    if isinstance(items, dict):
        items = [items]
    if not isinstance(items, list):
        raise InputError(f"{source}: 'warp' must be a list of tables")
    if len(items) > MAX_WARPS:
        # every warp of a stack runs on every surfel of every frame
        raise InputError(f"{source}: {len(items)} warps, more than srf composes ({MAX_WARPS})")
    ws = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "name" not in item:
            raise InputError(f"{source}: warp #{i + 1} needs a 'name'")
        params = dict(item)
        name = params.pop("name")
        try:
            ws.append(build_warp(name, params))
        except InputError as e:
            raise InputError(f"{source}: warp #{i + 1}: {e}") from None
    if not ws:
        return Identity()
    return ws[0] if len(ws) == 1 else Compose(ws)


def load_warps(path) -> Warp:
    """Warps of a JSON or TOML file, composed in order (docs/warps.md)::

        [[warp]]                      {"warp": [{"name": "bend", "angle": 45},
        name = "bend"                           {"name": "rigid", "angle": [[0, 0], [1, 90]]}]}
        angle = 45

    Keyframes are ``[[t, v], ...]``. Errors name the file, the warp and the key.
    """
    path = Path(path)
    text = read_text(path, "warp file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml" or (suffix != ".json" and not text.lstrip().startswith(("{", "["))):
            doc = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not valid {'TOML' if suffix == '.toml' else 'JSON/TOML'}: {e}") from None
    except RecursionError:
        raise InputError(f"{path}: nests too deeply") from None
    try:
        return warps_from_dict(doc, str(path))
    except RecursionError:
        raise InputError(f"{path}: nests too deeply") from None


def describe(warp) -> str:
    """A one-line description for logs: ``bend(angle=60)`` or ``rigid(...) then twist(...)``."""
    if isinstance(warp, Compose):
        return " then ".join(describe(w) for w in warp.warps) if warp.warps else "identity"
    name = getattr(warp, "name", type(warp).__name__)
    params = getattr(warp, "params", None)
    if not params:
        return str(name)

    def show(v):
        if isinstance(v, list):
            return f"[{len(v)} items]"
        if isinstance(v, np.ndarray):
            return f"array{v.shape}"
        return fmt(v) if not isinstance(v, Keyframes) else repr(v)

    return f"{name}(" + ", ".join(f"{k}={show(v)}" for k, v in params.items()) + ")"


def warp_help(name: str | None = None) -> str:
    """The library, or one warp's parameters, as text (for ``--help`` style listings)."""
    if name is None:
        return "\n".join(f"{n:9s} {c.summary}" for n, c in WARPS.items())
    if name not in WARPS:
        raise InputError(f"unknown warp {name!r}; choose one of {', '.join(WARPS)}")
    c = WARPS[name]
    lines = [f"{name}: {c.summary}"]
    for k, s in c.PARAMS.items():
        d = "" if s.default is None else f" (default {fmt(s.default)})"
        r = f" [{s.range_text()}]" if s.range_text() else ""
        lines.append(f"  {k:12s} {s.kind:6s} {s.doc}{d}{r}")
    return "\n".join(lines)


