"""Pictures: tone mapping, contact sheets of a store's reflectance images, and the colours of
the renderer's visualizations (blending fields, splat anisotropy; paper Figs. 15 and 16).

Image files are written by :mod:`srf.files`."""

from __future__ import annotations

import numpy as np

from srf.errors import InputError


#: Exposures (stops) a user may ask for: 2^64 spans every float32 radiance a frame can hold.
MAX_EXPOSURE_EV = 64.0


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
        # one view per turntable step at most (rounding up to `steps` wraps to step 0)
        vs = [mid + n_el * (int(round(s)) % steps)
              for s in np.linspace(0, steps, min(views, steps), endpoint=False)]
    else:
        vs = [int(round(x)) for x in np.linspace(0, V - 1, min(views, V))]
    ls = [int(round(x)) for x in np.linspace(0, L - 1, lights)]
    from srf import budget

    # one view decoded at a time (all its lights), the chosen lights of every view kept
    budget.check_memory(f"a contact sheet of {len(vs)} views x {len(ls)} lights",
                        4.0 * 3 * H * W * (2 * L + 2 * len(vs) * (len(ls) + 2)))
    cells: list[list[np.ndarray]] = []
    masks = []
    for v in vs:
        imgs = codec.decode_view(store.code(v))  # (L, H, W, 3)
        m = store.mask(v)
        cells.append([imgs[j].copy() for j in ls])  # copies: the view's other lights are freed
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


# --------------------------------------------------------------------------------------------
# Visualizations
# --------------------------------------------------------------------------------------------


def palette(n: int, seed: int = 0) -> np.ndarray:
    """n random, well-saturated colors (n, 3) f32 in [0, 1]: random hues, saturation 0.6-1."""
    rng = np.random.default_rng(seed)
    h = rng.random(n)
    s = rng.uniform(0.6, 1.0, n)
    # HSV -> RGB with value 1
    k = (np.array([5.0, 3.0, 1.0])[None, :] + 6.0 * h[:, None]) % 6.0
    rgb = 1.0 - s[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return rgb.astype(np.float32)


def blend_colors(idx: np.ndarray, w: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """sum_k w[n, k] colors[idx[n, k]] over valid (idx >= 0) entries: (n, 3) f32."""
    valid = idx >= 0
    c = colors[np.where(valid, idx, 0)] * np.where(valid, w, 0.0)[..., None]
    return c.sum(axis=1).astype(np.float32)


#: Anisotropy color ramp over log2(ratio): 1:1 blue, 1:2 green, 1:4 and above red.
_ANISO_RAMP = np.array([[0.1, 0.25, 1.0], [0.1, 0.85, 0.2], [1.0, 0.1, 0.1]], np.float32)


def anisotropy_ratio(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ratio (n,) >= 1 of the principal axes of splats spanned by tangent axes u, v (n, 3):
    the singular values of [u v], from the eigenvalues of its 2 x 2 Gram matrix."""
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    a, b, c = (u * u).sum(1), (u * v).sum(1), (v * v).sum(1)
    m, d = 0.5 * (a + c), np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
    lo = np.maximum(m - d, 0.0)
    return np.sqrt((m + d) / np.maximum(lo, 1e-300))


def anisotropy_colors(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(n, 3) f32 colors of the splats' anisotropy: blue 1:1, green 1:2, red 1:4 and above,
    interpolated in log2 of the ratio."""
    x = np.clip(np.log2(anisotropy_ratio(u, v)), 0.0, 2.0)
    i = np.minimum(np.floor(x).astype(int), 1)
    t = (x - i)[:, None].astype(np.float32)
    return _ANISO_RAMP[i] * (1 - t) + _ANISO_RAMP[i + 1] * t
