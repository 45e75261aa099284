"""Tone mapping and picture output (contact sheets of a store's reflectance images)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from srf.errors import InputError


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1 piecewise curve)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def auto_exposure(hdr: np.ndarray, mask: np.ndarray | None = None, percentile: float = 99.5) -> float:
    """Scale k so that the ``percentile`` of ``hdr`` over ``mask`` pixels maps to 1."""
    vals = hdr[mask > 0] if mask is not None else hdr
    vals = np.asarray(vals, np.float64).ravel()
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return 1.0
    p = float(np.percentile(vals, percentile))
    return 1.0 / p if p > 0 else 1.0


def to_ldr(hdr: np.ndarray, k: float = 1.0) -> np.ndarray:
    """``clip(srgb(k * hdr), 0, 1)`` as float32, any shape (..., 3)."""
    return srgb_encode(np.asarray(hdr, np.float64) * k).astype(np.float32)


def to_uint8(ldr: np.ndarray) -> np.ndarray:
    return np.clip(np.round(ldr * 255.0), 0, 255).astype(np.uint8)


def write_text(path: str | Path, text: str) -> Path:
    """Write a text file (a report, a manifest) atomically: a temporary sibling, then a rename;
    the folder is created. InputError with one line when it cannot be written."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        tmp.replace(path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise InputError(f"cannot write {path}: {e.strerror or e}") from None
    return path


def write_png(path: str | Path, ldr: np.ndarray, alpha: np.ndarray | None = None) -> None:
    """Write an LDR image (H, W, 3) in [0, 1] (optionally with alpha (H, W)) as 8-bit PNG.

    Written to a temporary sibling and renamed, so a failed write leaves no valid-looking file.
    """
    from PIL import Image

    path = Path(path)
    img = to_uint8(ldr)
    if alpha is not None:
        img = np.concatenate([img, to_uint8(alpha)[..., None]], axis=-1)
    tmp = path.with_name(path.name + ".tmp")
    try:
        Image.fromarray(img).save(tmp, format="PNG")
        tmp.replace(path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise InputError(f"cannot write {path}: {e.strerror or e}") from None


def contact_sheet(store, views: int = 4, lights: int = 6, gap: int = 2) -> np.ndarray:
    """A grid of a store's reflectance images, decoded from its codes.

    Rows are ``views`` views spread over the rig (at its middle camera elevation where the rig
    is a turntable); columns are ``lights`` lights spread over the light set, then the mask.
    One exposure for the whole sheet (the 99.5th percentile over object pixels maps to white).
    Returns (rows * (H + gap) - gap, cols * (W + gap) - gap, 3) float32 LDR in [0, 1].
    """
    from srf import codec

    V, L, H, W = store.n_views, store.n_lights, store.height, store.width
    tt = store.rig.meta.get("turntable")
    if tt:
        n_el = len(tt["camera_elevations_deg"])
        mid = n_el // 2
        steps = V // n_el
        vs = [mid + n_el * int(round(s)) for s in np.linspace(0, steps, views, endpoint=False)]
    else:
        vs = [int(round(x)) for x in np.linspace(0, V - 1, views)]
    ls = [int(round(x)) for x in np.linspace(0, L - 1, lights)]
    cells: list[list[np.ndarray]] = []
    masks = []
    for v in vs:
        imgs = codec.decode_view(store.code(v))  # (L, H, W, 3)
        m = store.mask(v)
        cells.append([imgs[j] for j in ls])
        masks.append(m)
    vals = np.concatenate([img[m > 0].ravel() for row, m in zip(cells, masks) for img in row])
    k = auto_exposure(vals, percentile=97.0)  # highlights may clip; the materials stay readable
    rows, cols = len(vs), len(ls) + 1
    sheet = np.full((rows * (H + gap) - gap, cols * (W + gap) - gap, 3), 0.18, np.float32)
    for r in range(rows):
        for c in range(cols):
            y, x = r * (H + gap), c * (W + gap)
            if c < len(ls):
                sheet[y:y + H, x:x + W] = to_ldr(cells[r][c], k)
            else:
                sheet[y:y + H, x:x + W] = masks[r][..., None]
    return sheet


def filmic(x: np.ndarray) -> np.ndarray:
    """A filmic shoulder (Narkowicz's fit of the ACES curve) on linear values >= 0 -> [0, 1]."""
    x = np.maximum(np.asarray(x, np.float64), 0.0)
    return np.clip((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0)


def tonemap(hdr: np.ndarray, exposure_ev: float = 0.0, curve: str = "clip") -> np.ndarray:
    """Linear HDR (..., 3) -> sRGB-encoded LDR in [0, 1]: scale by 2**exposure_ev, then either
    clip ("clip") or the filmic shoulder ("filmic"), then the sRGB curve."""
    x = np.asarray(hdr, np.float64) * (2.0 ** exposure_ev)
    if curve == "filmic":
        x = filmic(x)
    elif curve != "clip":
        raise InputError(f"unknown tone curve {curve!r} (choose clip or filmic)")
    return srgb_encode(x).astype(np.float32)


def write_exr(path: str | Path, rgb: np.ndarray, alpha: np.ndarray | None = None,
              depth: np.ndarray | None = None) -> None:
    """Write linear HDR (H, W, 3) (+ alpha, + depth as channel Z) as a float32 ZIP EXR.

    Written to a temporary sibling and renamed, so a failed write leaves no valid-looking file.
    """
    import OpenEXR

    path = Path(path)
    rgb = np.ascontiguousarray(rgb, np.float32)
    channels: dict[str, np.ndarray] = {}
    if alpha is not None:
        channels["RGBA"] = np.ascontiguousarray(np.concatenate([rgb, alpha[..., None]], -1), np.float32)
    else:
        channels["RGB"] = rgb
    if depth is not None:
        channels["Z"] = np.ascontiguousarray(np.where(np.isfinite(depth), depth, 0.0), np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    tmp = path.with_name(path.name + ".tmp")
    try:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))
        tmp.replace(path)
    except Exception as e:
        tmp.unlink(missing_ok=True)
        raise InputError(f"cannot write {path}: {e}") from None


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """Channels of an EXR file by name (e.g. 'RGBA' (H, W, 4), 'Z' (H, W)), float32."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return {k: np.asarray(v.pixels, np.float32) for k, v in f.channels().items()}
