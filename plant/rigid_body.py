"""Rigid-body dynamics of a serial arm through Pinocchio (Eq 3.1).

``M(q) qdd + C(q, qd) qd + G(q) = tau``: mass matrix, Coriolis matrix and
gravity torques of the links, a point-mass payload at a fixed placement on
one link, and scaled link masses / inertias for deliberate model error.

A joint-space mass-matrix scale ``s`` (:meth:`RigidBody.set_mass_matrix_scale`)
turns the dynamics into ``s M(q) qdd + s C(q, qd) qd + G(q) = tau``: the
inertia of the model changes while its gravity stays. The thesis runs its MPC
with inertia values no rigid body has (Table 4.1: 1, 0.1, 0.01, 0.001 kg m^2
for the Grub, whose link alone has 0.047 kg m^2 about the joint, its gravity
unchanged), which scaling the links' masses or inertias cannot produce.

Following Pinocchio's own style, the ``pin.Model`` is the parameters and a
``pin.Data`` is scratch; each :class:`RigidBody` owns one Data, so an instance
must not be shared between threads (the simulator and each controller hold
their own, see :meth:`RigidBody.copy`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = ["PayloadMount", "RigidBody"]


@dataclass(frozen=True)
class PayloadMount:
    """Where a payload sits: a point at ``offset_m`` in the URDF frame ``frame``
    (a link or joint name; it stays valid when joints are locked and bodies merge)."""

    frame: str
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


class RigidBody:
    """Pinocchio model of the controlled joints of an arm.

    Args:
        urdf_path: URDF file.
        joint_names: the joints to keep, in state order; every other joint of
            the URDF is locked at its neutral value and the bodies fixed to the
            kept chain are merged into their parents (``pin.buildReducedModel``).
    """

    def __init__(self, urdf_path: Path, joint_names: tuple[str, ...]) -> None:
        full = pin.buildModelFromUrdf(str(urdf_path))
        unknown = [n for n in joint_names if not full.existJointName(n)]
        if unknown:
            raise ValueError(f"{urdf_path.name}: no joints named {unknown}")
        locked = [full.getJointId(n) for n in full.names[1:] if n not in joint_names]
        model = pin.buildReducedModel(full, locked, pin.neutral(full)) if locked else full
        # Map joints by name: the reduced model's order is the URDF tree order.
        order = [model.getJointId(n) for n in joint_names]
        if order != sorted(order) or any(model.joints[j].nq != 1 for j in order):
            raise ValueError("joint_names must be 1-DoF joints listed in kinematic order")
        self._init(model, tuple(joint_names))

    def _init(self, model: pin.Model, joint_names: tuple[str, ...]) -> None:
        self.model = model
        self.data = model.createData()
        self.joint_names = joint_names
        self._base_inertias = [pin.Inertia(i) for i in model.inertias]
        self._payload_kg = 0.0
        self._mount: PayloadMount | None = None
        self._mm_scale = 1.0

    def copy(self) -> "RigidBody":
        """An independent copy (own model and scratch data)."""
        new = RigidBody.__new__(RigidBody)
        new._init(pin.Model(self.model), self.joint_names)
        new._base_inertias = [pin.Inertia(i) for i in self._base_inertias]
        new.set_payload(self._payload_kg, self._mount)
        new._mm_scale = self._mm_scale
        return new

    @property
    def n_joints(self) -> int:
        return self.model.nv

    @property
    def q_min_rad(self) -> np.ndarray:
        return np.array(self.model.lowerPositionLimit, dtype=float)

    @property
    def q_max_rad(self) -> np.ndarray:
        return np.array(self.model.upperPositionLimit, dtype=float)

    @property
    def payload_kg(self) -> float:
        return self._payload_kg

    @property
    def mass_matrix_scale(self) -> float:
        """s of ``s M qdd + s C qd + G = tau`` (1: the rigid body as built)."""
        return self._mm_scale

    @property
    def total_mass_kg(self) -> float:
        """Mass of the moving links (the fixed base excluded), payload included."""
        return float(sum(self.model.inertias[j].mass for j in range(1, self.model.njoints)))

    # -- parameters ---------------------------------------------------------
    def set_payload(self, payload_kg: float, mount: PayloadMount | None) -> None:
        """Attach a point mass ``payload_kg`` at ``mount`` (0 detaches it).

        Mutates this instance: the payload is a parameter of the model, not
        something an algorithm changes.
        """
        self._payload_kg = float(payload_kg)
        self._mount = mount
        for j in range(self.model.njoints):
            self.model.inertias[j] = pin.Inertia(self._base_inertias[j])
        if payload_kg > 0.0:
            if mount is None:
                raise ValueError("a payload needs a mount")
            if not self.model.existFrame(mount.frame):
                raise ValueError(f"no frame {mount.frame!r} to mount a payload on")
            frame = self.model.frames[self.model.getFrameId(mount.frame)]
            lever = frame.placement.act(np.array(mount.offset_m, dtype=float))  # in the parent joint's frame
            point = pin.Inertia(payload_kg, lever, np.zeros((3, 3)))
            self.model.inertias[frame.parentJoint] = self.model.inertias[frame.parentJoint] + point

    def scale_links(self, mass_scale: np.ndarray, inertia_scale: np.ndarray) -> None:
        """Scale each moving link's mass and rotational inertia (about its CoM).

        ``mass_scale`` and ``inertia_scale`` have shape (n_joints,), one factor
        per link in joint order; the centre of mass stays where it is. Used to
        make a true plant or a controller model deliberately wrong (Fig 3.4).
        Mutates this instance; a payload stays as it is.
        """
        mass_scale = np.broadcast_to(np.asarray(mass_scale, dtype=float), (self.n_joints,))
        inertia_scale = np.broadcast_to(np.asarray(inertia_scale, dtype=float), (self.n_joints,))
        if np.any(mass_scale <= 0) or np.any(inertia_scale <= 0):
            raise ValueError("mass and inertia scales must be positive")
        for k, jname in enumerate(self.joint_names):
            jid = self.model.getJointId(jname)
            base = self._base_inertias[jid]
            self._base_inertias[jid] = pin.Inertia(
                base.mass * mass_scale[k], base.lever.copy(), base.inertia * inertia_scale[k]
            )
        self.set_payload(self._payload_kg, self._mount)

    def set_mass_matrix_scale(self, scale: float) -> None:
        """Scale the joint-space mass matrix: ``M' = s M`` (hence ``C' = s C``,
        the Christoffel symbols being linear in M), gravity G unchanged.

        This is how a model gets the inertia values of thesis Table 4.1 (e.g.
        0.01 kg m^2 for the Grub, below its bare link's 0.047) while keeping
        the gravity of its links: no mass distribution has that pair. Every
        dynamics method of this class follows ``s``; payload and link changes
        keep it. Mutates this instance (see :meth:`ArmModel.with_mass_matrix_scale`
        for a copy).

        Raises:
            ValueError: ``scale`` not finite or not > 0.
        """
        s = float(scale)
        if not (math.isfinite(s) and s > 0.0):
            raise ValueError(f"mass-matrix scale must be finite and > 0, got {scale!r}")
        self._mm_scale = s

    # -- dynamics (Eq 3.1, with M and C scaled by s) ------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """s M(q), shape (n, n), symmetric positive definite, kg m^2."""
        # Pinocchio 4's Python binding returns the full symmetric matrix (tested).
        m = pin.crba(self.model, self.data, q).copy()
        return m if self._mm_scale == 1.0 else m * self._mm_scale

    def coriolis_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """s C(q, qd), shape (n, n), with Mdot - 2C skew-symmetric (Christoffel form)."""
        c = pin.computeCoriolisMatrix(self.model, self.data, q, qd).copy()
        return c if self._mm_scale == 1.0 else c * self._mm_scale

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q), shape (n,), N m: the joint torques gravity demands (tau = G holds still)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def potential_energy(self, q: np.ndarray) -> float:
        """Gravitational potential energy, J (zero at the base height)."""
        return float(pin.computePotentialEnergy(self.model, self.data, q))

    def kinetic_energy(self, q: np.ndarray, qd: np.ndarray) -> float:
        """0.5 qd^T s M(q) qd, J (with G unchanged, ``s T + V`` is what the
        scaled dynamics conserve)."""
        return self._mm_scale * float(pin.computeKineticEnergy(self.model, self.data, q, qd))

    def _equivalent_torque(self, q: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """tau' = (tau - G)/s + G: the torque under which the unscaled body
        accelerates as the scaled one does under tau, since
        (sM)^-1 (tau - sC qd - G) = M^-1 (tau' - C qd - G)."""
        g = self.gravity(q)
        return (np.asarray(tau, dtype=float) - g) / self._mm_scale + g

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """qdd = (s M(q))^-1 (tau - s C(q, qd) qd - G(q)) by the articulated-body
        algorithm (at the equivalent torque when s != 1)."""
        if self._mm_scale != 1.0:
            tau = self._equivalent_torque(q, tau)
        return pin.aba(self.model, self.data, q, qd, tau)

    def forward_dynamics_derivatives(
        self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Analytic d qdd/dq, d qdd/dqd and d qdd/dtau = (s M(q))^-1 of
        :meth:`forward_dynamics` (Pinocchio's ABA derivatives), each (n, n),
        for a fixed ``tau``.

        With s != 1 the ABA runs at tau' = (tau - G(q))/s + G(q), which
        depends on q: d qdd/dq = ABA_dq(tau') + M^-1 (1 - 1/s) dG/dq, while
        d qdd/dqd = ABA_dqd(tau') and d qdd/dtau = M^-1 / s.
        """
        s = self._mm_scale
        if s == 1.0:
            ddq_dq, ddq_dv, minv = pin.computeABADerivatives(self.model, self.data, q, qd, tau)
            return ddq_dq.copy(), ddq_dv.copy(), minv.copy()
        tau_eq = self._equivalent_torque(q, tau)
        dtau_eq_dq = (1.0 - 1.0 / s) * self.gravity_derivative(q)
        ddq_dq, ddq_dv, minv = pin.computeABADerivatives(self.model, self.data, q, qd, tau_eq)
        minv = minv.copy()
        return ddq_dq + minv @ dtau_eq_dq, ddq_dv.copy(), minv / s

    def gravity_derivative(self, q: np.ndarray) -> np.ndarray:
        """dG/dq, (n, n), N m / rad."""
        return pin.computeGeneralizedGravityDerivatives(self.model, self.data, q).copy()

    def mass_matrix_inverse(self, q: np.ndarray) -> np.ndarray:
        """(s M(q))^-1, (n, n), symmetric (Pinocchio's O(n^2) algorithm)."""
        minv = pin.computeMinverse(self.model, self.data, q).copy()
        return minv if self._mm_scale == 1.0 else minv / self._mm_scale

    def frame_position(self, q: np.ndarray, frame: str) -> np.ndarray:
        """World position of a URDF frame (or joint), m."""
        fid = self.model.getFrameId(frame)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[fid].translation.copy()
