"""Previews (the viewer's frames while dragging): ``Renderer.deform(subset=)`` deforms only some
surfels, exactly as the full deformation does there, and ``render(keep=, splat_scale=)`` draws
only those, with grown splats, close to the full frame."""

import numpy as np
import pytest

from srf.errors import InputError
from srf.render import Renderer
from srf.render.lights import PointLight
from srf.rig import Camera
from srf.store import SrfStore
from srf.warps import parse_warp


@pytest.fixture(scope="module")
def renderer(tiny_store):
    return Renderer(SrfStore.open(str(tiny_store)))


def test_subset_deformation_matches_the_full_one(renderer):
    warp = parse_warp("bend:angle=50")
    full = renderer.deform(warp, 0.0)
    idx = np.arange(0, len(renderer.surfels.p0), 3)
    sub = renderer.deform(warp, 0.0, subset=idx)
    for name in ("p", "u", "v", "J", "det"):
        assert np.array_equal(getattr(sub, name)[idx], getattr(full, name)[idx]), name
    assert sub.keep.sum() == len(idx) and sub.keep[idx].all()


def test_keep_and_splat_scale(renderer):
    cam = Camera.orbit(30.0, 15.0, 3.2, 32.0, 40, 40)  # surfels a few per pixel, as in a preview
    lights = [PointLight([1.6, -1.2, 1.4], [9.0, 7.0, 5.0])]
    N = len(renderer.surfels.p0)
    ref = renderer.render(cam, lights)
    same = renderer.render(cam, lights, keep=np.ones(N, bool), splat_scale=1.0)
    assert np.array_equal(ref.rgb, same.rgb) and np.array_equal(ref.alpha, same.alpha)
    keep = np.zeros(N, bool)
    keep[::3] = True
    thin = renderer.render(cam, lights, keep=keep)
    grown = renderer.render(cam, lights, keep=keep, splat_scale=2.2)
    assert thin.stats["surfels_active"] < 0.4 * ref.stats["surfels_active"]
    inside = ref.alpha > 0.99
    # a third of the surfels leave holes; grown splats close them and keep the look
    assert (grown.alpha[inside] > 0.9).mean() > (thin.alpha[inside] > 0.9).mean()
    # (0.93 on the doll whose arms hang further out, 0.97 before: the splats grown at the gap)
    assert (grown.alpha[inside] > 0.9).mean() > 0.92
    def err(f):
        return np.abs(f.rgb[inside] - ref.rgb[inside]).mean() / ref.rgb[inside].mean()

    assert err(grown) < err(thin)
    # the light is kept: each third of the tiny store's 663 surfels is a sample (+-20% here),
    # and the three interleaved previews together are the full frame's brightness
    ratios = []
    for off in range(3):
        k = np.zeros(N, bool)
        k[off::3] = True
        ratios.append(renderer.render(cam, lights, keep=k, splat_scale=2.2).rgb[inside].mean()
                      / ref.rgb[inside].mean())
    assert max(abs(r - 1) for r in ratios) < 0.25 and abs(np.mean(ratios) - 1) < 0.05, ratios
    with pytest.raises(InputError, match="keep"):
        renderer.render(cam, lights, keep=np.ones(N + 1, bool))
