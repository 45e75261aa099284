"""The ``fitted-brdf`` baseline (design §14): a per-surfel parametric BRDF fitted to
the reflectance data, rendered with the deformed normal.

It is the explicit model the paper's data-driven look-up is compared against, so it is built to
be a fair one: the analytic family of the virtual light stage's own glossy materials, fitted per
surfel to a few hundred reflectance samples, with its model (roughness, Fresnel shape, lobe or
no lobe) chosen by cross-validation over held-out cameras.

Model
-----
Per surfel, isotropic, in the surfel's rest frame with normal ``n`` (all directions unit, away
from the surface: ``l`` toward the light, ``v`` toward the viewer, ``h = (l + v) / |l + v|``)::

    f(l, v) = kd / pi + ks * F(l.h) * D(n.h) G(n.l, n.v) / (4 n.l n.v)
    D       = alpha^2 / (pi ((n.h)^2 (alpha^2 - 1) + 1)^2)            GGX / Trowbridge-Reitz
    G       = 1 / (1 + Lambda(n.l) + Lambda(n.v)),                    height-correlated Smith,
              Lambda(c) = (sqrt(1 + alpha^2 (1 - c^2) / c^2) - 1) / 2
    F       = 1 + (1 / f0 - 1) (1 - l.h)^5                           Schlick, normalized to 1
                                                                      at normal incidence

``kd`` (3) is the diffuse albedo, ``ks`` (3) the specular reflectance at normal incidence (RGB
Schlick F0), ``alpha`` the GGX roughness (not squared), ``f0`` the *achromatic* Schlick shape
(``f0 = 1``: no Fresnel rise, metal-like; ``f0 = 0.04``: a dielectric's 25-fold rise toward
grazing). D and G are those of :mod:`srf._kernels.materials` (the stage's GGX metal is this lobe
with ``ks = F0``, its glossy plastic this lobe over a diffuse base), so a near-perfect fit is
possible where the impostor's normal is right. The model depends on the directions only through
``n.l, n.v, n.h, l.h``, so it is isotropic (no tangent).

Units: a reflectance image holds radiance per unit irradiance at normal incidence
(design §3), so a sample's value is ``f(l, v) * max(0, n.l)`` (``rig.light_rgb`` is
not applied again); a light of RGB intensity ``I`` (irradiance-scaled: ``A(d) I`` for a point
light) contributes ``I * f * max(0, n.l)``.

Fit
---
For a fixed (alpha, f0) on the grid :data:`ALPHA_GRID` x :data:`F0_GRID`, a sample's value is
linear in (kd, ks), per channel: ``y_c = kd_c a + ks_c b`` with ``a = n.l / pi`` and
``b = n.l F D G / (4 n.l n.v)``. Per surfel and channel, the box-constrained least squares
``0 <= kd <= KD_MAX``, ``0 <= ks <= min(KS_MAX, f0, PEAK_SLACK ymax 4 pi alpha^2)`` is solved
exactly from its 2 x 2 normal equations (the interior solution when feasible, else the best of
the four edge solutions). The bounds are physical or data-driven: ``ks <= f0`` keeps the
Schlick curve (which reaches ``ks / f0`` at grazing) at most 1; the last one keeps the lobe's
peak ``ks / (4 pi alpha^2)`` (light and view along the normal) within ``PEAK_SLACK`` times the
brightest sample ``ymax`` the surfel has: between sparse samples a sharp lobe is otherwise
unconstrained, and on the demo doll unbounded fits put mirror-like spikes hundreds of times
brighter than any capture on glossy surfels (held-out PSNR 9 dB, 19 dB with the bound).

Model selection is by 2-fold cross-validation over cameras (samples of even and odd camera
slots): each (alpha, f0) is fitted on one fold and scored on the other, so the score measures
how well the lobe predicts *novel views*; the best lobe is kept only if it beats the
diffuse-only model's score by the relative :data:`SPEC_MARGIN`, and the chosen model is refitted
on all samples. The sums of the normal equations are accumulated in one pass over each surfel's
samples for all alphas at once, per fold (:func:`fit_pass`, a Numba kernel with the NumPy twin
:func:`fit_pass_ref`); every f0 follows from the same sums, because ``b`` is affine in
``1 / f0``.

Shadows: acquisition images contain cast shadows that no local BRDF explains. ``robust_passes``
(default :data:`ROBUST_PASSES` = 0) refits with samples far darker than the model (relative
deficit ``(m - y) / (m + noise)`` beyond :data:`SHADOW_DEFICIT`) down-weighted to zero, i.e. it
fits the unshadowed BRDF. Measured on the demo doll this *lowers* the PSNR of re-rendered
captured views (by 0.3 to 2.8 dB, depending on the threshold): the images being compared contain
the shadows, and the least-squares fit, which averages the shadowed samples into kd, is the
better predictor of them. The default is therefore the plain fit.

Samples
-------
For each surfel, up to ``max_cameras`` acquisition cameras whose visibility bit is set, whose
projection of p0 lies inside the image (``EDGE_MARGIN_PX``) on a fully covered pixel
(``MASK_MIN``) and that see the impostor normal at ``n.v >= COS_V_MIN``: the half that is most
frontal (sharpest pixels, least sensitive to the impostor's normal error), then a spread, each
next camera the one farthest in angle from those already chosen (farthest-point sampling of the
view directions: highlights move with the view, so spread views sample the lobe at many half
vectors). Each chosen view contributes all its acquisition lights with ``n.l > 0``; a sample's
value is the decoded reflectance at the nearest pixel of p0's projection (the presets' surfels
are denser than pixels). View direction ``normalize(C_c - p0)``; light direction
``rig.light_dir[c, j]``, from the object toward the light (checked on the demo doll: the wood's
values grow with ``n0 . l`` and vanish for ``n0 . l < 0``). Surfels no camera sees well (the
underside of a base standing on the turntable) get kd = the mean kd of the fitted surfels,
ks = 0.

Known weaknesses (by design: they are the point of the comparison): the model uses the
*impostor's* normal n0 (a visual hull's: on the demo doll the median error is 2 to 6 degrees on
the wood, fabric and skin, 27 degrees on the thin metal braids), it cannot represent anisotropy,
and shadows, interreflections, sub-pixel geometry and texture detail are averaged into kd and
the lobe. The data-driven SRF look-up carries all of them.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from srf._kernels import brdf_fit as _kb
from srf.errors import InputError, StoreError

__all__ = [
    "ALPHA_GRID",
    "F0_GRID",
    "FittedBRDF",
    "Samples",
    "brdf_cos",
    "fit_pass",
    "fit_pass_ref",
    "fit_samples",
    "fit_store",
    "fitted_for",
    "default_cache_path",
    "gather_samples",
    "residuals",
    "residuals_ref",
    "store_key",
    "surfel_material_classes",
]

ProgressFn = Callable[[str, int, int], None]

#: Bumped whenever the fit changes what it produces (invalidates cached fits).
FIT_VERSION = 1
#: GGX roughness grid (alpha, not squared): 10 values, log-spaced.
ALPHA_GRID = np.geomspace(0.02, 0.8, 10)
#: Schlick shape grid (achromatic F0 of the Fresnel curve); 1 = no Fresnel rise.
F0_GRID = np.array([0.02, 0.04, 0.1, 0.25, 1.0])
#: Box bounds of the linear coefficients: albedo and normal-incidence reflectance are <= 1.
KD_MAX = 1.0
KS_MAX = 1.0
#: The lobe's peak value ks / (4 pi alpha^2) (light and view along the normal) is at most this
#: times the surfel's brightest sample (module docstring; 1 measured best of 1, 2, 4, inf).
PEAK_SLACK = 1.0
#: A lobe must lower the cross-validated error of the diffuse-only model by this fraction.
SPEC_MARGIN = 0.02
#: Camera selection (module docstring, "Samples").
COS_V_MIN = 0.15
MASK_MIN = 0.98
EDGE_MARGIN_PX = 1.0
#: Shadow reweighting: refits after the first fit (0: the plain least-squares fit, see the
#: module docstring), and the relative deficit ramp: weight 1 at a deficit <=
#: SHADOW_DEFICIT[0], 0 at >= SHADOW_DEFICIT[1] (observed below 35% of the model).
ROBUST_PASSES = 0
SHADOW_DEFICIT = (0.35, 0.65)
#: Noise floor of the deficit, relative to the 99.5th percentile of the samples (codec noise).
NOISE_REL = 0.02



# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


def _unit(x, what: str, n: int) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.shape != (n, 3):
        raise InputError(f"{what} must have shape ({n}, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what} contains non-finite values")
    nrm = np.linalg.norm(a, axis=1, keepdims=True)
    return a / np.where(nrm > 0, nrm, 1.0)


def brdf_cos(kd, ks, alpha, f0, normal, wi, wo) -> np.ndarray:
    """``f(wi, wo) * max(0, n.wi)`` of the model, (n, 3) float64.

    kd, ks (n, 3); alpha, f0 (n,); normal, wi (toward the light), wo (toward the viewer) (n, 3)
    unit vectors in one common frame (normalized here). Zero where n.wi <= 0 or n.wo <= 0.
    Depends on the directions only through n.wi, n.wo, n.h and wi.h, so it is isotropic:
    rotating all three vectors together leaves it unchanged.
    """
    n = len(np.asarray(alpha).reshape(-1))
    nrm = _unit(normal, "normal", n)
    wi = _unit(wi, "wi", n)
    wo = _unit(wo, "wo", n)
    nl = np.einsum("ij,ij->i", nrm, wi)
    nv = np.einsum("ij,ij->i", nrm, wo)
    h = wi + wo
    hl = np.linalg.norm(h, axis=1, keepdims=True)
    h = h / np.where(hl > 0, hl, 1.0)
    ok = (nl > 0) & (nv > 0)
    nl_s, nv_s = np.where(ok, nl, 1.0), np.where(ok, nv, 1.0)
    b0, fw = _kb.lobe(np.asarray(alpha, np.float64).reshape(-1), nl_s, nv_s,
                   np.einsum("ij,ij->i", nrm, h), np.einsum("ij,ij->i", wi, h))
    f0 = np.asarray(f0, np.float64).reshape(-1)
    spec = b0 * (1.0 + (1.0 / f0 - 1.0) * fw)
    out = (np.asarray(kd, np.float64) * (nl_s / np.pi)[:, None]
           + np.asarray(ks, np.float64) * spec[:, None])
    return np.where(ok[:, None], out, 0.0)


@dataclass
class FittedBRDF:
    """Per-surfel fitted BRDF parameters (the surfel's rest frame; isotropic, no tangent).

    kd (N, 3) f4 diffuse albedo; ks (N, 3) f4 specular reflectance at normal incidence;
    alpha (N,) f4 GGX roughness; f0 (N,) f4 achromatic Schlick shape; rms (N,) f4 RMS residual
    of the final fit over all its samples and channels (unweighted, reflectance units; 0 where
    no samples); n_samples (N,) i4 samples used (0: never seen well by any camera: such surfels
    get kd = the mean kd of the fitted surfels, ks = 0). key: the identity of the store data it
    was fitted to (:func:`store_key`); meta: fit settings and timings.
    """

    kd: np.ndarray
    ks: np.ndarray
    alpha: np.ndarray
    f0: np.ndarray
    rms: np.ndarray
    n_samples: np.ndarray
    key: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.kd = np.asarray(self.kd, np.float32)
        self.ks = np.asarray(self.ks, np.float32)
        self.alpha = np.asarray(self.alpha, np.float32).reshape(-1)
        self.f0 = np.asarray(self.f0, np.float32).reshape(-1)
        self.rms = np.asarray(self.rms, np.float32).reshape(-1)
        self.n_samples = np.asarray(self.n_samples, np.int32).reshape(-1)
        N = len(self.alpha)
        for name, shape in (("kd", (N, 3)), ("ks", (N, 3)), ("f0", (N,)), ("rms", (N,)),
                            ("n_samples", (N,))):
            got = getattr(self, name).shape
            if got != shape:
                raise InputError(f"FittedBRDF.{name} must have shape {shape}, got {got}")

    def __len__(self) -> int:
        return int(self.alpha.shape[0])

    def _idx(self, idx) -> np.ndarray:
        i = np.asarray(idx)
        if i.ndim != 1 or (i.size and not np.issubdtype(i.dtype, np.integer)):
            raise InputError(f"surfel indices must be a 1-D integer array, got {i.dtype} {i.shape}")
        if i.size and (i.min() < 0 or i.max() >= len(self)):
            raise InputError(f"surfel indices out of range [0, {len(self)})")
        return i.astype(np.int64)

    def brdf_cos(self, idx, normal, wi, wo) -> np.ndarray:
        """``f(wi, wo) max(0, n.wi)`` of surfels idx (n,), (n, 3) f4; see :func:`brdf_cos`."""
        i = self._idx(idx)
        return brdf_cos(self.kd[i], self.ks[i], self.alpha[i], self.f0[i], normal, wi,
                        wo).astype(np.float32)

    def shade(self, idx, normal, wo, lights: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Outgoing radiance (n, 3) f4 of surfels idx (n,) under ``lights``.

        normal (n, 3): the (deformed) unit normal, e.g. ``u x v / |u x v|`` of the warped
        tangent axes; wo (n, 3) unit toward the viewer; lights: (dirs (n, 3) unit toward the
        light, rgb (n, 3) incident intensity, ``A(d) I`` -- what
        :meth:`srf.render.lights.PointLight.directions_at` returns). All in one frame (object space).
        ``sum_lights rgb * f(l, wo) * max(0, n.l)``.
        """
        i = self._idx(idx)
        n = len(i)
        out = np.zeros((n, 3), np.float64)
        for k, item in enumerate(lights):
            try:
                dirs, rgb = item
            except (TypeError, ValueError):
                raise InputError(f"light {k}: expected a (dirs, rgb) pair") from None
            rgb = np.asarray(rgb, np.float64)
            if rgb.shape != (n, 3):
                raise InputError(f"light {k}: rgb must have shape ({n}, 3), got {rgb.shape}")
            out += rgb * brdf_cos(self.kd[i], self.ks[i], self.alpha[i], self.f0[i], normal, dirs, wo)
        return out.astype(np.float32)

    # ---------------------------------------------------------------- persistence
    _ARRAYS = ("kd", "ks", "alpha", "f0", "rms", "n_samples")

    def save(self, path: str | os.PathLike) -> None:
        """Write a compressed .npz atomically (a temporary sibling, then os.replace)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(
                    f, **{k: getattr(self, k) for k in self._ARRAYS},
                    key=np.array(self.key), meta=np.array(json.dumps(self.meta)),
                    fit_version=np.array(FIT_VERSION))
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike) -> "FittedBRDF":
        """Read a fit written by :meth:`save`; InputError if the file is not one."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if int(z["fit_version"]) != FIT_VERSION:
                    raise InputError(f"{path}: fit version {int(z['fit_version'])}, expected {FIT_VERSION}")
                return cls(**{k: z[k] for k in cls._ARRAYS}, key=str(z["key"]),
                           meta=json.loads(str(z["meta"])))
        except InputError:
            raise
        except Exception as e:  # a truncated or foreign file
            raise InputError(f"{path}: not a fitted-BRDF file ({type(e).__name__}: {e})") from None


# --------------------------------------------------------------------------------------------
# One fit pass (the kernels and their twins: srf._kernels.brdf_fit)
# --------------------------------------------------------------------------------------------


def _check_samples_args(starts, nl, nv, nh, lh, y, w=None, fold=None):
    starts = np.ascontiguousarray(starts, np.int64)
    if starts.ndim != 1 or len(starts) < 1 or starts[0] != 0 or np.any(np.diff(starts) < 0):
        raise InputError("starts must be non-decreasing offsets starting at 0")
    S = int(starts[-1])
    arrs = [np.ascontiguousarray(a, np.float32) for a in (nl, nv, nh, lh)]
    for a in arrs:
        if a.shape != (S,):
            raise InputError(f"per-sample cosines must have shape ({S},), got {a.shape}")
    y = np.ascontiguousarray(y, np.float32)
    if y.shape != (S, 3):
        raise InputError(f"y must have shape ({S}, 3), got {y.shape}")
    if w is not None:
        w = np.ascontiguousarray(w, np.float32)
        if w.shape != (S,):
            raise InputError(f"w must have shape ({S},), got {w.shape}")
    if fold is not None:
        fold = np.ascontiguousarray(fold, np.uint8)
        if fold.shape != (S,):
            raise InputError(f"fold must have shape ({S},), got {fold.shape}")
    return starts, *arrs, y, w, fold


def _grid_args(alphas, f0s):
    alphas = np.ascontiguousarray(alphas, np.float64)
    f0s = np.asarray(f0s, np.float64)
    kf = np.ascontiguousarray(1.0 / f0s - 1.0)
    # the Schlick curve reaches ks / f0 at grazing: ks <= f0 keeps it <= 1 (and ks <= KS_MAX)
    ub2s = np.ascontiguousarray(np.minimum(KS_MAX, f0s))
    # the index of the diffuse-only model: broadest lobe, no Fresnel rise (irrelevant, ks = 0)
    return alphas, kf, ub2s, int(np.argmax(alphas)), int(np.argmax(f0s))


def fit_pass(starts, nl, nv, nh, lh, y, w, fold, alphas, f0s, margin: float = SPEC_MARGIN,
             peak_slack: float = PEAK_SLACK):
    """One weighted fit of every surfel over the (alpha, f0) grid (Numba; twin
    :func:`fit_pass_ref`).

    Samples sorted by surfel: surfel s owns ``starts[s]:starts[s + 1]`` (starts (N + 1,) int);
    per sample the cosines nl = n.l > 0, nv = n.v > 0, nh = n.h, lh = l.h (S,), the value y
    (S, 3), the weight w (S,) and a fold (S,) in {0, 1} (samples of one camera share a fold).

    For each alpha the kernel accumulates, in one pass over the samples and per fold, the sums
    of the normal equations in ``a = nl / pi``, ``b0 = D G / (4 nv)`` and ``b1 = b0 (1 -
    lh)^5`` (with ``b = b0 + (1 / f0 - 1) b1`` every f0 follows from the same sums). Model
    selection: every (alpha, f0) is solved on each fold (box least squares per channel,
    :func:`srf._kernels.brdf_fit.box_lsq2_ref`, ``0 <= kd <= KD_MAX``, ``0 <= ks <= min(KS_MAX, f0, peak_slack ymax 4 pi
    alpha^2)`` with ymax the surfel's brightest sample value) and scored on
    the other (2-fold cross-validation: held-out cameras, i.e. novel views); a surfel with
    one fold only is scored in-sample. The lobe of least score is kept if it beats the
    diffuse-only model's score by the relative ``margin``, else ks = 0. The chosen model is then
    refitted on all samples. Ties keep the first (alpha outer, f0 inner).

    Returns kd (N, 3), ks (N, 3) f8, alpha index (N,) i8, f0 index (N,) i8 and the score J (N,)
    f8 (0 for surfels without samples, which get kd = ks = 0).
    """
    starts, nl, nv, nh, lh, y, w, fold = _check_samples_args(starts, nl, nv, nh, lh, y, w, fold)
    alphas, kf, ub2s, dia, dif = _grid_args(alphas, f0s)
    N = len(starts) - 1
    kd = np.zeros((N, 3))
    ks = np.zeros((N, 3))
    ia = np.zeros(N, np.int64)
    jf = np.zeros(N, np.int64)
    J = np.zeros(N)
    if N:
        _kb.fit_pass(starts, nl, nv, nh, lh, y, w, fold, alphas, kf, ub2s, float(KD_MAX),
                     float(margin), float(peak_slack), dia, dif, kd, ks, ia, jf, J)
    return kd, ks, ia, jf, J


def fit_pass_ref(starts, nl, nv, nh, lh, y, w, fold, alphas, f0s, margin: float = SPEC_MARGIN,
                 peak_slack: float = PEAK_SLACK):
    """Plain-NumPy twin of :func:`fit_pass` (same arguments and results)."""
    starts, nl, nv, nh, lh, y, w, fold = _check_samples_args(starts, nl, nv, nh, lh, y, w, fold)
    alphas, kf, ub2s, dia, dif = _grid_args(alphas, f0s)
    return _kb.fit_pass_ref(starts, nl, nv, nh, lh, y, w, fold, alphas, kf, ub2s, float(KD_MAX),
                            float(margin), float(peak_slack), dia, dif)


def residuals(starts, nl, nv, nh, lh, y, kd, ks, alpha, f0, noise: float):
    """Model residuals and shadow weights (Numba; twin :func:`residuals_ref`).

    Per-sample arrays as :func:`fit_pass`; per-surfel parameters kd, ks (N, 3), alpha, f0 (N,);
    noise: the deficit's noise floor. Returns the shadow weights w (S,) f4 (see
    :data:`SHADOW_DEFICIT`) and the unweighted squared residual per surfel, summed over its
    samples and channels, (N,) f8.
    """
    starts, nl, nv, nh, lh, y, _, _ = _check_samples_args(starts, nl, nv, nh, lh, y)
    N = len(starts) - 1
    w = np.empty(len(nl), np.float32)
    r2 = np.zeros(N)
    if N:
        lo, hi = SHADOW_DEFICIT
        _kb.residuals(starts, nl, nv, nh, lh, y, np.ascontiguousarray(kd, np.float64),
                      np.ascontiguousarray(ks, np.float64), np.ascontiguousarray(alpha, np.float64),
                      np.ascontiguousarray(f0, np.float64), float(noise), float(lo), float(hi), w, r2)
    return w, r2


def residuals_ref(starts, nl, nv, nh, lh, y, kd, ks, alpha, f0, noise: float):
    """Plain-NumPy twin of :func:`residuals`."""
    starts, nl, nv, nh, lh, y, _, _ = _check_samples_args(starts, nl, nv, nh, lh, y)
    lo, hi = SHADOW_DEFICIT
    return _kb.residuals_ref(starts, nl, nv, nh, lh, y, kd, ks, alpha, f0, noise, lo, hi)


# --------------------------------------------------------------------------------------------
# Fitting samples
# --------------------------------------------------------------------------------------------


@dataclass
class Samples:
    """Reflectance samples sorted by surfel.

    starts (N + 1,) i8: surfel s owns samples ``starts[s]:starts[s + 1]``; nl, nv, nh, lh (S,)
    f4 cosines n.l, n.v, n.h, l.h (n the rest normal n0; n.l, n.v > 0); y (S, 3) f4 reflectance
    values (radiance per unit irradiance); fold (S,) u1 the cross-validation fold, 0 or 1 (the
    parity of the sample's camera slot: a camera's samples share a fold); view, light (S,) i4
    where they came from (-1 when synthetic). stats: counts and timings of the gathering.
    """

    starts: np.ndarray
    nl: np.ndarray
    nv: np.ndarray
    nh: np.ndarray
    lh: np.ndarray
    y: np.ndarray
    fold: np.ndarray
    view: np.ndarray
    light: np.ndarray
    stats: dict = field(default_factory=dict)

    @property
    def n_surfels(self) -> int:
        return len(self.starts) - 1

    def __len__(self) -> int:
        return int(self.starts[-1])

    @classmethod
    def from_directions(cls, surfel, normal, wi, wo, y, n_surfels: int, fold=None) -> "Samples":
        """Samples from per-sample surfel index (S,), normal, wi, wo (S, 3) unit, values y
        (S, 3) and folds (S,) (default: alternating); those with n.wi <= 0 or n.wo <= 0 are
        dropped; sorted by surfel (stable)."""
        surfel = np.asarray(surfel, np.int64)
        S = len(surfel)
        nrm = _unit(normal, "normal", S)
        wi = _unit(wi, "wi", S)
        wo = _unit(wo, "wo", S)
        y = np.asarray(y, np.float32)
        if y.shape != (S, 3):
            raise InputError(f"y must have shape ({S}, 3), got {y.shape}")
        if S and (surfel.min() < 0 or surfel.max() >= n_surfels):
            raise InputError(f"surfel indices out of range [0, {n_surfels})")
        nl = np.einsum("ij,ij->i", nrm, wi)
        nv = np.einsum("ij,ij->i", nrm, wo)
        h = wi + wo
        h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-30)
        nh = np.einsum("ij,ij->i", nrm, h)
        lh = np.einsum("ij,ij->i", wi, h)
        keep = (nl > 0) & (nv > 0)
        order = np.flatnonzero(keep)[np.argsort(surfel[keep], kind="stable")]
        counts = np.bincount(surfel[order], minlength=n_surfels)
        starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        fold = (np.arange(S) if fold is None else np.asarray(fold)).astype(np.uint8) & 1
        if fold.shape != (S,):
            raise InputError(f"fold must have shape ({S},), got {fold.shape}")
        minus = np.full(len(order), -1, np.int32)
        return cls(starts, nl[order].astype(np.float32), nv[order].astype(np.float32),
                   nh[order].astype(np.float32), lh[order].astype(np.float32), y[order],
                   fold[order], minus, minus.copy())


def fit_samples(samples: Samples, *, alphas=None, f0s=None, robust_passes: int = ROBUST_PASSES,
                margin: float = SPEC_MARGIN, peak_slack: float = PEAK_SLACK,
                use_kernel: bool = True, progress: ProgressFn | None = None) -> FittedBRDF:
    """Fit the model (module docstring) to samples; vectorized over surfels.

    alphas (A,), f0s (F,): the grids (default :data:`ALPHA_GRID`, :data:`F0_GRID`);
    robust_passes: shadow-reweighting refits after the first fit; margin, peak_slack: the model
    selection's Occam margin and the lobe's peak bound (:func:`fit_pass`; ``peak_slack=inf``
    and ``margin=0`` give the plain least-squares fit); use_kernel: the Numba kernels (False:
    their NumPy twins). Returns a :class:`FittedBRDF` (key empty; the caller sets it).
    """
    alphas = ALPHA_GRID if alphas is None else np.asarray(alphas, np.float64)
    f0s = F0_GRID if f0s is None else np.asarray(f0s, np.float64)
    if alphas.ndim != 1 or not len(alphas) or not np.all(np.isfinite(alphas)) or np.any(alphas <= 0):
        raise InputError("alphas must be a non-empty 1-D array of positive roughnesses")
    if f0s.ndim != 1 or not len(f0s) or np.any(~(f0s > 0)) or np.any(f0s > 1):
        raise InputError("f0s must be a non-empty 1-D array in (0, 1]")
    t0 = time.perf_counter()
    sm = samples
    N = sm.n_surfels
    counts = np.diff(sm.starts).astype(np.int32)
    noise = NOISE_REL * float(np.percentile(sm.y, 99.5)) if len(sm.y) else 1.0
    noise = max(noise, 1e-12)
    w = np.ones(len(sm.y), np.float32)
    fp, rs = (fit_pass, residuals) if use_kernel else (fit_pass_ref, residuals_ref)
    n_pass = 1 + max(0, int(robust_passes))
    for p in range(n_pass):
        kd, ks, ia, jf, _ = fp(sm.starts, sm.nl, sm.nv, sm.nh, sm.lh, sm.y, w, sm.fold, alphas, f0s,
                               margin=margin, peak_slack=peak_slack)
        alpha, f0 = alphas[ia], f0s[jf]
        w_next, res2 = rs(sm.starts, sm.nl, sm.nv, sm.nh, sm.lh, sm.y, kd, ks, alpha, f0, noise)
        if p + 1 < n_pass:
            w = w_next
        if progress:
            progress("fit", p + 1, n_pass)
    rms = np.sqrt(res2 / np.maximum(3 * counts, 1))
    seen = counts > 0
    # never-seen surfels (e.g. the underside of a base standing on the turntable): a plain
    # diffuse look, the mean albedo of the fitted surfels
    kd[~seen] = kd[seen].mean(axis=0) if seen.any() else 0.5
    ks[~seen] = 0.0
    alpha = alpha.copy()
    f0 = f0.copy()
    alpha[~seen] = float(np.median(alphas))
    f0[~seen] = 1.0
    meta = {
        "fit_version": FIT_VERSION, "alphas": [float(a) for a in alphas],
        "f0s": [float(f) for f in f0s], "robust_passes": int(robust_passes),
        "margin": float(margin), "peak_slack": float(peak_slack),
        "kd_max": KD_MAX, "ks_max": KS_MAX, "shadow_deficit": list(SHADOW_DEFICIT),
        "noise": noise, "samples": int(len(sm.y)), "surfels_unseen": int((~seen).sum()),
        "downweighted_fraction": float(np.mean(w < 0.5)) if len(w) else 0.0,
        "seconds_fit": time.perf_counter() - t0,
    }
    return FittedBRDF(kd=kd, ks=ks, alpha=alpha, f0=f0, rms=rms, n_samples=counts, meta=meta)


# --------------------------------------------------------------------------------------------
# Gathering samples from a store
# --------------------------------------------------------------------------------------------


def _select_cameras(p0, n0, vis, rig, masks, max_cameras: int, seed: int, block: int = 4096):
    """Per surfel, up to ``max_cameras`` acquisition cameras (module docstring, "Samples").

    p0, n0 (N, 3) rest positions and normals; vis (N, V) bool visibility bits; masks (V, H, W).
    Returns (N, K) i4 camera indices (-1 where fewer qualify; frontal ones first) and
    (N, K, 2) i4 the nearest pixel (row, col) of p0's projection in each.
    """
    N, V = len(p0), rig.n_views
    K = int(max_cameras)
    n_front = (K + 1) // 2
    C = rig.centers.astype(np.float32)  # (V, 3)
    W, H = rig.width, rig.height
    rng = np.random.default_rng(seed)
    cams = np.full((N, K), -1, np.int32)
    pix = np.zeros((N, K, 2), np.int32)
    P = np.einsum("vij,vjk->vik", rig.K, np.concatenate([rig.R, rig.t[:, :, None]], axis=2))
    vidx = np.arange(V)[None, :]
    m = EDGE_MARGIN_PX
    for b0 in range(0, N, block):
        sl = slice(b0, min(N, b0 + block))
        p = p0[sl].astype(np.float64)
        nb = len(p)
        rows = np.arange(nb)
        ph = np.einsum("vij,nj->nvi", P[:, :, :3], p) + P[None, :, :, 3]  # (nb, V, 3)
        z = ph[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = ph[..., 0] / z
            yv = ph[..., 1] / z
        ok = vis[sl] & (z > 0) & (x >= m) & (x < W - m) & (yv >= m) & (yv < H - m)
        col = np.clip(np.floor(np.where(ok, x, 0)), 0, W - 1).astype(np.int32)
        row = np.clip(np.floor(np.where(ok, yv, 0)), 0, H - 1).astype(np.int32)
        ok &= masks[vidx, row, col] >= MASK_MIN
        d = C[None, :, :] - p[:, None, :].astype(np.float32)
        d /= np.linalg.norm(d, axis=2, keepdims=True)  # (nb, V, 3) unit toward each camera
        cv = np.einsum("nvk,nk->nv", d, n0[sl].astype(np.float32))
        ok &= cv >= COS_V_MIN
        # a tiny seeded jitter breaks exact ties (symmetric rigs) reproducibly
        jit = (1e-6 * rng.random((nb, V))).astype(np.float32)
        score = np.where(ok, cv + jit, -np.inf)  # frontal first: largest n.v
        maxcos = np.full((nb, V), -2.0, np.float32)  # max cos to the chosen cameras' directions
        chosen = np.full((nb, K), -1, np.int64)
        for k in range(K):
            if k == n_front:
                score = np.where(ok, -maxcos + jit, -np.inf)  # then farthest point
            c = np.argmax(score, axis=1)
            has = np.isfinite(score[rows, c])
            chosen[:, k] = np.where(has, c, -1)
            ok[rows[has], c[has]] = False
            score[rows[has], c[has]] = -np.inf
            dc = np.where(has[:, None], d[rows, c], 0.0)  # (nb, 3)
            maxcos = np.maximum(maxcos, np.einsum("nvk,nk->nv", d, dc))
            if k >= n_front:
                score = np.where(ok, -maxcos + jit, -np.inf)
        cams[sl] = chosen
        cc = np.where(chosen >= 0, chosen, 0)
        pix[sl, :, 0] = np.where(chosen >= 0, row[rows[:, None], cc], 0)
        pix[sl, :, 1] = np.where(chosen >= 0, col[rows[:, None], cc], 0)
    return cams, pix


def _read_code_region(store, v: int, y0: int, y1: int, x0: int, x1: int):
    """View v's code cropped to pixel rows y0:y1, cols x0:x1 (multiples of the codec tile),
    as a :class:`srf.codec.ViewCode` of that size: one zarr call per array, and fewer inner
    chunks than the whole view (zarr's cost is per inner chunk)."""
    from srf.codec import ViewCode

    cg = store.group["codes"]
    t = store.code_tile
    ty0, ty1, tx0, tx1 = y0 // t, -(-y1 // t), x0 // t, -(-x1 // t)
    arrays = {"coef": np.asarray(cg["coef"][v, y0:y1, x0:x1])}
    for name in ("basis", "scale", "color", "rank", "wide"):
        arrays[name] = np.asarray(cg[name][v, ty0:ty1, tx0:tx1])
    return ViewCode.from_arrays(arrays, tile=t)


def gather_samples(store, *, max_cameras: int = 8, seed: int = 0, normals=None,
                   progress: ProgressFn | None = None) -> Samples:
    """Reflectance samples of every surfel of a built store (module docstring, "Samples").

    normals: optional (N, 3) normals to select cameras and measure the cosines with instead of
    the impostor's n0 (e.g. the true surface normals of a builtin scene: an oracle variant).

    Each view's codes are read once (cropped to the chunk-aligned bounding box of the pixels
    needed) and decoded under all its lights; samples are written straight to their sorted
    place (surfel-major, then camera slot, then light). Returns :class:`Samples`.
    """
    from srf.codec import decode_view
    from srf.impostor.surfels import unpack_bits

    if isinstance(max_cameras, bool) or not isinstance(max_cameras, (int, np.integer)) or max_cameras < 1:
        raise InputError(f"max_cameras must be a positive integer, got {max_cameras!r}")
    for st in ("codes", "impostor"):
        if not (store.stage(st) or {}).get("complete"):
            raise StoreError(f"{store.path}: stage '{st}' is not complete (run `srf build`)")
    t0 = time.perf_counter()
    rig = store.rig
    sf = store.surfels()
    N, V, L = len(sf), rig.n_views, rig.n_lights
    p0 = sf.p0.astype(np.float64)
    n0 = sf.n0.astype(np.float64) if normals is None else _unit(normals, "normals", N)
    cams, pix = _select_cameras(p0, n0, unpack_bits(sf.vis, V), rig, store.masks(),
                                int(max_cameras), seed)
    t_sel = time.perf_counter() - t0
    K = cams.shape[1]
    # lit lights of every chosen (surfel, slot): n0 . l > 0; their counts place the samples
    lit = np.zeros((N, K, L), bool)
    for k in range(K):  # one slot at a time: (N, L, 3) light directions
        ck = cams[:, k]
        lit[:, k] = (np.einsum("nlc,nc->nl", rig.light_dir[np.maximum(ck, 0)], n0) > 0) & (ck >= 0)[:, None]
    cnt = lit.sum(axis=2).reshape(-1)  # (N K,)
    off = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
    S = int(off[-1])
    starts = off[::K].copy()  # surfel s begins at its slot 0
    nl_a = np.empty(S, np.float32)
    nv_a = np.empty(S, np.float32)
    nh_a = np.empty(S, np.float32)
    lh_a = np.empty(S, np.float32)
    y_a = np.empty((S, 3), np.float32)
    view_a = np.empty(S, np.int32)
    light_a = np.empty(S, np.int32)
    fold_a = np.empty(S, np.uint8)
    C = rig.centers
    T = store.tile
    t_read = t_dec = 0.0
    for v in range(V):
        s_idx, slot = np.nonzero(cams == v)
        if len(s_idx):
            r, c = pix[s_idx, slot, 0], pix[s_idx, slot, 1]
            y0, y1 = (int(r.min()) // T) * T, (int(r.max()) // T + 1) * T
            x0, x1 = (int(c.min()) // T) * T, (int(c.max()) // T + 1) * T
            tr = time.perf_counter()
            code = _read_code_region(store, v, y0, y1, x0, x1)
            td = time.perf_counter()
            img = decode_view(code)  # (L, h, w, 3)
            t_read += td - tr
            t_dec += time.perf_counter() - td
            keep = lit[s_idx, slot]  # (n, L)
            ki, kj = np.nonzero(keep)
            dest = off[s_idx * K + slot][ki] + (np.cumsum(keep, axis=1) - 1)[ki, kj]
            n = n0[s_idx][ki]
            wo = C[v][None, :] - p0[s_idx][ki]
            wo /= np.linalg.norm(wo, axis=1, keepdims=True)
            ld = rig.light_dir[v][kj]  # from the object toward the light
            h = ld + wo
            h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-30)
            nl_a[dest] = np.einsum("ij,ij->i", n, ld)
            nv_a[dest] = np.einsum("ij,ij->i", n, wo)
            nh_a[dest] = np.einsum("ij,ij->i", n, h)
            lh_a[dest] = np.einsum("ij,ij->i", ld, h)
            y_a[dest] = img[kj, r[ki] - y0, c[ki] - x0, :]
            view_a[dest] = v
            light_a[dest] = kj
            fold_a[dest] = (slot[ki] & 1).astype(np.uint8)
        if progress:
            progress("samples", v + 1, V)
    cams_per = (cams >= 0).sum(axis=1)
    stats = {
        "surfels": N, "samples": S, "cameras_mean": float(cams_per.mean()) if N else 0.0,
        "surfels_no_camera": int((cams_per == 0).sum()),
        "seconds_select": t_sel, "seconds_read": t_read, "seconds_decode": t_dec,
        "seconds_total": time.perf_counter() - t0,
    }
    return Samples(starts=starts, nl=nl_a, nv=nv_a, nh=nh_a, lh=lh_a, y=y_a, fold=fold_a,
                   view=view_a, light=light_a, stats=stats)


# --------------------------------------------------------------------------------------------
# Store-level API and caching
# --------------------------------------------------------------------------------------------


def store_key(store, *, max_cameras: int = 8, seed: int = 0) -> str:
    """A hex digest identifying the store data a fit depends on (its path, creation time, the
    acquire/codes/impostor stage records, the per-view codec statistics and the surfel
    positions) and the fit's settings (version, grids, max_cameras, seed)."""
    h = hashlib.sha256()
    a = store.attrs
    stages = a.get("stages", {})
    path = store.path if "://" in str(store.path) else os.path.abspath(store.path)
    ident = {
        "fit_version": FIT_VERSION, "path": path,
        "created": a.get("created"), "stages": {k: stages.get(k) for k in ("acquire", "codes", "impostor")},
        "alphas": [float(x) for x in ALPHA_GRID], "f0s": [float(x) for x in F0_GRID],
        "max_cameras": int(max_cameras), "seed": int(seed),
        "fit": [ROBUST_PASSES, list(SHADOW_DEFICIT), NOISE_REL, KD_MAX, KS_MAX, PEAK_SLACK, SPEC_MARGIN],
        "select": [COS_V_MIN, MASK_MIN, EDGE_MARGIN_PX],
    }
    h.update(json.dumps(ident, sort_keys=True, default=str).encode())
    g = store.group
    for name in ("codes/psnr_db", "codes/code_bytes", "impostor/p0"):
        if store.has(name):
            h.update(np.ascontiguousarray(g[name][...]).tobytes())
    return h.hexdigest()


def fit_store(store, *, max_cameras: int = 8, seed: int = 0,
              progress: ProgressFn | None = None) -> FittedBRDF:
    """Fit the per-surfel BRDF to a built store (codes and impostor complete).

    max_cameras: acquisition cameras sampled per surfel (all their lights); seed: tie-breaking
    of the camera selection; progress(stage, done, total). The result's ``meta`` holds the
    sample statistics and the timings (``seconds_total``).
    """
    if store.rig.near:
        raise InputError("the fitted-brdf baseline needs directional acquisition lights; this store's "
                         "are near point lights")
    t0 = time.perf_counter()
    samples = gather_samples(store, max_cameras=max_cameras, seed=seed, progress=progress)
    fit = fit_samples(samples, progress=progress)
    fit.key = store_key(store, max_cameras=max_cameras, seed=seed)
    fit.meta.update({"store": store.path, "max_cameras": int(max_cameras), "seed": int(seed),
                     "gather": samples.stats, "seconds_total": time.perf_counter() - t0})
    return fit


def default_cache_path(store) -> Path:
    """``<store path>.cache/brdf_fit.npz``, beside the store (never inside the zarr group)."""
    return Path(str(store.path).rstrip("/") + ".cache") / "brdf_fit.npz"


def fitted_for(store, cache_dir: str | os.PathLike | None = None, *, max_cameras: int = 8,
               seed: int = 0, progress: ProgressFn | None = None) -> FittedBRDF:
    """The store's fit, from the cache when its key matches, else fitted and saved atomically.

    cache_dir: folder of ``brdf_fit.npz`` (default: :func:`default_cache_path`'s folder). A
    store opened from a URL without a cache_dir is fitted without caching.
    """
    key = store_key(store, max_cameras=max_cameras, seed=seed)
    if cache_dir is None and "://" in str(store.path):
        return fit_store(store, max_cameras=max_cameras, seed=seed, progress=progress)
    path = default_cache_path(store) if cache_dir is None else Path(cache_dir) / "brdf_fit.npz"
    if path.is_file():
        try:
            fit = FittedBRDF.load(path)
            if fit.key == key and len(fit) == store.n_surfels:
                return fit
        except InputError:
            pass  # unreadable or stale format: refit and replace it
    fit = fit_store(store, max_cameras=max_cameras, seed=seed, progress=progress)
    fit.save(path)
    return fit


def surfel_material_classes(store) -> tuple[list[str], np.ndarray]:
    """Material class of each surfel of a store of a builtin scene: the class names and (N,) i4
    indices into them, from the scene face nearest to p0 (the impostor lies within a few
    surfel spacings of the true surface). StoreError for an imported (non-builtin) scene."""
    from scipy.spatial import cKDTree

    from srf.capture.scenes import is_stage_scene, stage_scene

    if not is_stage_scene(store.attrs):
        raise StoreError(f"{store.path}: not a stage scene (builtin or user mesh), its material classes are unknown")
    scene = stage_scene(store)[1]
    v = scene.rest_vertices
    f = scene.faces
    # face centroids plus the vertices (tagged with any face using them) approximate the
    # nearest face well at the builtin meshes' resolution
    cent = v[f].mean(axis=1)
    vert_face = np.zeros(len(v), np.int64)
    vert_face[f.ravel()] = np.repeat(np.arange(len(f)), 3)
    pts = np.concatenate([cent, v])
    face = np.concatenate([np.arange(len(f)), vert_face])
    _, nn = cKDTree(pts).query(store.surfels().p0.astype(np.float64))
    classes = scene.material_classes
    names = list(dict.fromkeys(classes))
    cls_of_mat = np.array([names.index(c) for c in classes], np.int32)
    return names, cls_of_mat[scene.face_material[face[nn]]]
