"""Output files written atomically; EXR and text inputs read with their limits.

Every writer renders into a temporary sibling ``NAME.tmp`` and renames it over ``NAME`` only
when complete, so a failed or interrupted write never leaves a file that looks valid; a write
that fails is an InputError with one line.
"""

from __future__ import annotations

import hashlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from srf.errors import InputError

__all__ = ["atomic", "write_text", "write_png", "write_exr", "read_exr", "check_exr_fits", "read_text",
           "MAX_TEXT_BYTES"]

#: Text inputs (rig, camera, scene and warp files) larger than this are refused before they are
#: read: parsing one costs many times its size in memory.
MAX_TEXT_BYTES = 64 << 20


def read_text(path: str | Path, what: str) -> str:
    """The UTF-8 text of an input file; InputError (one line) when it is missing, unreadable,
    not UTF-8 or larger than :data:`MAX_TEXT_BYTES`."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if p.is_dir():
            raise InputError(f"{what} {p} is a folder, not a file")
        if size > MAX_TEXT_BYTES:
            raise InputError(f"{what} {p} is larger than {MAX_TEXT_BYTES >> 20} MB")
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"no such {what}: {p}") from None
    except OSError as e:
        raise InputError(f"cannot read {what} {p}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise InputError(f"{what} {p} is not UTF-8 text") from None


def file_digest(path: str | Path) -> str:
    """The SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_json(path: str | Path, what: str):
    """The parsed JSON of an input file; InputError (one line) as :func:`read_text`, and for
    invalid or too deeply nested JSON."""
    import json

    text = read_text(path, what)
    try:
        return json.loads(text)
    except ValueError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    except RecursionError:
        raise InputError(f"{path}: nested too deeply") from None


@contextmanager
def atomic(path: str | Path, mkdir: bool = False):
    """Yield a temporary sibling of ``path`` to write; rename it over ``path`` on success,
    delete it on failure (an OSError, or any error of an image codec, becomes an InputError
    naming the path). ``mkdir``: create the folder first."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        if mkdir:
            path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        tmp.replace(path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise InputError(f"cannot write {path}: {e.strerror or e}") from None
    except InputError:
        tmp.unlink(missing_ok=True)
        raise
    except Exception as e:  # image codecs raise their own types on bad data
        tmp.unlink(missing_ok=True)
        raise InputError(f"cannot write {path}: {e}") from None


def write_text(path: str | Path, text: str) -> Path:
    """Write a text file (a report, a manifest) atomically; the folder is created."""
    with atomic(path, mkdir=True) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_png(path: str | Path, ldr: np.ndarray, alpha: np.ndarray | None = None) -> None:
    """Write an LDR image (H, W, 3) in [0, 1] (optionally with alpha (H, W)) as 8-bit PNG."""
    from PIL import Image

    from srf.viz import to_uint8

    img = to_uint8(ldr)
    if alpha is not None:
        img = np.concatenate([img, to_uint8(alpha)[..., None]], axis=-1)
    with atomic(path, mkdir=True) as tmp:
        Image.fromarray(img).save(tmp, format="PNG")


def write_exr(path: str | Path, rgb: np.ndarray, alpha: np.ndarray | None = None,
              depth: np.ndarray | None = None) -> None:
    """Write linear HDR (H, W, 3) (+ alpha (H, W), + depth (H, W) as channel Z, 0 where
    infinite) as a float32 ZIP EXR."""
    import OpenEXR

    rgb = np.ascontiguousarray(rgb, np.float32)
    channels: dict[str, np.ndarray] = {}
    if alpha is not None:
        channels["RGBA"] = np.ascontiguousarray(np.concatenate([rgb, alpha[..., None]], -1), np.float32)
    else:
        channels["RGB"] = rgb
    if depth is not None:
        channels["Z"] = np.ascontiguousarray(np.where(np.isfinite(depth), depth, 0.0), np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic(path, mkdir=True) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))


def check_exr_fits(path: str | Path) -> None:
    """InputError (srf.budget) when reading the EXR at ``path`` would pass the memory limit:
    its pixels as float32 and a copy or two on the way, from the header alone (a damaged
    header raises OpenEXR's own error)."""
    import OpenEXR

    from srf import budget

    with OpenEXR.File(str(path), header_only=True) as f:
        (x0, y0), (x1, y1) = f.header()["dataWindow"]
        n_ch = len(f.header().get("channels", [])) or 4
    w, h = float(x1) - float(x0) + 1, float(y1) - float(y0) + 1
    budget.check_memory(f"reading the {w:.0f}x{h:.0f} EXR {Path(path).name}", 3.0 * 4 * n_ch * w * h)


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """Channels of an EXR file by name (e.g. 'RGBA' (H, W, 4), 'Z' (H, W)), float32."""
    import OpenEXR

    check_exr_fits(path)
    with OpenEXR.File(str(path)) as f:
        return {k: np.asarray(v.pixels, np.float32) for k, v in f.channels().items()}
