"""Rigid-body dynamics of a serial arm through Pinocchio (Eq 3.1).

``M(q) qdd + C(q, qd) qd + G(q) = tau``: mass matrix, Coriolis matrix and
gravity torques of the links, a point-mass payload at a fixed placement on
one link, and scaled link masses / inertias for deliberate model error.

Following Pinocchio's own style, the ``pin.Model`` is the parameters and a
``pin.Data`` is scratch; each :class:`RigidBody` owns one Data, so an instance
must not be shared between threads (the simulator and each controller hold
their own, see :meth:`RigidBody.copy`).
"""

from __future__ import annotations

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

    def copy(self) -> "RigidBody":
        """An independent copy (own model and scratch data)."""
        new = RigidBody.__new__(RigidBody)
        new._init(pin.Model(self.model), self.joint_names)
        new._base_inertias = [pin.Inertia(i) for i in self._base_inertias]
        new.set_payload(self._payload_kg, self._mount)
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

    # -- dynamics (Eq 3.1) --------------------------------------------------
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), shape (n, n), symmetric positive definite, kg m^2."""
        # Pinocchio 4's Python binding returns the full symmetric matrix (tested).
        return pin.crba(self.model, self.data, q).copy()

    def coriolis_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """C(q, qd), shape (n, n), with Mdot - 2C skew-symmetric (Christoffel form)."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, qd).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q), shape (n,), N m: the joint torques gravity demands (tau = G holds still)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def potential_energy(self, q: np.ndarray) -> float:
        """Gravitational potential energy, J (zero at the base height)."""
        return float(pin.computePotentialEnergy(self.model, self.data, q))

    def kinetic_energy(self, q: np.ndarray, qd: np.ndarray) -> float:
        """0.5 qd^T M(q) qd, J."""
        return float(pin.computeKineticEnergy(self.model, self.data, q, qd))

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """qdd = M(q)^-1 (tau - C(q, qd) qd - G(q)) by the articulated-body algorithm."""
        return pin.aba(self.model, self.data, q, qd, tau)

    def forward_dynamics_derivatives(
        self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Analytic d qdd/dq, d qdd/dqd and M(q)^-1 of :meth:`forward_dynamics`
        (Pinocchio's ABA derivatives), each (n, n), for a fixed ``tau``."""
        ddq_dq, ddq_dv, minv = pin.computeABADerivatives(self.model, self.data, q, qd, tau)
        return ddq_dq.copy(), ddq_dv.copy(), minv.copy()

    def gravity_derivative(self, q: np.ndarray) -> np.ndarray:
        """dG/dq, (n, n), N m / rad."""
        return pin.computeGeneralizedGravityDerivatives(self.model, self.data, q).copy()

    def mass_matrix_inverse(self, q: np.ndarray) -> np.ndarray:
        """M(q)^-1, (n, n), symmetric (Pinocchio's O(n^2) algorithm)."""
        return pin.computeMinverse(self.model, self.data, q).copy()

    def frame_position(self, q: np.ndarray, frame: str) -> np.ndarray:
        """World position of a URDF frame (or joint), m."""
        fid = self.model.getFrameId(frame)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[fid].translation.copy()
