"""Linear-blend skinning (design §8): bones with smooth weights, and the builtin doll's arm rig
(``rig=doll``), whose geometry comes from the doll model (:mod:`srf.capture.doll`).
"""

from __future__ import annotations

import numpy as np

from srf.capture import doll
from srf.errors import InputError
from srf.warps.base import Warp, _points, _smoother, rotation_matrix
from srf.warps.params import Keyframes, Param, coerce, number, value_at, where_of

# --------------------------------------------------------------------------------------------
# Linear-blend skinning
# --------------------------------------------------------------------------------------------

#: Bones a skin may have (a character's skeleton has tens to a couple of hundred).
MAX_BONES = 256


class Skin(Warp):
    """Linear-blend skinning: x* = w_root x + sum_b w_b(x) T_b(t) x.

    Each bone b rotates by ``angle`` (degrees, keyframable) about ``axis`` through its ``joint``
    (after its ``parent``'s motion, if any): T_b = T_parent o Rot(axis, angle, joint). Its raw
    influence f_b(x) = A(s) * F(d) is C1 in rest space: d = distance to the bone segment
    [head, tail] (head defaults to the joint), F = 1 within ``radius``, falling to 0 at
    radius + ``falloff`` (smootherstep); s = (x - head) . (tail - head)/|tail - head|, A ramps 0 ->
    1 over s in ``ramp`` = [s0, s1] (default: no ramp). Weights w_b = f_b / D, w_root =
    prod(1 - f_b) / D with D = prod(1 - f_b) + sum f_b, so they sum to 1, are 1 on a bone where
    its f is 1 and no other bone reaches, and the rest stays put with the root.
    J = w_root I + sum w_b M_b + sum (T_b x - x) grad w_b^T (closed form).

    Builtin rig ``rig=doll``: ``arm`` = left (+Y), right or both, ``angle`` in [0, 150] degrees
    raises the arm(s) outward and up, rotating about +X (left; -X right) at a pivot at the top
    outer edge of the shoulder, (0, +-0.185, 0.28). The doll's weights also vanish inside its
    torso and its belt (a band 0.015 wide outside their surfaces), so the dress next to the
    hanging arm and the belt never move and the arm moves rigidly beyond 0.15 of its shoulder. det J > 0 on the whole doll
    surface up to about 120 degrees; beyond, LBS's collapse at half weights folds a little of
    the shoulder (reported by :func:`check_degenerate`).
    """

    name = "skin"
    summary = "linear-blend skinning with bones (builtin: the doll's arm lift)"
    analytic_jacobian = True
    PARAMS = {
        "rig": Param("choice", None, "builtin bone set (doll)", choices=("doll",)),
        "arm": Param("choice", None, "doll rig: which arm (left = +Y, right, both; default left)",
                     choices=("left", "right", "both")),
        "angle": Param("float", None, "doll rig: arm lift, degrees (default 0)", lo=0.0, hi=150.0),
        "bones": Param("data", None, "file form: list of bones (joint, axis, angle, tail, ...)"),
    }
    _BONE = {
        "name": Param("str", None, "bone name (for parent references)"),
        "joint": Param("vec3", None, "rotation center (rest position)"),
        "axis": Param("axis", (1.0, 0.0, 0.0), "rotation axis"),
        "angle": Param("float", 0.0, "rotation angle, degrees"),
        "head": Param("vec3", None, "bone segment start (default: the joint)"),
        "tail": Param("vec3", None, "bone segment end (required)"),
        "radius": Param("float", 0.05, "full influence within this distance of the segment", lo=0.0),
        "falloff": Param("float", 0.05, "influence falls to 0 over this distance beyond radius", lo=0.0, lo_open=True),
        "ramp": Param("data", None, "[s0, s1]: influence ramps in along the bone from s0 to s1 (lengths from head)"),
        "parent": Param("str", None, "name of an earlier bone whose motion this bone follows"),
    }

    def _setup(self):
        where, p = where_of(self.name), self.params
        doll_keys = [k for k in ("arm", "angle") if k in p]
        if "rig" in p:
            if "bones" in p:
                raise InputError(f"{where}: key 'bones': give rig or bones, not both")
            p.setdefault("arm", "left")
            p.setdefault("angle", 0.0)
            raw = doll.arm_bones(p["arm"])
            self._mask = doll.torso_mask
        elif "bones" in p:
            if doll_keys:
                raise InputError(f"{where}: key {doll_keys[0]!r} belongs to rig=doll; give each bone its angle")
            raw = p["bones"]
            self._mask = None
        elif doll_keys:
            raise InputError(f"{where}: key {doll_keys[0]!r} needs rig=doll")
        else:
            raise InputError(f"{where}: key 'rig': give rig=doll or bones (file form)")
        if not isinstance(raw, list) or not raw:
            raise InputError(f"{where}: key 'bones' must be a non-empty list of tables")
        if len(raw) > MAX_BONES:
            # weights and their gradients are (N, B) and (N, B, 3) per frame
            raise InputError(f"{where}: key 'bones': {len(raw)} bones, more than srf takes ({MAX_BONES})")
        self._bones = [self._bone(i, b, raw) for i, b in enumerate(raw)]
        if "bones" in p:
            p["bones"] = [{k: v for k, v in b.items() if not k.startswith("_")} for b in self._bones]

    def _bone(self, i: int, b, raw) -> dict:
        bw = f"{where_of(self.name)}: bone {i}"
        if not isinstance(b, dict):
            raise InputError(f"{bw}: expected a table")
        out = {}
        for k, v in b.items():
            if k not in self._BONE:
                raise InputError(f"{bw}: unknown key {k!r} (keys: {', '.join(self._BONE)})")
            out[k] = coerce(bw, k, self._BONE[k], v)
        for k in ("joint", "tail"):
            if k not in out:
                raise InputError(f"{bw}: key {k!r} is required")
        for k in ("joint", "head", "tail"):
            if isinstance(out.get(k), Keyframes):
                raise InputError(f"{bw}: key {k!r} cannot be keyframed (it is a rest position)")
        for k, spec in self._BONE.items():
            if k not in out and spec.default is not None:
                out[k] = spec.default
        out.setdefault("head", out["joint"])
        for k in ("radius", "falloff"):
            if isinstance(out[k], Keyframes):
                raise InputError(f"{bw}: key {k!r} cannot be keyframed (weights live in rest space)")
        head, tail = np.asarray(out["head"]), np.asarray(out["tail"])
        L = float(np.linalg.norm(tail - head))
        if L < 1e-9:
            raise InputError(f"{bw}: key 'tail' must differ from the head")
        ramp = out.get("ramp")
        if ramp is not None:
            try:
                r0, r1 = (number(bw, "ramp", v) for v in ramp)
            except (TypeError, ValueError):
                raise InputError(f"{bw}: key 'ramp' must be two numbers [s0, s1]") from None
            if not r1 > r0:
                raise InputError(f"{bw}: key 'ramp': s1 must exceed s0, got [{r0:g}, {r1:g}]")
            out["ramp"] = (r0, r1)
        if "name" in out:
            out["name"] = str(out["name"])
        parent = None
        if "parent" in out:
            names = [str(bb.get("name")) for bb in raw[:i] if isinstance(bb, dict)]
            if str(out["parent"]) not in names:
                raise InputError(f"{bw}: key 'parent': no earlier bone named {out['parent']!r}")
            parent = names.index(str(out["parent"]))
            out["parent"] = str(out["parent"])
        out["_parent"] = parent
        out["_L"] = L
        out["_a"] = (tail - head) / L
        return out

    def _transforms(self, t: float, p: dict):
        """Per bone (M (3, 3), c (3,)) with T_b x = M x + c at time t."""
        out = []
        for b in self._bones:
            angle = p["angle"] if "rig" in p else value_at(b["angle"], t)
            axis = value_at(b["axis"], t)
            axis = np.asarray(axis) / np.linalg.norm(axis)
            R = rotation_matrix(axis, angle)
            j = np.asarray(b["joint"])
            M, c = R, j - R @ j
            if b["_parent"] is not None:
                Mp, cp = out[b["_parent"]]
                M, c = Mp @ M, Mp @ c + cp
            out.append((M, c))
        return out

    def weights(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Blend weights at rest points x (N, 3): (w_bones (N, B), grad (N, B, 3), w_root (N,)).
        They depend on x alone: the last points' weights are kept, so an animation whose skin
        warp sees the rest surfels every frame computes them once."""
        x = _points(x)
        last = getattr(self, "_last_weights", None)
        if last is not None and last[0].shape == x.shape and np.array_equal(last[0], x):
            return last[1]
        out = self._weights(x)
        for a in out:
            a.flags.writeable = False  # shared with the next call
        self._last_weights = (x.copy(), out)
        return out

    def _weights(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, B = len(x), len(self._bones)
        f = np.empty((n, B))
        gf = np.empty((n, B, 3))
        mask = self._mask(x) if self._mask is not None else None
        for k, b in enumerate(self._bones):
            head, a, L = np.asarray(b["head"]), b["_a"], b["_L"]
            r = x - head
            s = r @ a
            near = head + np.clip(s, 0.0, L)[:, None] * a
            dv = x - near
            d = np.linalg.norm(dv, axis=1)
            F, dF = _smoother((d - b["radius"]) / b["falloff"])
            F, gF = 1.0 - F, -(dF / b["falloff"] / np.maximum(d, 1e-300))[:, None] * dv
            if b.get("ramp") is not None:
                r0, r1 = b["ramp"]
                A, dA = _smoother((s - r0) / (r1 - r0))
                gA = (dA / (r1 - r0))[:, None] * a
            else:
                A, gA = np.ones(n), np.zeros((n, 3))
            fk, gk = A * F, F[:, None] * gA + A[:, None] * gF
            if mask is not None:
                fk, gk = fk * mask[0], gk * mask[0][:, None] + fk[:, None] * mask[1]
            f[:, k], gf[:, k] = fk, gk
        # normalize with the root: D = prod(1 - f) + sum f (>= 1 - max f + max f > 0)
        one_m = 1.0 - f
        prod = np.prod(one_m, axis=1)
        gprod = np.zeros((n, 3))
        for k in range(B):
            others = np.prod(np.delete(one_m, k, axis=1), axis=1) if B > 1 else np.ones(n)
            gprod -= others[:, None] * gf[:, k]
        D = prod + f.sum(axis=1)
        gD = gprod + gf.sum(axis=1)
        w = f / D[:, None]
        gw = gf / D[:, None, None] - (f / D[:, None] ** 2)[:, :, None] * gD[:, None, :]
        return w, gw, prod / D

    def _eval(self, x, p, t, jac):
        from srf._kernels.warps import skin

        w, gw, w_root = self.weights(x)
        T = self._transforms(t, p)
        M = np.array([m for m, _ in T], np.float64).reshape(len(T), 3, 3)
        c = np.array([c for _, c in T], np.float64).reshape(len(T), 3)
        return skin(x, w, gw, w_root, M, c, jac)


