"""Rigid-body dynamics of a serial chain of revolute joints, compiled (Eq 3.1).

The same ``M(q) qdd + C(q, qd) qd + G(q) = tau`` that :class:`~plant.rigid_body.RigidBody`
computes through Pinocchio, for the arms softarm has (every joint revolute, each
body's parent the previous one), written as plain loops and compiled with numba
so that a simulator can integrate many steps in one call instead of calling
Pinocchio from Python four times per RK4 step:

- :func:`articulated_body`: Featherstone's articulated-body algorithm (ABA),
  qdd from (q, qd, tau), gravity as the base's acceleration (Pinocchio's
  ``aba``);
- :func:`gravity_at_rest`: G(q), the recursive Newton-Euler algorithm at rest
  (Pinocchio's ``computeGeneralizedGravity``).

Both are compiled kernels that take the chain as ``*chain`` and a scratch array
(allocated once for a batch of calls); :func:`forward_dynamics` and
:func:`gravity_torques` call them from Python.

Spatial vectors follow Pinocchio's convention: motion = [linear; angular],
force = [linear; angular], each body's quantities in its joint frame.
:class:`Chain` holds the parameters as arrays, read from the Pinocchio model
(the URDF's joint placements, axes and link inertias, payload included), so it
follows a payload or scaled links when rebuilt (:func:`chain_of`). Tests hold
both functions equal to Pinocchio's to rounding on all three plants.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from plant.rigid_body import RigidBody

__all__ = ["Chain", "chain_of", "WORKSPACE_ROWS", "articulated_body", "gravity_at_rest", "forward_dynamics", "gravity_torques"]

_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}


class Chain(NamedTuple):
    """A serial chain's parameters, joint i's body the child of joint i - 1's.

    rotation (n, 3, 3), translation (n, 3): the placement of joint i in its
    parent's frame (Pinocchio's ``jointPlacements``); axis (n, 3): the unit
    rotation axis in joint i's frame; mass (n,), com (n, 3): body i's mass and
    centre of mass, and inertia (n, 3, 3) its rotational inertia about joint
    i's origin, ``Ibar - m [c][c]`` (Ibar about the centre of mass), all in
    joint i's frame; gravity (3,): the gravity vector in the base frame (m/s^2).
    Pass it to the kernels as ``*chain``.
    """

    rotation: np.ndarray
    translation: np.ndarray
    axis: np.ndarray
    mass: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    gravity: np.ndarray


def chain_of(body: RigidBody) -> Chain:
    """The :class:`Chain` of ``body``'s Pinocchio model as it is now (payload and
    scaled links included). Raises ValueError for a joint that is not revolute
    or a tree that is not a chain. The mass-matrix scale of
    :meth:`RigidBody.set_mass_matrix_scale` is not part of it (the caller applies it)."""
    model = body.model
    n = model.njoints - 1
    rotation, translation = np.empty((n, 3, 3)), np.empty((n, 3))
    axis, mass, com, inertia = np.empty((n, 3)), np.empty(n), np.empty((n, 3)), np.empty((n, 3, 3))
    for i in range(1, model.njoints):
        joint = model.joints[i]
        kind = joint.shortname()
        if model.parents[i] != i - 1:
            raise ValueError(f"{model.names[i]}: not a serial chain (parent {model.parents[i]})")
        if kind in _AXES:
            axis[i - 1] = _AXES[kind]
        elif kind == "JointModelRevoluteUnaligned":
            axis[i - 1] = np.asarray(joint.axis, dtype=float)
        else:
            raise ValueError(f"{model.names[i]}: {kind} is not a revolute joint")
        placement = model.jointPlacements[i]
        rotation[i - 1], translation[i - 1] = placement.rotation, placement.translation
        spatial = model.inertias[i]
        mass[i - 1], com[i - 1] = spatial.mass, spatial.lever
        inertia[i - 1] = spatial.matrix()[3:, 3:]  # Ibar - m [c][c]: the rotational inertia about the origin
    return Chain(rotation, translation, axis, mass, com, inertia, np.array(model.gravity.linear, dtype=float))


def forward_dynamics(chain: Chain, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """qdd = M(q)^-1 (tau - C(q, qd) qd - G(q)) (:func:`articulated_body`), from Python."""
    out = np.empty(len(q))
    articulated_body(*chain, np.asarray(q, float), np.asarray(qd, float), np.asarray(tau, float), out,
                     np.empty((len(q), WORKSPACE_ROWS)))
    return out


def gravity_torques(chain: Chain, q: np.ndarray) -> np.ndarray:
    """G(q) (:func:`gravity_at_rest`), from Python."""
    out = np.empty(len(q))
    gravity_at_rest(*chain, np.asarray(q, float), out, np.empty((len(q), WORKSPACE_ROWS)))
    return out


WORKSPACE_ROWS = 62
"""Scratch per joint of :func:`articulated_body` and :func:`gravity_at_rest`: pass
``np.empty((n, WORKSPACE_ROWS))``, allocated once for a batch of calls."""


@njit(cache=True)
def _joint_rotation(rotation: np.ndarray, axis: np.ndarray, i: int, angle: float, out: np.ndarray) -> None:
    """out (9,) = R_placement @ R_axis(angle), row-major: joint i's frame in its
    parent's (Rodrigues' formula, written so that an axis-aligned joint gets
    exact 0 / 1 / +-cos / +-sin)."""
    a0, a1, a2 = axis[i, 0], axis[i, 1], axis[i, 2]
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    j00, j11, j22 = a0 * a0 + c * (1.0 - a0 * a0), a1 * a1 + c * (1.0 - a1 * a1), a2 * a2 + c * (1.0 - a2 * a2)
    j01, j10 = t * a0 * a1 - s * a2, t * a0 * a1 + s * a2
    j02, j20 = t * a0 * a2 + s * a1, t * a0 * a2 - s * a1
    j12, j21 = t * a1 * a2 - s * a0, t * a1 * a2 + s * a0
    p = rotation[i]
    for r in range(3):
        out[3 * r] = p[r, 0] * j00 + p[r, 1] * j10 + p[r, 2] * j20
        out[3 * r + 1] = p[r, 0] * j01 + p[r, 1] * j11 + p[r, 2] * j21
        out[3 * r + 2] = p[r, 0] * j02 + p[r, 1] * j12 + p[r, 2] * j22


# Workspace columns per joint (see WORKSPACE_ROWS)
_R, _V, _W, _CV, _CW, _A, _B, _D, _PF, _PN, _UL, _UA, _DU = 0, 9, 12, 15, 18, 21, 30, 39, 48, 51, 54, 57, 60


@njit(cache=True)
def articulated_body(
    rotation: np.ndarray, translation: np.ndarray, axis: np.ndarray, mass: np.ndarray, com: np.ndarray,
    inertia: np.ndarray, gravity: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, out: np.ndarray,
    work: np.ndarray,
) -> None:
    """out = qdd = M(q)^-1 (tau - C(q, qd) qd - G(q)) by the articulated-body
    algorithm (Featherstone; Pinocchio's ``aba``), gravity as the base's
    acceleration. Spatial quantities in 3 x 3 blocks: an articulated inertia
    [[A, B], [B', D]] maps a motion (v, w) to the force (A v + B w, B' v + D w).
    ``work`` (n, WORKSPACE_ROWS) is scratch."""
    n = q.shape[0]
    f, nn = np.empty(3), np.empty(3)
    rx, rot3 = np.empty((3, 3, 3)), np.empty((3, 3, 3))  # R X, then R X R' for X = A, B, D
    ap, pb = np.empty((3, 3)), np.empty((3, 3))  # Ar P, P Br
    # pass 1, base to tip: velocities, bias accelerations v x S qd, rigid inertias, bias forces v x* I v
    for i in range(n):
        _joint_rotation(rotation, axis, i, q[i], work[i, _R:_R + 9])
        r = work[i, _R:_R + 9]
        if i > 0:
            pw0, pw1, pw2 = work[i - 1, _W], work[i - 1, _W + 1], work[i - 1, _W + 2]
            p0, p1, p2 = translation[i, 0], translation[i, 1], translation[i, 2]
            x0 = work[i - 1, _V] - (p1 * pw2 - p2 * pw1)
            x1 = work[i - 1, _V + 1] - (p2 * pw0 - p0 * pw2)
            x2 = work[i - 1, _V + 2] - (p0 * pw1 - p1 * pw0)
            v0, v1, v2 = r[0] * x0 + r[3] * x1 + r[6] * x2, r[1] * x0 + r[4] * x1 + r[7] * x2, r[2] * x0 + r[5] * x1 + r[8] * x2
            w0, w1, w2 = r[0] * pw0 + r[3] * pw1 + r[6] * pw2, r[1] * pw0 + r[4] * pw1 + r[7] * pw2, r[2] * pw0 + r[5] * pw1 + r[8] * pw2
        else:
            v0 = v1 = v2 = w0 = w1 = w2 = 0.0
        s0, s1, s2 = axis[i, 0] * qd[i], axis[i, 1] * qd[i], axis[i, 2] * qd[i]  # the joint's own velocity
        w0 += s0
        w1 += s1
        w2 += s2
        work[i, _V], work[i, _V + 1], work[i, _V + 2] = v0, v1, v2
        work[i, _W], work[i, _W + 1], work[i, _W + 2] = w0, w1, w2
        work[i, _CV], work[i, _CV + 1], work[i, _CV + 2] = v1 * s2 - v2 * s1, v2 * s0 - v0 * s2, v0 * s1 - v1 * s0
        work[i, _CW], work[i, _CW + 1], work[i, _CW + 2] = w1 * s2 - w2 * s1, w2 * s0 - w0 * s2, w0 * s1 - w1 * s0
        m = mass[i]
        c0, c1, c2 = com[i, 0], com[i, 1], com[i, 2]
        io = inertia[i]
        for k in range(9):
            work[i, _A + k] = 0.0
        work[i, _A], work[i, _A + 4], work[i, _A + 8] = m, m, m
        # B = -m [c]
        work[i, _B], work[i, _B + 1], work[i, _B + 2] = 0.0, m * c2, -m * c1
        work[i, _B + 3], work[i, _B + 4], work[i, _B + 5] = -m * c2, 0.0, m * c0
        work[i, _B + 6], work[i, _B + 7], work[i, _B + 8] = m * c1, -m * c0, 0.0
        for a in range(3):
            for b in range(3):
                work[i, _D + 3 * a + b] = io[a, b]
        # momentum h = m (v - c x w), l = m c x v + Io w
        h0, h1, h2 = m * (v0 - (c1 * w2 - c2 * w1)), m * (v1 - (c2 * w0 - c0 * w2)), m * (v2 - (c0 * w1 - c1 * w0))
        l0 = m * (c1 * v2 - c2 * v1) + io[0, 0] * w0 + io[0, 1] * w1 + io[0, 2] * w2
        l1 = m * (c2 * v0 - c0 * v2) + io[1, 0] * w0 + io[1, 1] * w1 + io[1, 2] * w2
        l2 = m * (c0 * v1 - c1 * v0) + io[2, 0] * w0 + io[2, 1] * w1 + io[2, 2] * w2
        work[i, _PF], work[i, _PF + 1], work[i, _PF + 2] = w1 * h2 - w2 * h1, w2 * h0 - w0 * h2, w0 * h1 - w1 * h0
        work[i, _PN] = w1 * l2 - w2 * l1 + v1 * h2 - v2 * h1
        work[i, _PN + 1] = w2 * l0 - w0 * l2 + v2 * h0 - v0 * h2
        work[i, _PN + 2] = w0 * l1 - w1 * l0 + v0 * h1 - v1 * h0
    # pass 2, tip to base: articulated inertias and bias forces
    for i in range(n - 1, -1, -1):
        wk = work[i]
        a0, a1, a2 = axis[i, 0], axis[i, 1], axis[i, 2]
        for k in range(3):  # U = IA S = (B a, D a)
            wk[_UL + k] = wk[_B + 3 * k] * a0 + wk[_B + 3 * k + 1] * a1 + wk[_B + 3 * k + 2] * a2
            wk[_UA + k] = wk[_D + 3 * k] * a0 + wk[_D + 3 * k + 1] * a1 + wk[_D + 3 * k + 2] * a2
        d = a0 * wk[_UA] + a1 * wk[_UA + 1] + a2 * wk[_UA + 2]
        u = tau[i] - (a0 * wk[_PN] + a1 * wk[_PN + 1] + a2 * wk[_PN + 2])
        wk[_DU], wk[_DU + 1] = d, u
        if i == 0:
            break
        k_d = 1.0 / d
        ku = u * k_d
        # Ia = IA - U U' / d, and pa = pA + Ia c + U u / d
        for a in range(3):
            for b in range(3):
                wk[_A + 3 * a + b] -= wk[_UL + a] * wk[_UL + b] * k_d
                wk[_B + 3 * a + b] -= wk[_UL + a] * wk[_UA + b] * k_d
                wk[_D + 3 * a + b] -= wk[_UA + a] * wk[_UA + b] * k_d
        for a in range(3):
            fa = wk[_PF + a] + wk[_UL + a] * ku
            na = wk[_PN + a] + wk[_UA + a] * ku
            for b in range(3):
                fa += wk[_A + 3 * a + b] * wk[_CV + b] + wk[_B + 3 * a + b] * wk[_CW + b]
                na += wk[_B + 3 * b + a] * wk[_CV + b] + wk[_D + 3 * a + b] * wk[_CW + b]
            f[a], nn[a] = fa, na
        # to the parent: rotate by R (X -> R X R'), then shift by p (P = [p]):
        # A += Ar, B += Br - Ar P, D += Dr + P Br + (P Br)' - P Ar P, f += R f, n += R n + p x R f
        r = wk[_R:_R + 9]
        for blk in range(3):
            off = _A + 9 * blk
            for a in range(3):
                for b in range(3):
                    rx[blk, a, b] = r[3 * a] * wk[off + b] + r[3 * a + 1] * wk[off + 3 + b] + r[3 * a + 2] * wk[off + 6 + b]
        for blk in range(3):
            for a in range(3):
                for b in range(3):
                    rot3[blk, a, b] = rx[blk, a, 0] * r[3 * b] + rx[blk, a, 1] * r[3 * b + 1] + rx[blk, a, 2] * r[3 * b + 2]
        p0, p1, p2 = translation[i, 0], translation[i, 1], translation[i, 2]
        for a in range(3):
            ar0, ar1, ar2 = rot3[0, a, 0], rot3[0, a, 1], rot3[0, a, 2]
            ap[a, 0], ap[a, 1], ap[a, 2] = ar1 * p2 - ar2 * p1, ar2 * p0 - ar0 * p2, ar0 * p1 - ar1 * p0
        for b in range(3):
            br0, br1, br2 = rot3[1, 0, b], rot3[1, 1, b], rot3[1, 2, b]
            pb[0, b], pb[1, b], pb[2, b] = p1 * br2 - p2 * br1, p2 * br0 - p0 * br2, p0 * br1 - p1 * br0
        pk = work[i - 1]
        for a in range(3):
            for b in range(3):
                pap = (p1 * ap[2, b] - p2 * ap[1, b]) if a == 0 else ((p2 * ap[0, b] - p0 * ap[2, b]) if a == 1 else (p0 * ap[1, b] - p1 * ap[0, b]))
                pk[_A + 3 * a + b] += rot3[0, a, b]
                pk[_B + 3 * a + b] += rot3[1, a, b] - ap[a, b]
                pk[_D + 3 * a + b] += rot3[2, a, b] + pb[a, b] + pb[b, a] - pap
        rf0 = r[0] * f[0] + r[1] * f[1] + r[2] * f[2]
        rf1 = r[3] * f[0] + r[4] * f[1] + r[5] * f[2]
        rf2 = r[6] * f[0] + r[7] * f[1] + r[8] * f[2]
        pk[_PF] += rf0
        pk[_PF + 1] += rf1
        pk[_PF + 2] += rf2
        pk[_PN] += r[0] * nn[0] + r[1] * nn[1] + r[2] * nn[2] + p1 * rf2 - p2 * rf1
        pk[_PN + 1] += r[3] * nn[0] + r[4] * nn[1] + r[5] * nn[2] + p2 * rf0 - p0 * rf2
        pk[_PN + 2] += r[6] * nn[0] + r[7] * nn[1] + r[8] * nn[2] + p0 * rf1 - p1 * rf0
    # pass 3, base to tip: accelerations (the base's: -gravity)
    pv0, pv1, pv2 = -gravity[0], -gravity[1], -gravity[2]
    pw0 = pw1 = pw2 = 0.0
    for i in range(n):
        wk = work[i]
        r = wk[_R:_R + 9]
        p0, p1, p2 = translation[i, 0], translation[i, 1], translation[i, 2]
        x0 = pv0 - (p1 * pw2 - p2 * pw1)
        x1 = pv1 - (p2 * pw0 - p0 * pw2)
        x2 = pv2 - (p0 * pw1 - p1 * pw0)
        al0 = r[0] * x0 + r[3] * x1 + r[6] * x2 + wk[_CV]
        al1 = r[1] * x0 + r[4] * x1 + r[7] * x2 + wk[_CV + 1]
        al2 = r[2] * x0 + r[5] * x1 + r[8] * x2 + wk[_CV + 2]
        aw0 = r[0] * pw0 + r[3] * pw1 + r[6] * pw2 + wk[_CW]
        aw1 = r[1] * pw0 + r[4] * pw1 + r[7] * pw2 + wk[_CW + 1]
        aw2 = r[2] * pw0 + r[5] * pw1 + r[8] * pw2 + wk[_CW + 2]
        dot = wk[_UL] * al0 + wk[_UL + 1] * al1 + wk[_UL + 2] * al2 + wk[_UA] * aw0 + wk[_UA + 1] * aw1 + wk[_UA + 2] * aw2
        qdd = (wk[_DU + 1] - dot) / wk[_DU]
        out[i] = qdd
        pv0, pv1, pv2 = al0, al1, al2
        pw0, pw1, pw2 = aw0 + axis[i, 0] * qdd, aw1 + axis[i, 1] * qdd, aw2 + axis[i, 2] * qdd


@njit(cache=True)
def gravity_at_rest(
    rotation: np.ndarray, translation: np.ndarray, axis: np.ndarray, mass: np.ndarray, com: np.ndarray,
    inertia: np.ndarray, gravity: np.ndarray, q: np.ndarray, out: np.ndarray, work: np.ndarray,
) -> None:
    """out = G(q): the joint torques that hold the chain still against gravity
    (recursive Newton-Euler at qd = qdd = 0; Pinocchio's ``computeGeneralizedGravity``).
    ``work`` (n, WORKSPACE_ROWS) is scratch."""
    n = q.shape[0]
    pv0, pv1, pv2 = -gravity[0], -gravity[1], -gravity[2]
    pw0 = pw1 = pw2 = 0.0
    for i in range(n):  # accelerations and the forces they take
        _joint_rotation(rotation, axis, i, q[i], work[i, _R:_R + 9])
        r = work[i, _R:_R + 9]
        p0, p1, p2 = translation[i, 0], translation[i, 1], translation[i, 2]
        x0 = pv0 - (p1 * pw2 - p2 * pw1)
        x1 = pv1 - (p2 * pw0 - p0 * pw2)
        x2 = pv2 - (p0 * pw1 - p1 * pw0)
        v0, v1, v2 = r[0] * x0 + r[3] * x1 + r[6] * x2, r[1] * x0 + r[4] * x1 + r[7] * x2, r[2] * x0 + r[5] * x1 + r[8] * x2
        w0, w1, w2 = r[0] * pw0 + r[3] * pw1 + r[6] * pw2, r[1] * pw0 + r[4] * pw1 + r[7] * pw2, r[2] * pw0 + r[5] * pw1 + r[8] * pw2
        m = mass[i]
        c0, c1, c2 = com[i, 0], com[i, 1], com[i, 2]
        io = inertia[i]
        h0, h1, h2 = m * (v0 - (c1 * w2 - c2 * w1)), m * (v1 - (c2 * w0 - c0 * w2)), m * (v2 - (c0 * w1 - c1 * w0))
        work[i, _PF], work[i, _PF + 1], work[i, _PF + 2] = h0, h1, h2
        work[i, _PN] = m * (c1 * v2 - c2 * v1) + io[0, 0] * w0 + io[0, 1] * w1 + io[0, 2] * w2
        work[i, _PN + 1] = m * (c2 * v0 - c0 * v2) + io[1, 0] * w0 + io[1, 1] * w1 + io[1, 2] * w2
        work[i, _PN + 2] = m * (c0 * v1 - c1 * v0) + io[2, 0] * w0 + io[2, 1] * w1 + io[2, 2] * w2
        pv0, pv1, pv2, pw0, pw1, pw2 = v0, v1, v2, w0, w1, w2
    for i in range(n - 1, -1, -1):  # the torques, forces carried to the parents
        wk = work[i]
        out[i] = axis[i, 0] * wk[_PN] + axis[i, 1] * wk[_PN + 1] + axis[i, 2] * wk[_PN + 2]
        if i > 0:
            r = wk[_R:_R + 9]
            p0, p1, p2 = translation[i, 0], translation[i, 1], translation[i, 2]
            f0, f1, f2, n0, n1, n2 = wk[_PF], wk[_PF + 1], wk[_PF + 2], wk[_PN], wk[_PN + 1], wk[_PN + 2]
            rf0 = r[0] * f0 + r[1] * f1 + r[2] * f2
            rf1 = r[3] * f0 + r[4] * f1 + r[5] * f2
            rf2 = r[6] * f0 + r[7] * f1 + r[8] * f2
            pk = work[i - 1]
            pk[_PF] += rf0
            pk[_PF + 1] += rf1
            pk[_PF + 2] += rf2
            pk[_PN] += r[0] * n0 + r[1] * n1 + r[2] * n2 + p1 * rf2 - p2 * rf1
            pk[_PN + 1] += r[3] * n0 + r[4] * n1 + r[5] * n2 + p2 * rf0 - p0 * rf2
            pk[_PN + 2] += r[6] * n0 + r[7] * n1 + r[8] * n2 + p0 * rf1 - p1 * rf0
