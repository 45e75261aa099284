"""Image comparison against ground truth (DESIGN section 14; the issues' accuracy protocol).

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


def ssim_bbox(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    from skimage.metrics import structural_similarity

    ys, xs = np.nonzero(mask > 0.5)
    if ys.size == 0:
        return float("nan")
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    # the Gaussian window needs at least 7 pixels per side
    pad = max(0, 7 - (y1 - y0), 7 - (x1 - x0))
    y0, x0 = max(0, y0 - pad), max(0, x0 - pad)
    y1, x1 = min(a.shape[0], y1 + pad), min(a.shape[1], x1 + pad)
    return float(structural_similarity(
        a[y0:y1, x0:x1], b[y0:y1, x0:x1], channel_axis=-1, data_range=1.0,
        gaussian_weights=True, sigma=1.5, use_sample_covariance=False))


def flip_masked(gt_ldr: np.ndarray, test_ldr: np.ndarray, mask: np.ndarray) -> float:
    """Mean LDR FLIP error over the mask (inputs sRGB-encoded in [0, 1])."""
    import flip_evaluator as flip

    m = mask > 0.5
    if not m.any():
        return float("nan")
    err, _, _ = flip.evaluate(np.ascontiguousarray(gt_ldr, np.float32),
                              np.ascontiguousarray(test_ldr, np.float32), "LDR",
                              applyMagma=False, computeMeanError=False)
    err = np.asarray(err)
    if err.ndim == 3:
        err = err[..., 0]
    return float(np.mean(err[m]))


def compare(gt_hdr: np.ndarray, test_hdr: np.ndarray, mask: np.ndarray,
            k: float | None = None) -> Scores:
    """Scores of ``test_hdr`` against ``gt_hdr`` (both (H, W, 3) linear) over ``mask`` (H, W)."""
    if k is None:
        k = exposure_of(gt_hdr, mask)
    g = to_ldr(gt_hdr, k)
    t = to_ldr(np.nan_to_num(test_hdr, nan=0.0, posinf=0.0, neginf=0.0), k)
    return Scores(psnr_db=psnr_masked(g, t, mask), ssim=ssim_bbox(g, t, mask),
                  flip=flip_masked(g, t, mask))
