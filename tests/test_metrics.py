"""Metrics on small images and small masks: SSIM needs its 11-pixel window inside the image."""

import numpy as np

from srf.metrics import ssim_map


def test_ssim_on_a_tiny_mask_near_the_border_is_defined():
    rng = np.random.default_rng(0)
    a = rng.random((32, 32, 3))
    m = np.zeros((32, 32))
    m[0:2, 30:32] = 1  # a 2x2 object in a corner: the window is shifted inside the image
    s, full = ssim_map(a, a, m)
    assert s == 1.0 and np.isfinite(full).sum() == 11 * 11
    s2, _ = ssim_map(a, np.clip(a + 0.2 * rng.standard_normal(a.shape), 0, 1), m)
    assert 0 < s2 < 1


def test_ssim_is_nan_below_its_window():
    a = np.ones((8, 8, 3))
    s, full = ssim_map(a, a, np.ones((8, 8)))
    assert np.isnan(s) and np.isnan(full).all()
