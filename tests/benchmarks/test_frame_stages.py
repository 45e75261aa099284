"""pytest-benchmark cases of the frame's hot stages on the tiny store and synthetic inputs.

``make test`` runs them once each with timing disabled (``--benchmark-disable`` in
pyproject.toml: a smoke test of the code path). To measure:

    .venv/bin/python -m pytest tests/benchmarks --benchmark-enable --benchmark-warmup=on

Numba compiles (or loads from its cache) during the warm-up rounds, so the figures are run
time only; ``srf bench`` reports compile time apart.
"""

from __future__ import annotations

import numpy as np
import pytest

from srf import warps
from srf.render import Renderer, RenderOptions, splat, ulr
from srf.render.lights import PointLight
from srf.rig import Camera, get_preset
from srf.store import SrfStore

LIGHTS = [PointLight((1.6, -1.2, 1.4), (9.0, 7.0, 5.0)), PointLight((-1.4, 1.6, 0.8), (2.0, 3.0, 7.0))]


@pytest.fixture(scope="module")
def renderer(tiny_store):
    return Renderer(SrfStore.open(tiny_store, require=("acquire", "codes", "impostor")),
                    RenderOptions(naive_stats=False))


def test_frame_deformed(benchmark, renderer):
    cam = Camera.orbit(40, 20, 3.6, 32, 128, 128)
    warp = warps.parse_warp("sinusoid:speed=0.5")

    def frame():
        return renderer.render(cam, LIGHTS, deformed=renderer.deform(warp, 0.3))

    f = benchmark(frame)
    assert (f.alpha > 0.5).sum() > 1000 and np.isfinite(f.rgb).all()


def test_camera_weights(benchmark):
    rig = get_preset("demo").rig()
    rng = np.random.default_rng(0)
    n = 50_000
    p = rng.normal(size=(n, 3)) * 0.3
    v = rng.normal(size=(n, 3))
    vis = np.full((n, (rig.n_views + 7) // 8), 255, np.uint8)
    cb = benchmark(ulr.camera_weights, p, v, rig, vis, k=4)
    np.testing.assert_allclose(cb.w.sum(axis=1)[cb.cam[:, 0] >= 0], 1.0, rtol=1e-5)


def test_splat(benchmark):
    rng = np.random.default_rng(1)
    n = 100_000
    cam = Camera.orbit(30, 20, 3.2, 32, 512, 512)
    p = rng.uniform(-0.5, 0.5, (n, 3)).astype(np.float32)
    u = np.tile(np.float32([0.004, 0, 0]), (n, 1))
    v = np.tile(np.float32([0, 0, 0.004]), (n, 1))
    c = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    img = benchmark(splat.splat, cam, p, u, v, c, lowpass_px=0.3, cull_backfaces=False)
    assert img.alpha.max() > 0.5
