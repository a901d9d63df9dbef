"""A rigid arm under a low-gain joint impedance loop: Baxter (Eq 3.2-3.9).

The low level compensates gravity and applies ``tau = K_p (q_des - q) -
K_d qd`` (Eq 3.3), so the arm obeys

    qdd = M(q)^-1 [K_p (q_des - q) - (C(q, qd) + K_d) qd]          (Eq 3.4)

with state ``x = [qd, q]`` (Eq 3.6) and input ``u = q_des`` (Eq 3.7).

The low level's gravity compensation uses the arm's own model without a
payload (what the robot's controller knows), so a payload or a deliberate
mass error in the true plant leaves a residual gravity torque
``G_true(q) - G_compensated(q)``; with neither, Eq 3.4 holds exactly.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.interface import InputKind
from plant.model import ArmModel
from plant.rigid_body import RigidBody

__all__ = ["ImpedanceParams", "ImpedanceArm"]


@dataclass(frozen=True)
class ImpedanceParams:
    """Gains of the low-level impedance loop (Eq 3.3), one per joint.

    Attributes:
        kp_nm_rad: K_p, stiffness of the virtual spring towards q_des.
        kd_nms_rad: K_d, virtual damping.
    """

    kp_nm_rad: np.ndarray
    kd_nms_rad: np.ndarray

    def __post_init__(self) -> None:
        n = np.asarray(self.kp_nm_rad).size
        for name in ("kp_nm_rad", "kd_nms_rad"):
            arr = np.array(np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (n,)))
            arr.setflags(write=False)
            if not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise ValueError(f"{name} must be finite and >= 0, got {arr}")
            object.__setattr__(self, name, arr)

    def replace(self, **changes: Any) -> "ImpedanceParams":
        return dataclasses.replace(self, **changes)

    def subset(self, joints: list[int]) -> "ImpedanceParams":
        """The parameters of some joints only (0-based indices)."""
        return self.replace(**{
            f.name: getattr(self, f.name)[joints]
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
        })

    def scaled(self, **factors: float) -> "ImpedanceParams":
        """Gains multiplied by factors, e.g. ``scaled(kd_nms_rad=3.0)`` (Fig 3.5)."""
        return self.replace(**{k: getattr(self, k) * v for k, v in factors.items()})


class ImpedanceArm(ArmModel):
    """Rigid arm with the impedance input q_des, Eq 3.4 (see module docstring)."""

    input_kind = InputKind.JOINT_ANGLE
    params: ImpedanceParams

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # What the robot's own gravity compensation knows: the arm as built.
        self.compensation_body: RigidBody = self.body.copy()

    def copy(self) -> "ImpedanceArm":
        new = super().copy()
        new.compensation_body = self.compensation_body.copy()
        return new

    def with_joints(self, joints: tuple[str, ...]) -> "ImpedanceArm":
        new = super().with_joints(joints)
        new.compensation_body = RigidBody(self.urdf_path, tuple(joints))
        return new

    def perturbed(
        self,
        mass_scale: np.ndarray | float = 1.0,
        inertia_scale: np.ndarray | float = 1.0,
        *,
        low_level_knows: bool = True,
    ) -> "ImpedanceArm":
        """A copy with link masses and inertias scaled per link (Fig 3.4).

        With ``low_level_knows`` (a controller's deliberately wrong model) the
        gravity compensation is scaled too, so the model still obeys Eq 3.4;
        without it (a true plant that differs from the manufacturer's data) the
        low level compensates the nominal gravity and the difference acts.
        """
        new = super().perturbed(mass_scale, inertia_scale)
        if low_level_knows:
            new.compensation_body.scale_links(
                np.asarray(mass_scale, float), np.asarray(inertia_scale, float)
            )
        return new

    @property
    def n_states(self) -> int:
        return 2 * self.n_joints

    @property
    def n_inputs(self) -> int:
        return self.n_joints

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(f"{j}/q_des" for j in self.joint_names)

    @property
    def u_min(self) -> np.ndarray:
        return self.q_min_rad

    @property
    def u_max(self) -> np.ndarray:
        return self.q_max_rad

    def residual_gravity(self, q: np.ndarray) -> np.ndarray:
        """G_true(q) - G_compensated(q), N m: what the low level fails to cancel."""
        return self.body.gravity(q) - self.compensation_body.gravity(q)

    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Eq 3.4: x = [qd, q], u = q_des (rad)."""
        n = self.n_joints
        qd, q = x[:n], x[n:]
        p = self.params
        tau = p.kp_nm_rad * (u - q) - p.kd_nms_rad * qd + self.compensation_body.gravity(q)
        qdd = self.body.forward_dynamics(q, qd, tau)
        return np.concatenate([qdd, qd])

    def state_matrices(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A(x) of Eq 3.8 and B(x) of Eq 3.9; the affine term is the residual
        gravity acceleration -M^-1 (G_true - G_compensated), zero without payload."""
        n = self.n_joints
        qd, q = x[:n], x[n:]
        p = self.params
        minv = self.body.mass_matrix_inverse(q)
        a = np.zeros((2 * n, 2 * n))
        a[:n, :n] = -minv @ (self.body.coriolis_matrix(q, qd) + np.diag(p.kd_nms_rad))
        a[:n, n:] = -minv * p.kp_nm_rad
        a[n:, :n] = np.eye(n)
        b = np.zeros((2 * n, n))
        b[:n, :] = minv * p.kp_nm_rad
        affine = np.zeros(2 * n)
        affine[:n] = -minv @ self.residual_gravity(q)
        return a, b, affine

    def xdot_jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """df/dx and df/du of Eq 3.4 with the low level's gravity compensation."""
        n = self.n_joints
        qd, q = x[:n], x[n:]
        p = self.params
        tau = p.kp_nm_rad * (u - q) - p.kd_nms_rad * qd + self.compensation_body.gravity(q)
        ddq_dq, ddq_dqd, minv = self.body.forward_dynamics_derivatives(q, qd, tau)
        dtau_dq = self.compensation_body.gravity_derivative(q) - np.diag(p.kp_nm_rad)
        a = np.zeros((2 * n, 2 * n))
        a[:n, :n] = ddq_dqd - minv * p.kd_nms_rad
        a[:n, n:] = ddq_dq + minv @ dtau_dq
        a[n:, :n] = np.eye(n)
        b = np.zeros((2 * n, n))
        b[:n, :] = minv * p.kp_nm_rad
        return a, b

    def rest_input(self) -> np.ndarray:
        return np.zeros(self.n_inputs)

    def rest_state(self) -> np.ndarray:
        return np.zeros(self.n_states)

    def mechanical_energy(self, x: np.ndarray, u: np.ndarray) -> float:
        """Kinetic + impedance-spring energy + uncompensated gravity potential, J."""
        qd, q = self.split_state(x)
        e = q - u
        spring = 0.5 * float(np.sum(self.params.kp_nm_rad * e * e))
        residual = self.body.potential_energy(q) - self.compensation_body.potential_energy(q)
        return self.body.kinetic_energy(q, qd) + spring + residual
