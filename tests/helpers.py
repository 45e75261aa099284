"""Helpers shared by test modules."""

import datetime as dt
import math
import re

import pytest

from srf.errors import InputError


def one_line_error(fn, *args, match=None, **kw) -> str:
    """Call fn, expect an InputError whose message matches and is one non-empty line; return it."""
    with pytest.raises(InputError, match=match) as ei:
        fn(*args, **kw)
    msg = str(ei.value)
    assert msg and "\n" not in msg
    return msg


# TOML writing (tomllib only reads): scene files built in tests

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k) -> str:
    k = str(k)
    return k if _BARE.match(k) else _toml_str(k)


def toml_value(v) -> str:
    if hasattr(v, "depth") and hasattr(v, "leaf"):  # a value nested depth lists deep
        return "[" * v.depth + toml_value(v.leaf) + "]" * v.depth
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        r = repr(v)
        return r if any(c in r for c in ".en") else r + ".0"
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (dt.datetime, dt.date, dt.time)):
        return v.isoformat()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    if v is None:
        return '""'  # TOML has no null
    raise AssertionError(type(v))


def dump_toml(doc: dict) -> str:
    """A TOML document: scalars and arrays first, then [tables], then [[arrays of tables]];
    anything deeper inline."""
    lines = []
    tables, arrays = [], []
    for k, v in doc.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {toml_value(v)}")
    for k, v in tables:
        lines += ["", f"[{_toml_key(k)}]"] + [f"{_toml_key(a)} = {toml_value(b)}" for a, b in v.items()]
    for k, v in arrays:
        for item in v:
            lines += ["", f"[[{_toml_key(k)}]]"] + [f"{_toml_key(a)} = {toml_value(b)}" for a, b in item.items()]
    return "\n".join(lines) + "\n"
