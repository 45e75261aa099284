"""Point and directional lights for relighting (design §11), and the ``--light`` spec syntax.

Radiometry: a reflectance image is the radiance seen under a directional light of unit
irradiance at normal incidence (design §3), so a directional light of intensity ``E``
contributes ``E * R``. A point light of intensity ``I`` at distance ``d`` contributes
``A(d) * I * R`` with ``A(d) = 1 / (c + l d + q d^2)``, by default ``1 / d^2`` (paper eq. 11).
Environment maps are in :mod:`srf.render.envmap`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from srf import validate
from srf.errors import InputError

__all__ = ["PointLight", "DirectionalLight", "Light", "parse_light", "lights_inside"]


#: Largest light intensity (per channel): radiance is float32, and a reflectance of up to ~10
#: times weights and several lights must stay far from its 3.4e38.
MAX_INTENSITY = 1e15


def _intensity(rgb, what: str) -> np.ndarray:
    """A light's RGB intensity: finite, non-negative, at most :data:`MAX_INTENSITY`."""
    a = validate.rgb(rgb, what)
    if np.any(a > MAX_INTENSITY):
        raise InputError(f"{what} must be at most {MAX_INTENSITY:g}, got {a.max():g}")
    return a


@dataclass(frozen=True, eq=False)
class PointLight:
    """A point light at ``position`` (3,) f8, world frame, with RGB intensity ``rgb`` (3,) f8 and
    ``attenuation`` (3,) f8 = (constant, linear, quadratic): ``A(d) = 1 / (c + l d + q d^2)``,
    default (0, 0, 1), i.e. ``1 / d^2``. Arrays are stored read-only."""

    position: np.ndarray
    rgb: np.ndarray = field(default_factory=lambda: np.ones(3))
    attenuation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", validate.frozen(validate.vec3(self.position, "point light position")))
        object.__setattr__(self, "rgb", validate.frozen(_intensity(self.rgb, "point light rgb")))
        a = validate.vec3(self.attenuation, "point light attenuation")
        if np.any(a < 0) or not np.any(a > 0):
            raise InputError(
                "point light attenuation must be 3 non-negative numbers (constant, linear, "
                f"quadratic), not all zero; got {a.tolist()}"
            )
        object.__setattr__(self, "attenuation", validate.frozen(a))

    def attenuate(self, d) -> np.ndarray:
        """``A(d)`` for distances ``d`` (any shape), f8; inf where the denominator is 0."""
        c, lin, q = self.attenuation
        d = np.asarray(d, np.float64)
        with np.errstate(divide="ignore"):
            return 1.0 / (c + lin * d + q * d * d)

    def directions_at(self, p) -> tuple[np.ndarray, np.ndarray]:
        """Light at surface points ``p`` (N, 3), world (object) frame.

        Returns ``l`` (N, 3) f4 unit vectors from p toward the light and the incident intensity
        ``A(|q - p|) * rgb`` (N, 3) f4. A point at the light itself gets l = 0 and intensity 0.
        """
        p = validate.points(p, "surface points", one=True, finite=False)
        v = self.position[None, :] - p.astype(np.float64)
        d = np.linalg.norm(v, axis=1)
        at = d > 0
        l = np.zeros_like(v)
        l[at] = v[at] / d[at, None]
        e = np.zeros_like(v)
        e[at] = self.attenuate(d[at])[:, None] * self.rgb[None, :]
        return l.astype(np.float32), e.astype(np.float32)


@dataclass(frozen=True, eq=False)
class DirectionalLight:
    """A directional light: ``direction`` (3,) f8 unit vector toward the light (world frame;
    normalized here), ``rgb`` (3,) f8 intensity (irradiance at normal incidence)."""

    direction: np.ndarray
    rgb: np.ndarray = field(default_factory=lambda: np.ones(3))

    def __post_init__(self) -> None:
        d = validate.vec3(self.direction, "directional light direction")
        n = float(np.linalg.norm(d))
        if n < 1e-12:
            raise InputError("directional light direction must be a nonzero vector")
        object.__setattr__(self, "direction", validate.frozen(d / n))
        object.__setattr__(self, "rgb", validate.frozen(_intensity(self.rgb, "directional light rgb")))

    def directions_at(self, p) -> tuple[np.ndarray, np.ndarray]:
        """``l`` (N, 3) f4 (the light's direction) and intensity ``rgb`` (N, 3) f4, ``A = 1``."""
        n = len(validate.points(p, "surface points", one=True, finite=False))
        l = np.broadcast_to(self.direction.astype(np.float32), (n, 3)).copy()
        e = np.broadcast_to(self.rgb.astype(np.float32), (n, 3)).copy()
        return l, e


# --------------------------------------------------------------------------------------------
# Light specs (CLI syntax)
# --------------------------------------------------------------------------------------------

_SPEC_KEYS = {
    "point": {"pos": "position", "rgb": "rgb", "atten": "attenuation"},
    "dir": {"dir": "direction", "rgb": "rgb"},
}
_SPEC_KINDS = {"point": "point", "dir": "dir", "directional": "dir"}
_SPEC_HELP = "expected 'point:pos=X,Y,Z[:rgb=R,G,B][:atten=C,L,Q]' or 'dir:dir=X,Y,Z[:rgb=R,G,B]'"


def parse_light(spec: str) -> PointLight | DirectionalLight:
    """Parse a light given on the command line.

    ``point:pos=X,Y,Z[:rgb=R,G,B][:atten=C,L,Q]`` -> :class:`PointLight`;
    ``dir:dir=X,Y,Z[:rgb=R,G,B]`` (or ``directional:...``) -> :class:`DirectionalLight`.
    ``rgb`` defaults to 1,1,1 and may be one number (grey). Raises :class:`InputError` naming
    what is malformed.
    """
    if not isinstance(spec, str):
        raise InputError(f"light spec must be a string, got {type(spec).__name__}")
    where = f"light spec {spec.strip()!r}"
    parts = [s.strip() for s in spec.strip().split(":")]
    kind = _SPEC_KINDS.get(parts[0].lower())
    if kind is None:
        raise InputError(f"{where}: unknown light kind {parts[0]!r}; {_SPEC_HELP}")
    keys = _SPEC_KEYS[kind]
    values: dict[str, np.ndarray] = {}
    for item in parts[1:]:
        key, eq, text = item.partition("=")
        key = key.strip().lower()
        if not eq:
            raise InputError(f"{where}: {item!r} is not key=value; {_SPEC_HELP}")
        if key not in keys:
            raise InputError(
                f"{where}: unknown key {key!r} for a {kind} light (keys: {', '.join(keys)})"
            )
        if keys[key] in values:
            raise InputError(f"{where}: {key} given twice")
        try:
            nums = [float(x) for x in text.split(",")]
        except ValueError:
            raise InputError(f"{where}: {key}={text!r} must be comma-separated numbers") from None
        if key == "rgb" and len(nums) == 1:
            nums = nums * 3
        if len(nums) != 3:
            raise InputError(f"{where}: {key} needs 3 numbers, got {len(nums)}")
        if not all(math.isfinite(x) for x in nums):
            raise InputError(f"{where}: {key} must be finite, got {text!r}")
        values[keys[key]] = np.array(nums)
    required = "position" if kind == "point" else "direction"
    if required not in values:
        short = "pos" if kind == "point" else "dir"
        raise InputError(f"{where}: missing {short}=X,Y,Z; {_SPEC_HELP}")
    try:
        return PointLight(**values) if kind == "point" else DirectionalLight(**values)
    except InputError as e:
        raise InputError(f"{where}: {e}") from None


Light = PointLight | DirectionalLight


@dataclass
class PackedLights:
    """New lights in the layout of the fused light-weight kernel (``srf._kernels.frame``).

    Per-surfel sources, S of them: kind (S,) i4 ``POINT`` or ``DIRECTIONAL``; vec (S, 3) f8 a
    point light's position or a directional light's unit direction (object space); rgb (S, 3)
    f8 the intensity; att (S, 3) f8 a point light's attenuation (zeros otherwise). Uniform
    sources, U of them: directions (U, 3) f8 and intensities (U, 3) f8 that are the same for
    every surfel in acquisition space (directional lights on the undeformed object), whose
    light weights are computed once per frame.
    """

    kind: np.ndarray
    vec: np.ndarray
    rgb: np.ndarray
    att: np.ndarray
    uniform_dir: np.ndarray
    uniform_rgb: np.ndarray


def pack_lights(lights, env_dirs=None, env_rgb=None, mapped: bool = False) -> PackedLights:
    """Pack point and directional ``lights`` and an environment's sampled directional lights
    (env_dirs, env_rgb (M, 3), or None) for the fused kernel. ``mapped``: the frame maps
    directions per surfel (a deformed object), so directional lights are per-surfel sources
    too. Values are rounded as :meth:`DirectionalLight.directions_at` returns them (float32),
    so the kernel gives the bits of the reference formulation."""
    from srf._kernels.frame import DIRECTIONAL, POINT

    kind, vec, rgb, att = [], [], [], []
    ud, uc = [], []

    def source(k, v, c, a=(0.0, 0.0, 0.0)):
        kind.append(k)
        vec.append(v)
        rgb.append(c)
        att.append(a)

    for light in lights:
        if isinstance(light, PointLight):
            source(POINT, light.position, light.rgb, light.attenuation)
        elif isinstance(light, DirectionalLight):
            d32 = light.direction.astype(np.float32).astype(np.float64)
            c32 = light.rgb.astype(np.float32).astype(np.float64)
            if mapped:
                source(DIRECTIONAL, d32, c32)
            else:
                ud.append(d32)
                uc.append(c32)
        else:
            raise InputError(f"pack_lights: not a point or directional light: {type(light).__name__}")
    if env_dirs is not None:
        ed = np.asarray(env_dirs, np.float64).reshape(-1, 3)
        ec = np.asarray(env_rgb, np.float64).reshape(-1, 3)
        if mapped:
            # the reference scatters the intensities as float32
            for d, c in zip(ed, ec.astype(np.float32).astype(np.float64)):
                source(DIRECTIONAL, d, c)
        else:
            ud.extend(ed)
            uc.extend(ec)
    S = len(kind)
    return PackedLights(np.asarray(kind, np.int32), np.asarray(vec, np.float64).reshape(S, 3),
                        np.asarray(rgb, np.float64).reshape(S, 3),
                        np.asarray(att, np.float64).reshape(S, 3),
                        np.asarray(ud, np.float64).reshape(-1, 3),
                        np.asarray(uc, np.float64).reshape(-1, 3))


def lights_inside(lights, p: np.ndarray, u: np.ndarray, v: np.ndarray, keep: np.ndarray | None = None
                  ) -> list[int]:
    """Indices of the point ``lights`` inside the object whose surfels are at ``p`` (N, 3) with
    tangent axes ``u``, ``v`` (N, 3) (object frame, outward normal u x v), of which only
    ``keep`` (N,) bool count when given: a light is inside when the surfel nearest to it faces
    away from it. srf casts no shadows, so such a light lights the object from within where the
    true object would be dark around it. Lights outside the surfels' bounding box are outside
    without a search."""
    from srf._kernels.frame import nearest_facing_away

    point = [(i, np.asarray(x.position, np.float32)) for i, x in enumerate(lights) if isinstance(x, PointLight)]
    if not point or not len(p):
        return []
    kept = np.zeros(0, bool) if keep is None else np.ascontiguousarray(keep, bool)
    q = np.ascontiguousarray(np.stack([q for _, q in point]), np.float32)
    away = nearest_facing_away(np.ascontiguousarray(p, np.float32), np.ascontiguousarray(u, np.float32),
                               np.ascontiguousarray(v, np.float32), kept, q)
    return [i for (i, _), a in zip(point, away) if a]

