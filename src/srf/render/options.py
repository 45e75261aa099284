"""The renderer's options: the one place where render defaults and their valid ranges live.

:class:`RenderOptions` is frozen; every field carries its documentation and constraints in its
metadata (``doc``, and ``choices`` or ``ge``/``gt``/``le``). The scene-file schema
(``srf.animate``'s ``[render]`` table, :func:`scene_fields`), the CLI's ``srf render`` options
and ``srf bench`` take their defaults and help texts from here, and a test fails if any of them
disagrees. Change a default here and nowhere else.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from srf.errors import InputError

__all__ = ["RenderOptions", "DEFAULTS", "LOOKUPS", "VIZ", "ENV_PATHS", "SAMPLINGS", "ORDERS", "SHADE_AT", "LIGHT_PRIORS",
           "EXTRAPOLATION_DEG", "SCENE_KEYS", "option_doc", "scene_fields"]

#: Look-up methods (``--lookup``): the paper's rotation L (design §9), and the evaluation's
#: baselines.
LOOKUPS = ("rotation", "none", "inverse-jacobian", "fitted-brdf")
#: Visualizations (``--viz``, paper Figs. 15 and 16).
VIZ = ("blend-cameras", "blend-lights", "anisotropy")
#: How an environment map lights the object (design §11).
ENV_PATHS = ("auto", "project", "sample")
#: How reflectance images are sampled at a surfel's projection (design §12).
SAMPLINGS = ("auto", "nearest", "bilinear")
#: Execution orders of the shading operations (design §12).
ORDERS = ("sorted", "naive")
#: Where the reflectance field is looked up (design §12): at each surfel's centre (the paper),
#: or at each output pixel's own point through a G-buffer (srf.render.gbuffer).
SHADE_AT = ("surfel", "pixel")
#: How new lights are interpolated from the acquisition lights (design §10): linear ULR
#: blending, or shaped by a cosine prior (each light's blend scaled so that a Lambertian
#: surfel's blend equals its cosine at the new light; exact at acquisition lights).
LIGHT_PRIORS = ("none", "cosine")
#: A surfel whose best acquisition camera is farther than this from the wanted view direction
#: (degrees) is counted as view extrapolation (``surfels_extrapolated``).
EXTRAPOLATION_DEG = 20.0
#: A new light farther than this (degrees) from every acquisition light of the set a surfel's
#: blend draws from (its best camera's), and above the surfel's tangent plane, is counted as
#: light extrapolation (``surfels_light_extrapolated``): the blend shades it from the nearest
#: lights, which may lie on another side (lights fixed to the cameras, as in DiLiGenT-MV).
LIGHT_EXTRAPOLATION_DEG = 30.0


def _opt(default, doc: str, **constraint):
    """A field with its doc and its constraint (choices, or ge / gt / le)."""
    return field(default=default, metadata={"doc": doc, **constraint})


#: The fields a scene file's ``[render]`` table may set, in the order scene files dump them
#: (the order is part of an animation's digest, so frames rendered before stay valid).
SCENE_KEYS = ("lookup", "lowpass_px", "k_cameras", "k_lights", "cache_mb", "env_samples", "sampling",
              "shade_at", "light_prior")


@dataclass(frozen=True)
class RenderOptions:
    """Knobs of the renderer (:class:`srf.render.Renderer`); each field's doc is in its
    metadata (:func:`option_doc`). Construct with keywords; :func:`dataclasses.replace` makes a
    variant. Values are checked on construction (InputError)."""

    # 4, not 3: on a regular light grid a query at a cell center ties its 3rd and 4th lights,
    # which zeroes the 3rd weight (+2.3 dB on novel_light, demo doll)
    k_cameras: int = _opt(4, "acquisition cameras blended per surfel (ULR neighbours)", ge=1, le=16)
    k_lights: int = _opt(4, "acquisition lights blended per new light direction (ULR neighbours)",
                         ge=1, le=16)
    cache_mb: float = _opt(256.0, "byte budget of the decoded-chunk cache (MB; inf: unbounded)",
                           gt=0)
    # 0.3 px: +3.5 dB on the captured case and a tighter silhouette than 1 px
    lowpass_px: float = _opt(0.3, "screen-space low-pass radius of the splats (pixels)",
                             ge=0, le=4)
    # 128: the sampled map's frames lie >= 50 dB (PSNR) from a 2048-sample render of the
    # deformed demo doll under both builtin maps, at a third of 512 samples' frame time
    env_samples: int = _opt(128, "directional lights an environment map is sampled into "
                                 "(the deformed object's path)", ge=1, le=4096)
    env_path: str = _opt("auto", "environment lighting: project onto the acquisition lights "
                                 "(undeformed), sample into directional lights, or auto",
                         choices=ENV_PATHS)
    order: str = _opt("sorted", "shading-operation order: sorted (deferred, cache-ordered) or "
                                "naive (the baseline)", choices=ORDERS)
    # nearest snaps each look-up to its pixel's center (one tap, no bilinear blur: better where
    # surfels are denser than pixels, +0.5-3 dB on the demo doll at 0.3 px spacing); auto picks
    # nearest when the impostor's spacing is at most half an acquisition pixel (even when a
    # frame magnifies the captures: at 5x nearest still scores +0.55 dB over bilinear)
    sampling: str = _opt("auto", "look-ups at the nearest pixel, bilinear, or auto (nearest "
                                 "when surfels are at most half an acquisition pixel apart; "
                                 "look-ups at pixels: bilinear where a frame magnifies the "
                                 "captures over 1.5x)",
                         choices=SAMPLINGS)
    # pixel: render vs codes 46.7 dB with surfels 1 acquisition pixel apart, where look-ups at
    # surfels score 22.5 (demo doll, captured case); 11x fewer surfels for the same figures
    shade_at: str = _opt("pixel", "look the reflectance field up at each surfel's centre (the "
                                   "paper) or at each output pixel's own point (a G-buffer)",
                         choices=SHADE_AT)
    # cosine: novel_light 22.22 -> 22.70 dB, FLIP 0.153 -> 0.101 (demo doll, look-ups at pixels)
    light_prior: str = _opt("cosine", "interpolate new lights by linear ULR blending (none) or "
                                      "shaped by each surfel's cosine (cosine: exact at the "
                                      "acquisition lights)", choices=LIGHT_PRIORS)
    lookup: str = _opt("rotation", "how deformed directions map to acquisition space: the "
                                   "paper's rotation L, none, inverse-jacobian, or fitted-brdf",
                       choices=LOOKUPS)
    viz: str | None = _opt(None, "a visualization instead of shading: blend-cameras, "
                                 "blend-lights or anisotropy", choices=VIZ + (None,))
    seed: int = _opt(0, "seed of the visualizations' random colours", ge=0)
    views: tuple[int, ...] | None = _opt(None, "blend over these acquisition views only "
                                               "(None: all; the scaling benchmark)")
    lights: tuple[int, ...] | None = _opt(None, "blend over these acquisition lights only "
                                                "(None: all; srf eval --leave-out-lights)")
    # a what-if figure, not rendering work (~20 ms a frame at the doll preset)
    naive_stats: bool = _opt(True, "also simulate the naive order's cache traffic for the frame "
                                   "statistics (naive_chunk_reads, naive_bytes_read)")

    def __post_init__(self) -> None:
        self.check()
        if self.views is not None:
            object.__setattr__(self, "views", tuple(int(v) for v in self.views))
        if self.lights is not None:
            object.__setattr__(self, "lights", tuple(int(j) for j in self.lights))

    def check(self) -> None:
        """Raise InputError for an invalid value (construction already checks)."""
        for f in dataclasses.fields(self):
            _check(f, getattr(self, f.name))


def _check(f: dataclasses.Field, x) -> None:
    m = f.metadata
    if "choices" in m:
        if x not in m["choices"]:
            names = ", ".join(str(c) for c in m["choices"] if c is not None)
            raise InputError(f"{f.name} must be one of {names}, got {x!r}")
        return
    bounds = [k for k in ("ge", "gt", "le") if k in m]
    if not bounds:
        return
    want_int = f.type in ("int", int)
    if isinstance(x, bool) or not isinstance(x, (int, float)) or (want_int and not float(x).is_integer()):
        raise InputError(f"{f.name} must be {'an integer' if want_int else 'a number'}, got {x!r}")
    ok = not math.isnan(x) and all({"ge": x >= m.get("ge", 0), "gt": x > m.get("gt", 0),
                                   "le": x <= m.get("le", 0)}[k] for k in bounds)
    if not ok:
        lo = f">= {m['ge']:g}" if "ge" in m else f"> {m['gt']:g}" if "gt" in m else ""
        hi = f"<= {m['le']:g}" if "le" in m else ""
        raise InputError(f"{f.name} must be {' and '.join(s for s in (lo, hi) if s)}, got {x!r}")


#: The defaults, as an instance.
DEFAULTS = RenderOptions()


def option_doc(name: str) -> str:
    """The documentation of field ``name`` (CLI help, scene-file docs)."""
    return RenderOptions.__dataclass_fields__[name].metadata["doc"]


def scene_fields() -> dict[str, dataclasses.Field]:
    """The fields a scene file's ``[render]`` table sets (:data:`SCENE_KEYS`), by name, in order."""
    by_name = {f.name: f for f in dataclasses.fields(RenderOptions)}
    return {k: by_name[k] for k in SCENE_KEYS}
