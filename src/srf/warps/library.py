"""The warp library (design §8): rigid motion, scale, stretch, shear, twist, bend, taper, the
paper's sinusoid, free-form deformation lattices and handle-driven RBF warps, each with a
closed-form Jacobian. Linear-blend skinning is in :mod:`srf.warps.skinning`.
"""

from __future__ import annotations

import math

import numpy as np

from srf.errors import InputError
from srf.warps.base import DET_SINGULAR, Warp, _eye, rotation_matrix
from srf.warps.params import _COORD, Keyframes, Param, coerce, where_of

# Rows per block where a warp needs (N, k) temporaries (bend's quadrature).
_CHUNK = 1 << 16


# Linear warps
# --------------------------------------------------------------------------------------------


_CENTER = Param("vec3", (0.0, 0.0, 0.0), "fixed point (object units)")


class Rigid(Warp):
    """Rotation by ``angle`` about ``axis`` through ``center``, then ``translate``:
    x* = R (x - c) + c + translate. J = R (det 1)."""

    name = "rigid"
    summary = "rotation about an axis through a center, then a translation"
    analytic_jacobian = True
    PARAMS = {
        "axis": Param("axis", (0.0, 0.0, 1.0), "rotation axis (normalized)"),
        "angle": Param("float", 0.0, "rotation angle, degrees (right hand about axis)"),
        "center": _CENTER,
        "translate": Param("vec3", (0.0, 0.0, 0.0), "translation (object units), applied after the rotation"),
    }

    def _eval(self, x, p, t, jac):
        R = rotation_matrix(p["axis"], p["angle"])
        c = p["center"]
        y = (x - c) @ R.T + c + p["translate"]
        return y, (np.broadcast_to(R, (len(x), 3, 3)).copy() if jac else None)


class _Linear(Warp):
    """x* = c + M (x - c) for a matrix M(p) (subclasses: ``_matrix``)."""

    analytic_jacobian = True

    def _matrix(self, p) -> np.ndarray:
        raise NotImplementedError

    def _eval(self, x, p, t, jac):
        M = self._matrix(p)
        c = p["center"]
        return c + (x - c) @ M.T, (np.broadcast_to(M, (len(x), 3, 3)).copy() if jac else None)


_POS = dict(lo=0.0, lo_open=True)


class Scale(_Linear):
    """Scaling about ``center`` by s * (sx, sy, sz): x* = c + diag(s sx, s sy, s sz)(x - c)."""

    name = "scale"
    summary = "uniform (s) or per-axis (sx, sy, sz) scaling about a center"
    PARAMS = {
        "s": Param("float", 1.0, "uniform factor (multiplies sx, sy, sz)", **_POS),
        "sx": Param("float", 1.0, "factor along x", **_POS),
        "sy": Param("float", 1.0, "factor along y", **_POS),
        "sz": Param("float", 1.0, "factor along z", **_POS),
        "center": _CENTER,
    }

    def _matrix(self, p):
        return np.diag(p["s"] * np.array([p["sx"], p["sy"], p["sz"]]))


class Stretch(_Linear):
    """Stretch by ``factor`` along ``axis`` about ``center`` (factor 2 = a 2:1 stretch):
    x* = x + (factor - 1) ((x - c) . a) a. J = I + (factor - 1) a a^T, det = factor."""

    name = "stretch"
    summary = "anisotropic stretch by a factor along an axis"
    PARAMS = {
        "factor": Param("float", 1.0, "stretch factor along the axis", **_POS),
        "axis": Param("axis", (0.0, 0.0, 1.0), "stretch direction"),
        "center": _CENTER,
    }

    def _matrix(self, p):
        a = p["axis"]
        return np.eye(3) + (p["factor"] - 1.0) * np.outer(a, a)


class Shear(_Linear):
    """Shear: coordinate ``along`` moves by k times coordinate ``by`` (relative to ``center``):
    e.g. x* = x + k (z - c_z). J = I + k e_along e_by^T, det = 1."""

    name = "shear"
    summary = "x += k * z style shear"
    PARAMS = {
        "k": Param("float", 0.0, "shear factor (displacement per unit of 'by')"),
        "along": Param("coord", "x", "coordinate displaced (x, y or z)"),
        "by": Param("coord", "z", "coordinate the displacement is proportional to"),
        "center": _CENTER,
    }

    def _setup(self):
        if self.params["along"] == self.params["by"]:
            raise InputError(f"{where_of(self.name)}: key 'by' must differ from 'along' "
                             f"(both {self.params['by']!r})")

    def _matrix(self, p):
        M = np.eye(3)
        M[_COORD[p["along"]], _COORD[p["by"]]] += p["k"]
        return M


# --------------------------------------------------------------------------------------------
# Twist, bend, taper, sinusoid
# --------------------------------------------------------------------------------------------


class Twist(Warp):
    """Rotation about ``axis`` through ``center`` by an angle proportional to the coordinate
    along the axis: theta(x) = rate * ((x - c) . a), ``rate`` in degrees per unit length.

    ``angle`` is the alternative: the total twist between the planes s = -1 and s = +1 (the
    extent of the unit sphere, which holds every object), i.e. rate = angle / 2. Give one.
    J = R(theta) + rate (a x (x* - c)) a^T, det = 1 (volume preserving).
    """

    name = "twist"
    summary = "rotation about an axis by an angle growing along the axis"
    analytic_jacobian = True
    PARAMS = {
        "rate": Param("float", None, "twist per unit length along the axis, degrees (default 0)"),
        "angle": Param("float", None, "total twist between s = -1 and s = +1, degrees (rate = angle / 2)"),
        "axis": Param("axis", (0.0, 0.0, 1.0), "twist axis"),
        "center": _CENTER,
    }

    def _setup(self):
        if "rate" in self.params and "angle" in self.params:
            raise InputError(f"{where_of(self.name)}: key 'angle': give rate or angle, not both")

    def _rate(self, p) -> float:
        """Radians per unit length."""
        if "angle" in p:
            return math.radians(p["angle"]) / 2.0
        return math.radians(p.get("rate", 0.0))

    def _eval(self, x, p, t, jac):
        from srf._kernels.warps import twist

        return twist(x, p["axis"], p["center"], self._rate(p), jac)


# 16-point Gauss-Legendre on [0, 1] for the bend's centerline (the integrand is entire).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)
_GL_X, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W
# Intervals of the bend's centerline table (cubic Hermite: error ~ h^4 / 384 ~ 1e-16 here).
_BEND_TABLE = 2048


class Bend(Warp):
    """A C1 bend of the z axis in the plane of azimuth ``direction`` (Barr's bend, smoothed).

    In the rotated frame x' = Rz(-direction) x, the axis x' = y' = 0 becomes a planar curve whose
    tangent turns from +z toward +x' by theta(z) = angle * smoothstep((z - z0) / (z1 - z0)) over
    [z0, z1]; below z0 nothing moves, above z1 the object continues rigidly along the final
    tangent. A point maps to C(z) + x' N(z) + y' e_y (N = the turned +x'), so cross-sections
    stay rigid and perpendicular to the curve. The smoothstep makes the curvature
    kappa(z) = dtheta/dz vanish at z0 and z1, so the map is C1 (Barr's constant-curvature bend
    has a Jacobian jump there).

    det J = 1 - x' kappa(z), with kappa at most 1.5 * angle / (z1 - z0) (radians): orientation
    is preserved where x' < (z1 - z0) / (1.5 * angle) on the bending side, e.g. x' < 0.51 at
    120 degrees over the default range (the doll reaches x' = 0.4). The centerline C(z) has no
    closed form: it is tabulated on 2048 intervals (16-point Gauss-Legendre each) and
    interpolated by cubic Hermite with the exact tangent, to about 1e-15.
    """

    name = "bend"
    summary = "C1 bend of the z axis toward an azimuth"
    analytic_jacobian = True
    PARAMS = {
        "angle": Param("float", 0.0, "total bend over [z0, z1], degrees (positive bends toward the azimuth)",
                       lo=-180.0, hi=180.0),
        "z0": Param("float", -0.8, "start of the bending range (z, object units); fixed below"),
        "z1": Param("float", 0.8, "end of the bending range; rigid above"),
        "direction": Param("float", 0.0, "azimuth of the bending plane, degrees (0 bends toward +x, 90 toward +y)"),
    }

    def _validate(self, p, t):
        if not p["z1"] > p["z0"]:
            raise InputError(f"{where_of(self.name)}: key 'z1' must be > z0 ({p['z0']:g}), got "
                             f"{p['z1']:g}{self._tag(t)}")

    def _table_cache(self, p):
        key = (p["angle"], p["z0"], p["z1"])
        if getattr(self, "_tab_key", None) != key:
            self._tab_key, self._tab = key, self._table(p)
        return self._tab

    def _eval(self, x, p, t, jac):
        y = np.empty_like(x)
        J = np.empty((len(x), 3, 3)) if jac else None
        for s in range(0, len(x), _CHUNK):
            sl = slice(s, s + _CHUNK)
            yy, JJ = self._block(x[sl], p, jac)
            y[sl] = yy
            if jac:
                J[sl] = JJ
        return y, J

    @staticmethod
    def _table(p):
        """Centerline nodes z_i (K+1,), C_i (K+1, 2) as (x, z), tangent angles theta_i."""
        z0, z1 = p["z0"], p["z1"]
        Th = math.radians(p["angle"])
        zi = np.linspace(z0, z1, _BEND_TABLE + 1)
        h = zi[1] - zi[0]
        us = ((zi[:-1, None] + h * _GL_X[None, :]) - z0) / (z1 - z0)
        ths = Th * us * us * (3.0 - 2.0 * us)
        seg = h * np.stack([np.sin(ths) @ _GL_W, np.cos(ths) @ _GL_W], 1)
        C = np.concatenate([[[0.0, z0]], np.cumsum(seg, axis=0)])
        C[1:, 1] += z0
        ui = (zi - z0) / (z1 - z0)
        return zi, C, Th * ui * ui * (3.0 - 2.0 * ui)

    def _block(self, x, p, jac):
        phi = math.radians(p["direction"])
        cp, sp = math.cos(phi), math.sin(phi)
        Rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
        xl = x @ Rz  # rows of Rz^T x: the bending-plane frame
        X, Y, Z = xl[:, 0], xl[:, 1], xl[:, 2]
        z0, z1 = p["z0"], p["z1"]
        L = z1 - z0
        Th = math.radians(p["angle"])
        zc = np.clip(Z, z0, z1)
        u = (zc - z0) / L
        th = Th * u * u * (3.0 - 2.0 * u)
        kappa = (Th / L) * 6.0 * u * (1.0 - u)
        # centerline C(zc) = (0, 0, z0) + int_z0^zc (sin theta, 0, cos theta) dz: cubic
        # Hermite on the table, with the exact tangent as the nodes' derivatives
        zi, Ci, thi = self._table_cache(p)
        h = zi[1] - zi[0]
        i = np.minimum(((zc - z0) / h).astype(np.int64), _BEND_TABLE - 1)
        s = (zc - zi[i]) / h
        h00, h10 = (1.0 + 2.0 * s) * (1.0 - s) ** 2, s * (1.0 - s) ** 2
        h01, h11 = s * s * (3.0 - 2.0 * s), s * s * (s - 1.0)
        t0 = np.stack([np.sin(thi[i]), np.cos(thi[i])], 1)
        t1 = np.stack([np.sin(thi[i + 1]), np.cos(thi[i + 1])], 1)
        Cc = (h00[:, None] * Ci[i] + (h * h10)[:, None] * t0 + h01[:, None] * Ci[i + 1]
              + (h * h11)[:, None] * t1)
        Cx, Cz = Cc[:, 0], Cc[:, 1]
        st, ct = np.sin(th), np.cos(th)
        dz = Z - zc  # beyond the range: continue along the tangent
        out = np.stack([Cx + X * ct + dz * st, Y, Cz - X * st + dz * ct], axis=1)
        y = out @ Rz.T
        if not jac:
            return y, None
        # local columns d/dx' = N, d/dy' = e_y, d/dz = (1 - x' kappa) T; in world axes
        # J = (Rz N) ex^T + ey ey^T + (1 - x' kappa) (Rz T) ez^T with ex, ey = Rz's columns
        f = 1.0 - X * kappa
        ex, ey = Rz[:, 0], Rz[:, 1]
        RN = np.stack([ct * cp, ct * sp, -st], 1)
        RT = np.stack([st * cp, st * sp, ct], 1) * f[:, None]
        J = RN[:, :, None] * ex[None, None, :] + np.outer(ey, ey)[None]
        J[:, :, 2] += RT
        return y, J


class Taper(Warp):
    """Scale the coordinates perpendicular to ``axis`` by f(s) = 1 + k (s - z0), s = x . axis:
    x* = s a + f(s) (x - s a). J = a a^T + f (I - a a^T) + k (x - s a) a^T, det = f^2.

    k is limited so that f > 0 on s in [-1, 1] (the unit sphere's extent).
    """

    name = "taper"
    summary = "scale x, y by 1 + k (z - z0)"
    analytic_jacobian = True
    PARAMS = {
        "k": Param("float", 0.0, "taper rate (relative scale change per unit length)"),
        "z0": Param("float", 0.0, "coordinate along the axis where the scale is 1", lo=-1.0, hi=1.0),
        "axis": Param("axis", (0.0, 0.0, 1.0), "taper axis (through the origin)"),
    }

    def _validate(self, p, t):
        k, z0 = p["k"], p["z0"]
        if min(1.0 + k * (-1.0 - z0), 1.0 + k * (1.0 - z0)) <= 0.0:
            raise InputError(f"{where_of(self.name)}: key 'k': the scale 1 + k (s - z0) must stay > 0 "
                             f"for s in [-1, 1] (k = {k:g}, z0 = {z0:g}){self._tag(t)}")

    def _eval(self, x, p, t, jac):
        a, k = p["axis"], p["k"]
        s = x @ a
        xp = x - s[:, None] * a
        f = 1.0 + k * (s - p["z0"])
        y = s[:, None] * a + f[:, None] * xp
        if not jac:
            return y, None
        aa = np.outer(a, a)
        J = aa + f[:, None, None] * (np.eye(3) - aa) + k * xp[:, :, None] * a[None, None, :]
        return y, J


class Sinusoid(Warp):
    """The paper's sinusoidal warp (its formula is not given; this is ours):
    x* = x + amplitude * d * sin(2 pi (s - s0) / wavelength + phase + 2 pi speed t), s = x . along.

    J = I + amplitude (2 pi / wavelength) cos(...) d along^T, det = 1 + (same) (d . along):
    orientation is preserved for any directions when 2 pi |amplitude| / wavelength < 1, which is
    required (for d perpendicular to along, the default, det = 1 and the bound limits the shear
    of the surfel axes).
    """

    name = "sinusoid"
    summary = "sinusoidal displacement wave"
    analytic_jacobian = True
    PARAMS = {
        "amplitude": Param("float", 0.08, "displacement amplitude (object units); 2 pi |a| / wavelength < 1"),
        "wavelength": Param("float", 1.2, "wavelength along 'along' (object units)", **_POS),
        "phase": Param("float", 0.0, "phase, degrees"),
        "speed": Param("float", 0.0, "wave speed, cycles per unit of t (the phase advances 360 * speed * t degrees)"),
        "s0": Param("float", 0.0, "coordinate along 'along' where the phase is 'phase'"),
        "direction": Param("axis", (1.0, 0.0, 0.0), "displacement direction d"),
        "along": Param("axis", (0.0, 0.0, 1.0), "direction the wave travels along"),
    }

    def _validate(self, p, t):
        g = 2.0 * math.pi * abs(p["amplitude"]) / p["wavelength"]
        if not g < 1.0:
            raise InputError(f"{where_of(self.name)}: key 'amplitude': 2 pi |amplitude| / wavelength = "
                             f"{g:.4g} must be < 1 (orientation preserving){self._tag(t)}")

    def _eval(self, x, p, t, jac):
        from srf._kernels.warps import sinusoid

        w = 2.0 * math.pi / p["wavelength"]
        off = -w * p["s0"] + math.radians(p["phase"]) + 2.0 * math.pi * p["speed"] * t
        return sinusoid(x, p["direction"], p["along"], w, off, p["amplitude"], jac)


# --------------------------------------------------------------------------------------------
# Free-form deformation
# --------------------------------------------------------------------------------------------


def _bernstein(n: int, u: np.ndarray) -> np.ndarray:
    """Bernstein basis of degree n at u (N,) -> (N, n + 1)."""
    i = np.arange(n + 1)
    coef = np.array([math.comb(n, k) for k in i], np.float64)
    return coef * u[:, None] ** i * (1.0 - u[:, None]) ** (n - i)


def _bernstein_d(n: int, u: np.ndarray) -> np.ndarray:
    """d/du of the Bernstein basis of degree n -> (N, n + 1)."""
    if n == 0:
        return np.zeros((len(u), 1))
    b = _bernstein(n - 1, u)
    z = np.zeros((len(u), 1))
    return n * (np.concatenate([z, b], 1) - np.concatenate([b, z], 1))


class FFD(Warp):
    """Free-form deformation (Sederberg & Parry): a Bernstein lattice of nx x ny x nz control
    points spanning the box [lo, hi], displaced by D_ijk (object units):
    x* = x + weight * sum_ijk B_i(u) B_j(v) B_k(w) D_ijk, (u, v, w) = (x - lo) / (hi - lo).

    Displacements come from ``displacements`` (file form: nested lists of shape (nx, ny, nz, 3),
    index i along x) or, without it, at random: ``amplitude * U(-1, 1)`` per component from
    ``numpy.random.default_rng(seed)``. Points outside the box move by the displacement at the
    nearest box point (the clamped lattice coordinates), so the warp is continuous everywhere
    and C-infinity inside, but its Jacobian jumps across the box faces where the displacement
    changes across them. Construction fails when the lattice folds (det J <= 0) on a 9^3 grid of
    the box.
    """

    name = "ffd"
    summary = "Bernstein lattice free-form deformation"
    analytic_jacobian = True
    PARAMS = {
        "res": Param("int", None, "control points per axis (default 3)", lo=2, hi=8),
        "nx": Param("int", None, "control points along x (default res)", lo=2, hi=8),
        "ny": Param("int", None, "control points along y (default res)", lo=2, hi=8),
        "nz": Param("int", None, "control points along z (default res)", lo=2, hi=8),
        "lo": Param("vec3", (-1.0, -1.0, -1.0), "lattice box minimum corner"),
        "hi": Param("vec3", (1.0, 1.0, 1.0), "lattice box maximum corner"),
        "amplitude": Param("float", None, "random form: largest displacement component (default 0.1)", lo=0.0, hi=1.0),
        "seed": Param("int", None, "random form: seed of numpy's default_rng (default 0)", lo=0),
        "displacements": Param("data", None, "file form: control point displacements, shape (nx, ny, nz, 3)"),
        "weight": Param("float", 1.0, "multiplies all displacements (keyframe it to animate)"),
    }

    def _setup(self):
        where, p = where_of(self.name), self.params
        if isinstance(p["lo"], Keyframes) or isinstance(p["hi"], Keyframes):
            raise InputError(f"{where}: key 'lo': the lattice box cannot be keyframed")
        self._lo, self._hi = np.asarray(p["lo"]), np.asarray(p["hi"])
        if not np.all(self._hi > self._lo):
            raise InputError(f"{where}: key 'hi' must exceed 'lo' in every coordinate")
        res = p.get("res", 3)
        self._n = tuple(p.get(k, res) for k in ("nx", "ny", "nz"))
        if "displacements" in p:
            if "amplitude" in p or "seed" in p:
                raise InputError(f"{where}: key 'displacements': give displacements or amplitude/seed, not both")
            try:
                D = np.asarray(p["displacements"], np.float64)
            except (TypeError, ValueError):
                raise InputError(f"{where}: key 'displacements': not a regular array of numbers") from None
            if D.ndim != 4 or D.shape[3] != 3 or not 2 <= min(D.shape[:3]) <= max(D.shape[:3]) <= 8:
                raise InputError(f"{where}: key 'displacements' must have shape (nx, ny, nz, 3) with "
                                 f"2..8 points per axis, got {D.shape}")
            if any(k in p for k in ("res", "nx", "ny", "nz")) and D.shape[:3] != self._n:
                raise InputError(f"{where}: key 'displacements': shape {D.shape[:3]} does not match "
                                 f"the lattice size {self._n}")
            if not np.all(np.isfinite(D)):
                raise InputError(f"{where}: key 'displacements': non-finite values")
            self._n = D.shape[:3]
        else:
            if isinstance(p.get("amplitude"), Keyframes):
                raise InputError(f"{where}: key 'amplitude' cannot be keyframed (keyframe 'weight' instead)")
            amp = p.get("amplitude", 0.1)
            rng = np.random.default_rng(p.get("seed", 0))
            D = amp * rng.uniform(-1.0, 1.0, (*self._n, 3))
        self._D = D

    def _eval(self, x, p, t, jac):
        ext = self._hi - self._lo
        u = (x - self._lo) / ext
        uc = np.clip(u, 0.0, 1.0)
        B = [_bernstein(n - 1, uc[:, k]) for k, n in enumerate(self._n)]
        wgt = p["weight"]
        y = x + wgt * np.einsum("ni,nj,nk,ijkc->nc", B[0], B[1], B[2], self._D, optimize=True)
        if not jac:
            return y, None
        inside = (u > 0.0) & (u < 1.0)  # clamped coordinates do not vary
        dB = [_bernstein_d(n - 1, uc[:, k]) * (inside[:, k] / ext[k])[:, None] for k, n in enumerate(self._n)]
        J = _eye(len(x))
        J[:, :, 0] += wgt * np.einsum("ni,nj,nk,ijkc->nc", dB[0], B[1], B[2], self._D, optimize=True)
        J[:, :, 1] += wgt * np.einsum("ni,nj,nk,ijkc->nc", B[0], dB[1], B[2], self._D, optimize=True)
        J[:, :, 2] += wgt * np.einsum("ni,nj,nk,ijkc->nc", B[0], B[1], dB[2], self._D, optimize=True)
        return y, J

    def _check_heavy(self, p, t):
        g = [np.linspace(self._lo[k], self._hi[k], 9) for k in range(3)]
        pts = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
        det = np.linalg.det(self._eval(pts, p, t, True)[1])
        if not det.min() > DET_SINGULAR:
            key = "displacements" if "displacements" in self.params else "amplitude"
            raise InputError(f"{where_of(self.name)}: key {key!r}: the lattice folds space (min det J = "
                             f"{det.min():.3g} in the box{self._tag(t)}); use smaller displacements")


# --------------------------------------------------------------------------------------------
# Handle-driven RBF warp
# --------------------------------------------------------------------------------------------


def _wendland(r: np.ndarray, R: float):
    """Wendland's C2 kernel phi(r) = (1 - q)^4_+ (4 q + 1), q = r / R, and phi'(r) / r (finite
    at r = 0: -20 (1 - q)^3_+ / R^2)."""
    q = np.clip(r / R, 0.0, 1.0)
    om = 1.0 - q
    return om ** 4 * (4.0 * q + 1.0), -20.0 * om ** 3 / (R * R)


# a single handle keeps det J > 0 for |d| < this * radius (max |grad phi| = 2.109 / R)
_RBF_SAFE = 1.0 / (20.0 * 0.25 * 0.75 ** 3)


class RBF(Warp):
    """Handle-driven smooth warp: handles with rest centers c_i move by displacements d_i.

    x* = x + sum_j phi(|x - c_j|) w_j with Wendland's compactly supported C2 kernel phi of
    ``radius`` (zero beyond it), the weights w solved from phi(|c_i - c_j|) w = d so that
    each handle moves exactly by d_i. J = I + sum_j w_j grad phi_j^T.

    Command line form: one handle, ``rbf:x=..,y=..,z=..,dx=..,dy=..,dz=..,radius=0.4``
    (displacements keyframable); file form: ``handles = [{center = [x, y, z], displacement =
    [dx, dy, dz] or keyframes}, ...]``. For one handle det J > 0 exactly when
    |d| < 0.474 radius; construction checks det J > 0 at a sample of points in every handle's
    support (a 7^3 grid of its ball and the handles) at every key time and between keys, and
    refuses a warp that folds.
    """

    name = "rbf"
    summary = "handles moved by displacements, smooth compact-support interpolation"
    analytic_jacobian = True
    PARAMS = {
        "radius": Param("float", 0.4, "kernel support radius (object units)", lo=0.0, hi=10.0, lo_open=True),
        "x": Param("float", None, "command line handle: rest center x (default 0)"),
        "y": Param("float", None, "rest center y"),
        "z": Param("float", None, "rest center z"),
        "dx": Param("float", None, "command line handle: displacement x (default 0)"),
        "dy": Param("float", None, "displacement y"),
        "dz": Param("float", None, "displacement z"),
        "handles": Param("data", None, "file form: list of {center = [x, y, z], displacement = [dx, dy, dz]}"),
    }
    _HANDLE = {"center": Param("vec3", None, "rest position"), "displacement": Param("vec3", (0.0, 0.0, 0.0), "")}

    def _setup(self):
        where, p = where_of(self.name), self.params
        single = [k for k in ("x", "y", "z", "dx", "dy", "dz") if k in p]
        if isinstance(p["radius"], Keyframes):
            raise InputError(f"{where}: key 'radius' cannot be keyframed (the weights are solved once)")
        if "handles" in p:
            if single:
                raise InputError(f"{where}: key {single[0]!r}: give handles or x/y/z/dx/dy/dz, not both")
            hs = p["handles"]
            if not isinstance(hs, list) or not hs:
                raise InputError(f"{where}: key 'handles' must be a non-empty list of tables")
            norm = []
            for i, h in enumerate(hs):
                hw = f"{where}: handle {i}"
                if not isinstance(h, dict):
                    raise InputError(f"{hw}: expected a table with center and displacement")
                for k in h:
                    if k not in self._HANDLE:
                        raise InputError(f"{hw}: unknown key {k!r} (keys: center, displacement)")
                if "center" not in h:
                    raise InputError(f"{hw}: key 'center' is required")
                c = coerce(hw, "center", self._HANDLE["center"], h["center"])
                if isinstance(c, Keyframes):
                    raise InputError(f"{hw}: key 'center' cannot be keyframed (it is a rest position)")
                d = coerce(hw, "displacement", self._HANDLE["displacement"], h.get("displacement", (0.0, 0.0, 0.0)))
                norm.append({"center": c, "displacement": d})
            p["handles"] = norm
            centers = np.array([h["center"] for h in norm])
        else:
            for k in ("x", "y", "z"):
                if isinstance(p.get(k), Keyframes):
                    raise InputError(f"{where}: key {k!r} cannot be keyframed (it is a rest position)")
            centers = np.array([[p.get("x", 0.0), p.get("y", 0.0), p.get("z", 0.0)]])
        self._c = centers
        Rr = p["radius"]
        Phi = _wendland(np.linalg.norm(centers[:, None] - centers[None], axis=-1), Rr)[0]
        # Wendland's phi_{3,1} is positive definite in 3D; near-coincident handles make it singular
        if np.linalg.cond(Phi) > 1e10:
            raise InputError(f"{where}: key 'handles': two handles (nearly) coincide")
        self._Phi_inv = np.linalg.inv(Phi)

    def _displacements(self, p) -> np.ndarray:
        if "handles" in p:
            return np.array([h["displacement"] for h in p["handles"]], np.float64)
        return np.array([[p.get("dx", 0.0), p.get("dy", 0.0), p.get("dz", 0.0)]])

    def _eval(self, x, p, t, jac):
        W = self._Phi_inv @ self._displacements(p)  # (H, 3)
        diff = x[:, None, :] - self._c[None]        # (N, H, 3)
        phi, dphi_r = _wendland(np.linalg.norm(diff, axis=-1), p["radius"])
        y = x + phi @ W
        if not jac:
            return y, None
        grad = dphi_r[:, :, None] * diff            # (N, H, 3)
        return y, np.eye(3) + np.einsum("hi,nhk->nik", W, grad)

    def _check_heavy(self, p, t):
        R = p["radius"]
        g = np.linspace(-R, R, 7)
        cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
        ball = cube[np.linalg.norm(cube, axis=1) <= R]
        pts = (self._c[:, None, :] + ball[None]).reshape(-1, 3)
        det = np.linalg.det(self._eval(pts, p, t, True)[1])
        if not det.min() > DET_SINGULAR:
            i = int(np.argmin(det)) // len(ball)
            raise InputError(
                f"{where_of(self.name)}: key 'radius': the warp folds space near handle {i} (det J = "
                f"{det.min():.3g}{self._tag(t)}); use a larger radius or smaller displacements "
                f"(one handle is safe for |d| < {_RBF_SAFE:.3f} radius)")


