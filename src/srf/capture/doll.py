"""The builtin doll's measurements and its bone rig (design §5, §8).

The doll (``srf.capture.scenes``, scene ``doll``) is modelled in these units and then lifted by
:data:`LIFT` so that its bounding box is centred; the measurements here are as modelled, and the
rig works in the lifted (world) frame. Its model and its skinning rig (``skin:rig=doll``,
:mod:`srf.warps.skinning`) both read them from here, so moving an arm moves its bones too.
"""

from __future__ import annotations

import functools

import numpy as np

#: Translation applied to every part after modelling (world = modelled + LIFT).
LIFT = np.array([0.0, 0.0, 0.05])
#: The dress and torso: a surface of revolution about +Z with radius BODY_R at heights BODY_Z
#: (modelled; a monotone cubic between them).
BODY_Z = np.array([-0.64, -0.55, -0.40, -0.22, -0.08, 0.0, 0.10, 0.19, 0.26, 0.31, 0.35, 0.44])
BODY_R = np.array([0.335, 0.318, 0.265, 0.195, 0.14, 0.125, 0.138, 0.148, 0.138, 0.10, 0.055, 0.05])
#: The left arm (+Y): a capsule from the shoulder (radius ARM_RADII[0]) to the hand
#: (ARM_RADII[1]), modelled; the right arm mirrors y.
ARM_SHOULDER = np.array([0.0, 0.14, 0.25])
ARM_HAND = np.array([0.07, 0.30, -0.07])
ARM_RADII = (0.052, 0.04)
#: The gold belt: a cord of three strands (``srf.capture.scenes._cord``) about +Z at the waist,
#: core circle of BELT_RADIUS at BELT_Z (modelled), strands of BELT_STRAND radius wound at
#: 1.16 * BELT_STRAND from the core, so the cord fills a torus of tube radius BELT_TUBE. The
#: hanging arm clears it by 0.027 (more than TORSO_BAND): the belt never runs through an arm.
BELT_RADIUS = 0.145
BELT_Z = 0.0
BELT_STRAND = 0.018
BELT_TUBE = 2.16 * BELT_STRAND

# The rig, tuned on the doll's surface (docs/warps.md): the pivot sits at the top outer edge of
# the shoulder so that the shoulder top, which the raised arm compresses, is near it; the weight
# ramps in along the bone over s in [-0.05, 0.12] from the capsule's top center; full weight
# within 0.072 of the bone segment (the arm's radius 0.052 plus 0.02, as far as impostor
# surfels stray from the mesh), none beyond 0.122 (the head is 0.143 away); none inside the
# torso or the belt, full 0.015 outside them (the hanging arm clears the dress by >= 0.028 beyond
# 0.15 of the shoulder and the belt by 0.027, so it moves rigidly there and the belt stays).
_PIVOT_OFFSET = np.array([0.0, 0.045, -0.02])
_BONE_SHAPE = {"radius": 0.072, "falloff": 0.05, "ramp": (-0.05, 0.12)}
TORSO_BAND = 0.015


def arm(side: str) -> tuple[np.ndarray, np.ndarray]:
    """(shoulder, hand) (3,) f8 of the ``side`` arm ("left" at +Y, "right"), modelled."""
    m = np.array([1.0, 1.0 if side == "left" else -1.0, 1.0])
    return ARM_SHOULDER * m, ARM_HAND * m


def arm_bones(which: str) -> list[dict]:
    """The skinning bones (``srf.warps.skinning.Skin`` bone dicts, world frame) that raise the
    doll's ``which`` arm(s): "left", "right" or "both". Each rotates outward and up about +X
    (left; -X right) at a pivot at the top outer edge of its shoulder."""
    bones = []
    for side in (("left", "right") if which == "both" else (which,)):
        shoulder, hand = (x + LIFT for x in arm(side))
        m = np.array([1.0, 1.0 if side == "left" else -1.0, 1.0])
        bones.append({
            "name": f"arm_{side}", "joint": tuple(shoulder + _PIVOT_OFFSET * m),
            # raising either arm outward: +X lifts the +Y arm, -X the -Y arm
            "axis": (1.0, 0.0, 0.0) if side == "left" else (-1.0, 0.0, 0.0),
            "head": tuple(shoulder), "tail": tuple(hand),
            **_BONE_SHAPE,
        })
    return bones


@functools.lru_cache(maxsize=1)
def _torso_profile():
    from scipy.interpolate import PchipInterpolator

    f = PchipInterpolator(BODY_Z + LIFT[2], BODY_R)
    return f, f.derivative()


def torso_mask(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skinning weight factor of points x (N, 3) (world): 0 inside the doll's torso and inside
    its belt's torus, 1 beyond TORSO_BAND outside both (the product of two smootherstep ramps:
    the torso's in the radial gap, the belt's in the distance from its torus), and its gradient:
    (N,), (N, 3)."""
    from srf.warps.base import _smoother

    r, dr = _torso_profile()
    z_lo, z_hi = BODY_Z[0] + LIFT[2], BODY_Z[-1] + LIFT[2]
    rho = np.hypot(x[:, 0], x[:, 1])
    z = np.clip(x[:, 2], z_lo, z_hi)
    mt, dmt = _smoother((rho - r(z)) / TORSO_BAND)
    safe = np.maximum(rho, 1e-12)
    er = np.stack([x[:, 0] / safe, x[:, 1] / safe, np.zeros(len(x))], 1)  # radial unit vector
    inrange = (x[:, 2] > z_lo) & (x[:, 2] < z_hi)
    gt = er + np.stack([np.zeros(len(x)), np.zeros(len(x)), -dr(z) * inrange], 1)
    gt *= (dmt / TORSO_BAND)[:, None]
    # the belt: distance from its core circle in the (rho, z) half-plane, less the tube
    dz = x[:, 2] - (BELT_Z + LIFT[2])
    drho = rho - BELT_RADIUS
    dist = np.hypot(drho, dz)
    mb, dmb = _smoother((dist - BELT_TUBE) / TORSO_BAND)
    sd = np.maximum(dist, 1e-12)
    gb = (drho / sd)[:, None] * er
    gb[:, 2] += dz / sd
    gb *= (dmb / TORSO_BAND)[:, None]
    return mt * mb, gt * mb[:, None] + mt[:, None] * gb
