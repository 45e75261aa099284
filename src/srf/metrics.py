"""Image comparison against ground truth (design §14: the evaluation protocol).

Both images are tone-mapped the same way: ``ldr = clip(srgb(k * hdr), 0, 1)`` with k chosen so
that the ground truth's 99.5th percentile over its object pixels maps to 1. Then

- PSNR (peak 1) and FLIP (LDR, flip-evaluator) over the ground truth's object mask,
- SSIM (scikit-image, Gaussian weights, sigma 1.5) over the bounding box of that mask.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from srf.viz import auto_exposure, to_ldr


@dataclass
class Scores:
    psnr_db: float
    ssim: float
    flip: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def exposure_of(gt_hdr: np.ndarray, mask: np.ndarray, percentile: float = 99.5) -> float:
    """k of the protocol: the ground truth's ``percentile`` over object pixels maps to 1."""
    m = np.broadcast_to((mask > 0.5)[..., None], gt_hdr.shape)
    return auto_exposure(gt_hdr, m, percentile)


def psnr_masked(a: np.ndarray, b: np.ndarray, mask: np.ndarray, peak: float = 1.0) -> float:
    """PSNR over pixels where mask is set (all channels)."""
    m = mask > 0.5
    if not m.any():
        return float("nan")
    mse = float(np.mean((np.asarray(a, np.float64)[m] - np.asarray(b, np.float64)[m]) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(peak * peak / mse))


# side of SSIM's Gaussian window (sigma 1.5: skimage's 2 * int(3.5 * sigma + 0.5) + 1)
_SSIM_WIN = 11


def _span(lo: int, hi: int, n: int, w: int) -> tuple[int, int]:
    """[lo, hi) grown about its centre to at least w (and shifted) inside [0, n)."""
    if hi - lo >= w:
        return lo, hi
    lo = max(0, min(lo - (w - (hi - lo)) // 2, n - w))
    return lo, lo + w


def _bbox(mask: np.ndarray, shape) -> tuple[int, int, int, int]:
    """The mask's bounding box, grown to SSIM's window (the image must be that large)."""
    ys, xs = np.nonzero(mask > 0.5)
    y0, y1 = _span(int(ys.min()), int(ys.max()) + 1, shape[0], _SSIM_WIN)
    x0, x1 = _span(int(xs.min()), int(xs.max()) + 1, shape[1], _SSIM_WIN)
    return y0, y1, x0, x1


def ssim_map(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> tuple[float, np.ndarray]:
    """SSIM over the mask's bounding box: (mean over the box, (H, W) per-pixel map, NaN outside
    the box; the per-pixel values are the mean over channels)."""
    from skimage.metrics import structural_similarity

    out = np.full(mask.shape, np.nan)
    if not (mask > 0.5).any() or min(mask.shape) < _SSIM_WIN:  # no SSIM below its window's size
        return float("nan"), out
    y0, y1, x0, x1 = _bbox(mask, a.shape)
    mean, full = structural_similarity(
        a[y0:y1, x0:x1], b[y0:y1, x0:x1], channel_axis=-1, data_range=1.0,
        gaussian_weights=True, sigma=1.5, use_sample_covariance=False, full=True)
    out[y0:y1, x0:x1] = full.mean(axis=-1)
    return float(mean), out


def ssim_bbox(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    return ssim_map(a, b, mask)[0]


def flip_map(gt_ldr: np.ndarray, test_ldr: np.ndarray) -> np.ndarray:
    """Per-pixel LDR FLIP error (H, W) (inputs sRGB-encoded in [0, 1])."""
    import flip_evaluator as flip

    err, _, _ = flip.evaluate(np.ascontiguousarray(gt_ldr, np.float32),
                              np.ascontiguousarray(test_ldr, np.float32), "LDR",
                              applyMagma=False, computeMeanError=False)
    err = np.asarray(err)
    return err[..., 0] if err.ndim == 3 else err


def flip_masked(gt_ldr: np.ndarray, test_ldr: np.ndarray, mask: np.ndarray) -> float:
    """Mean LDR FLIP error over the mask (inputs sRGB-encoded in [0, 1])."""
    m = mask > 0.5
    if not m.any():
        return float("nan")
    return float(np.mean(flip_map(gt_ldr, test_ldr)[m]))


def compare_regions(gt_hdr: np.ndarray, test_hdr: np.ndarray, mask: np.ndarray,
                    regions: dict[str, np.ndarray], k: float | None = None) -> dict[str, Scores]:
    """Scores over the whole mask (key ``"all"``) and over each region (H, W) bool within it,
    e.g. one per material class. The exposure k and the SSIM/FLIP maps are those of the whole
    image: PSNR is over the region's pixels, SSIM and FLIP the means of their per-pixel maps
    there (SSIM's map over the mask's bounding box). Empty regions are left out."""
    if k is None:
        k = exposure_of(gt_hdr, mask)
    g = to_ldr(gt_hdr, k)
    t = to_ldr(np.nan_to_num(test_hdr, nan=0.0, posinf=0.0, neginf=0.0), k)
    m = mask > 0.5
    ssim_all, smap = ssim_map(g, t, mask)
    fmap = flip_map(g, t)
    out = {"all": Scores(psnr_db=psnr_masked(g, t, m), ssim=ssim_all,
                         flip=float(np.mean(fmap[m])) if m.any() else float("nan"))}
    for name, r in regions.items():
        sel = m & np.asarray(r, bool)
        if sel.any():
            out[name] = Scores(psnr_db=psnr_masked(g, t, sel), ssim=float(np.nanmean(smap[sel])),
                               flip=float(np.mean(fmap[sel])))
    return out


def compare(gt_hdr: np.ndarray, test_hdr: np.ndarray, mask: np.ndarray,
            k: float | None = None) -> Scores:
    """Scores of ``test_hdr`` against ``gt_hdr`` (both (H, W, 3) linear) over ``mask`` (H, W)."""
    if k is None:
        k = exposure_of(gt_hdr, mask)
    g = to_ldr(gt_hdr, k)
    t = to_ldr(np.nan_to_num(test_hdr, nan=0.0, posinf=0.0, neginf=0.0), k)
    return Scores(psnr_db=psnr_masked(g, t, mask), ssim=ssim_bbox(g, t, mask),
                  flip=flip_masked(g, t, mask))
