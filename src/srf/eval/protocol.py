"""The evaluation protocol shared by the suites (design §14): ground truth from the virtual light
stage, the LDR scoring, per-material-class regions, error maps and JSON-safe records.

Scoring (:func:`srf.metrics.compare`): both images tone-mapped with the ground truth's exposure
k (its 99.5th percentile over object pixels -> 1), ``ldr = clip(srgb(k hdr), 0, 1)``; PSNR and
FLIP over the ground truth's object mask, SSIM (Gaussian, sigma 1.5) over the mask's bounding
box. Per material class the same over the class's pixels (:func:`class_regions`).

The truth needs the store's scene: a builtin scene recorded in ``attrs["scene"]``
(:func:`scene_of`), rendered by the stage with the renderer's lights converted
(:func:`stage_lights`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from srf.errors import InputError, StoreError
from srf.render.lights import DirectionalLight, PointLight
from srf.rig import Camera

__all__ = ["ProgressFn", "num", "num_dict", "jsonable", "scene_of", "stage_lights",
           "GroundTruth", "class_regions", "per_class_psnr", "error_map"]

#: progress(what, done, total)
ProgressFn = Callable[[str, int, int], None]


def num(x):
    """JSON-friendly numbers: numpy scalars/arrays to Python, non-finite to None."""
    if x is None:
        return None
    if isinstance(x, np.ndarray):
        return num(x.tolist())
    if isinstance(x, (list, tuple)):
        return [num(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    return x


def num_dict(d: dict) -> dict:
    return {str(k): (num(v) if not isinstance(v, (str, dict)) else v) for k, v in d.items()}



def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (str, type(None))):
        return x
    return num(x)



# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


def scene_of(store):
    """(name, Scene) of the stage scene a store shows (a builtin scene or a recorded user
    mesh); StoreError for an import of a real capture, which has no ground truth."""
    from srf.capture.scenes import stage_scene
    from srf.errors import SceneError

    try:
        return stage_scene(store)
    except SceneError as e:
        raise StoreError(str(e)) from None


def stage_lights(lights):
    """The light stage's lights (``srf.capture.stage``) for renderer lights: a list of
    :class:`DirectionalLight` or a list of :class:`PointLight` of one attenuation."""
    from srf.capture.stage import DirectionalLights, PointLights

    lights = list(lights)
    if lights and all(isinstance(x, DirectionalLight) for x in lights):
        return DirectionalLights(np.stack([x.direction for x in lights]), np.stack([x.rgb for x in lights]))
    if lights and all(isinstance(x, PointLight) for x in lights):
        att = {tuple(np.asarray(x.attenuation).tolist()) for x in lights}
        if len(att) != 1:
            raise InputError("the stage renders point lights of one attenuation per call")
        return PointLights(np.stack([x.position for x in lights]), np.stack([x.rgb for x in lights]),
                           attenuation=att.pop())
    raise InputError("the stage renders a list of directional lights or a list of point lights")


class GroundTruth:
    """Light-stage renders of the scene; remembers each camera's coverage and material ids (the
    reference of ``env_paths`` is a render, but its mask comes from the stage)."""

    def __init__(self, scene, spp: int, settings: dict | None = None):
        from srf.capture.stage import stage_for

        self.stage = stage_for(scene, settings, spp)  # the backend that captured the store
        self._masks: dict[bytes, np.ndarray] = {}

    def render(self, cam: Camera, lights):
        """The stage's image (``srf.capture.stage`` result, lights combined) of ``cam`` under
        ``lights``: stage lights, or renderer lights (:func:`stage_lights`)."""
        if isinstance(lights, (list, tuple)):
            lights = stage_lights(lights)
        img = self.stage.render(cam, lights, combine=True)
        self._masks[cam_key(cam)] = (img.mask, img.material)
        return img

    def mask(self, cam: Camera) -> np.ndarray:
        """The object's coverage from ``cam`` (rendered under one light when not seen yet)."""
        from srf.capture.stage import DirectionalLights

        key = cam_key(cam)
        if key not in self._masks:
            self.render(cam, DirectionalLights(np.array([[0.0, 0.0, 1.0]])))
        return self._masks[key][0]

    def material(self, cam: Camera) -> np.ndarray:
        """Material index (H, W) of the pixel centers seen by ``cam`` (-1 on background)."""
        self.mask(cam)
        return self._masks[cam_key(cam)][1]


def cam_key(cam: Camera) -> bytes:
    size = np.array([cam.width, cam.height])
    return cam.K.tobytes() + cam.R.tobytes() + cam.t.tobytes() + size.tobytes()


# --------------------------------------------------------------------------------------------
# Regions and error maps
# --------------------------------------------------------------------------------------------


def class_regions(scene, material: np.ndarray) -> dict[str, np.ndarray]:
    """Material class -> (H, W) bool: the pixels whose material id (``material`` (H, W) i4, -1
    on the background) belongs to that class of ``scene``, classes in the scene's order."""
    classes = scene.material_classes
    return {c: np.isin(material, [i for i, k in enumerate(classes) if k == c])
            for c in dict.fromkeys(classes)}


def per_class_psnr(ref, test, mask, material, k, scene) -> dict:
    """PSNR (the LDR protocol) and pixel count per material class over the mask; classes
    without pixels are left out."""
    from srf.metrics import psnr_masked
    from srf.viz import to_ldr

    g = to_ldr(ref, k)
    t = to_ldr(np.nan_to_num(test, nan=0.0, posinf=0.0, neginf=0.0), k)
    out = {}
    for cls, region in class_regions(scene, material).items():
        sel = (mask > 0.5) & region
        n = int(np.count_nonzero(sel))
        if n:
            out[cls] = {"psnr_db": num(psnr_masked(g, t, sel)), "pixels": n}
    return out


# anchors of a perceptually ordered dark-to-bright map (black, purple, orange, pale yellow)
_CMAP = np.array([[0.0, 0.0, 0.02], [0.30, 0.06, 0.45], [0.72, 0.21, 0.47], [0.98, 0.55, 0.25],
                  [0.99, 0.99, 0.75]])


def error_map(gt_ldr: np.ndarray, test_ldr: np.ndarray, mask: np.ndarray, full_scale: float = 0.2
              ) -> np.ndarray:
    """(H, W, 3) colored image of the mean absolute LDR difference over channels, black outside
    the mask; the brightest color is an error of ``full_scale`` or more."""
    e = np.abs(np.asarray(gt_ldr, np.float64) - np.asarray(test_ldr, np.float64)).mean(axis=-1)
    x = np.clip(e / full_scale, 0.0, 1.0) * (len(_CMAP) - 1)
    i0 = np.minimum(np.floor(x).astype(int), len(_CMAP) - 2)
    t = (x - i0)[..., None]
    rgb = _CMAP[i0] * (1 - t) + _CMAP[i0 + 1] * t
    rgb[mask <= 0.5] = 0.0
    return rgb.astype(np.float32)
