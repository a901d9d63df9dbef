"""Inflatable arms with antagonistic pressure chambers (Eq 3.10-3.14).

The Grub and King Louie's arm. Per joint, two chambers push in opposite
directions with torque ``gamma * p`` (Eq 3.11); each chamber's pressure
follows a first-order response to its desired pressure (Eq 3.12); the joint
has a linear stiffness ``K_s`` and viscous damping ``K_d`` (Eq 3.10):

    M(q) qdd + C(q, qd) qd + G(q) = K_gamma+ p+ - K_gamma- p- - K_s q - K_d qd
    p+' = K_alpha+ p+ + K_beta+ p_des+,   p-' = K_alpha- p- + K_beta- p_des-

State ``x = [qd, q, p+, p-]`` (Eq 3.14), input ``u = [p_des+, p_des-]``
(Eq 3.15), pressures in kPa gauge. Eq 3.10 writes the stiffness term as
``+K_p q``; the matrix form (Eq 3.16, ``-M^-1 K_p``) makes clear it restores,
and so it is written here. The thesis's ``M^-1 G`` term of Eq 3.13 is the
gravity acceleration, which the articulated-body algorithm includes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from plant.interface import InputKind
from plant.model import ArmModel

__all__ = ["PneumaticParams", "PneumaticArm"]


@dataclass(frozen=True)
class PneumaticParams:
    """Actuation parameters of a pneumatic arm, one value per joint.

    Attributes:
        stiffness_nm_rad: K_s, joint stiffness (K_p of Eq 3.10).
        damping_nms_rad: K_d, viscous joint damping.
        gamma_plus_nm_kpa, gamma_minus_nm_kpa: K_gamma, torque per chamber
            pressure (Eq 3.11).
        alpha_plus_1_s, alpha_minus_1_s: K_alpha, pressure pole (Eq 3.12), < 0.
        beta_plus_1_s, beta_minus_1_s: K_beta, input gain of the pressure
            response (Eq 3.12); ``-beta/alpha`` is the steady-state gain.
        p_min_kpa, p_max_kpa: chamber pressure range (gauge), shared by the
            desired-pressure inputs.
        rest_pressure_kpa: the pressure both chambers hold at rest.
    """

    stiffness_nm_rad: np.ndarray
    damping_nms_rad: np.ndarray
    gamma_plus_nm_kpa: np.ndarray
    gamma_minus_nm_kpa: np.ndarray
    alpha_plus_1_s: np.ndarray
    alpha_minus_1_s: np.ndarray
    beta_plus_1_s: np.ndarray
    beta_minus_1_s: np.ndarray
    p_min_kpa: float
    p_max_kpa: float
    rest_pressure_kpa: float

    def __post_init__(self) -> None:
        n = np.asarray(self.stiffness_nm_rad).size
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type == "np.ndarray":
                arr = np.array(np.broadcast_to(np.asarray(value, dtype=float), (n,)))
                arr.setflags(write=False)
                object.__setattr__(self, f.name, arr)
                if not np.all(np.isfinite(arr)):
                    raise ValueError(f"{f.name} must be finite, got {arr}")
        if np.any(self.alpha_plus_1_s >= 0) or np.any(self.alpha_minus_1_s >= 0):
            raise ValueError("pressure poles alpha must be negative (Eq 3.12)")
        if np.any(self.stiffness_nm_rad < 0) or np.any(self.damping_nms_rad < 0):
            raise ValueError("stiffness and damping must be >= 0")
        if not 0.0 <= self.p_min_kpa < self.p_max_kpa:
            raise ValueError("need 0 <= p_min_kpa < p_max_kpa")

    def replace(self, **changes: Any) -> "PneumaticParams":
        return dataclasses.replace(self, **changes)

    def subset(self, joints: list[int]) -> "PneumaticParams":
        """The parameters of some joints only (0-based indices)."""
        return self.replace(**{
            f.name: getattr(self, f.name)[joints]
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
        })

    def scaled(self, **factors: float) -> "PneumaticParams":
        """Parameters with fields multiplied by factors, e.g. ``scaled(stiffness_nm_rad=1.2)``."""
        return self.replace(**{k: getattr(self, k) * v for k, v in factors.items()})


class _Coefficients(NamedTuple):
    """The parameters as flat arrays for the hot path of :meth:`PneumaticArm.xdot`."""

    n: int
    gamma_plus: np.ndarray
    gamma_minus: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    alpha: np.ndarray  # (2n,) [alpha+, alpha-]
    beta: np.ndarray  # (2n,) [beta+, beta-]


class PneumaticArm(ArmModel):
    """Antagonistic pneumatic arm, Eq 3.10-3.14 (see module docstring)."""

    input_kind = InputKind.PRESSURE

    @property
    def params(self) -> PneumaticParams:
        return self._params

    @params.setter
    def params(self, value: PneumaticParams) -> None:
        self._params = value
        self._c = _Coefficients(
            n=value.stiffness_nm_rad.size,
            gamma_plus=value.gamma_plus_nm_kpa,
            gamma_minus=value.gamma_minus_nm_kpa,
            stiffness=value.stiffness_nm_rad,
            damping=value.damping_nms_rad,
            alpha=np.concatenate([value.alpha_plus_1_s, value.alpha_minus_1_s]),
            beta=np.concatenate([value.beta_plus_1_s, value.beta_minus_1_s]),
        )

    @property
    def n_states(self) -> int:
        return 4 * self.n_joints

    @property
    def n_inputs(self) -> int:
        return 2 * self.n_joints

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(f"{j}/p_des_plus" for j in self.joint_names) + tuple(
            f"{j}/p_des_minus" for j in self.joint_names
        )

    @property
    def u_min(self) -> np.ndarray:
        return np.full(self.n_inputs, self.params.p_min_kpa)

    @property
    def u_max(self) -> np.ndarray:
        return np.full(self.n_inputs, self.params.p_max_kpa)

    def split_pressures(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p+, p-) views of a state vector, kPa."""
        n = self.n_joints
        return x[2 * n : 3 * n], x[3 * n :]

    def chamber_torque(self, p_plus_kpa: np.ndarray, p_minus_kpa: np.ndarray) -> np.ndarray:
        """tau+(p+) - tau-(p-) = K_gamma+ p+ - K_gamma- p- (Eq 3.11), N m."""
        return self.params.gamma_plus_nm_kpa * p_plus_kpa - self.params.gamma_minus_nm_kpa * p_minus_kpa

    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Eq 3.13 in its nonlinear form: x = [qd, q, p+, p-], u = [p_des+, p_des-]."""
        c = self._c
        n = c.n
        qd, q, p = x[:n], x[n : 2 * n], x[2 * n :]
        tau = c.gamma_plus * p[:n] - c.gamma_minus * p[n:] - c.stiffness * q - c.damping * qd
        out = np.empty(4 * n)
        out[:n] = self.body.forward_dynamics(q, qd, tau)
        out[n : 2 * n] = qd
        out[2 * n :] = c.alpha * p + c.beta * u
        return out

    def _linear_form(
        self, minv: np.ndarray, d_qdd_d_qd: np.ndarray, d_qdd_d_q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The (A, B) pair of Eq 3.16-3.17 around given acceleration blocks: the
        pressure columns (M^-1 K_gamma), the kinematics row and the pressure
        dynamics are the same in the Fixed-State form and the Jacobian."""
        c = self._c
        n = c.n
        a = np.zeros((4 * n, 4 * n))
        a[:n, :n] = d_qdd_d_qd
        a[:n, n : 2 * n] = d_qdd_d_q
        a[:n, 2 * n : 3 * n] = minv * c.gamma_plus
        a[:n, 3 * n :] = -minv * c.gamma_minus
        a[n : 2 * n, :n] = np.eye(n)
        a[2 * n :, 2 * n :] = np.diag(c.alpha)
        b = np.zeros((4 * n, 2 * n))
        b[2 * n :, :] = np.diag(c.beta)
        return a, b

    def state_matrices(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A(x) of Eq 3.16, B of Eq 3.17 and the gravity term -M^-1 G of Eq 3.13."""
        c = self._c
        n = c.n
        qd, q = x[:n], x[n : 2 * n]
        minv = self.body.mass_matrix_inverse(q)
        coriolis = self.body.coriolis_matrix(q, qd)
        a, b = self._linear_form(minv, -minv @ (coriolis + np.diag(c.damping)), -minv * c.stiffness)
        affine = np.zeros(4 * n)
        affine[:n] = -minv @ self.body.gravity(q)
        return a, b, affine

    def xdot_jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """df/dx and df/du of Eq 3.10-3.13 (tau depends on q, qd and p linearly)."""
        c = self._c
        n = c.n
        qd, q, p = x[:n], x[n : 2 * n], x[2 * n :]
        tau = c.gamma_plus * p[:n] - c.gamma_minus * p[n:] - c.stiffness * q - c.damping * qd
        ddq_dq, ddq_dqd, minv = self.body.forward_dynamics_derivatives(q, qd, tau)
        return self._linear_form(minv, ddq_dqd - minv * c.damping, ddq_dq - minv * c.stiffness)

    def steady_state_pressure(self, p_des_kpa: np.ndarray) -> np.ndarray:
        """The pressure a chamber settles at under a constant p_des: -beta/alpha p_des."""
        return -self._c.beta / self._c.alpha * p_des_kpa

    def rest_input(self) -> np.ndarray:
        """Both chambers of every joint at the rest pressure (zero net torque
        when gamma+ = gamma-, and q = 0 is then an equilibrium)."""
        return np.full(self.n_inputs, self.params.rest_pressure_kpa)

    def rest_state(self) -> np.ndarray:
        n = self.n_joints
        p_ss = self.steady_state_pressure(self.rest_input())
        return np.concatenate([np.zeros(2 * n), p_ss])

    def mechanical_energy(self, x: np.ndarray, u: np.ndarray) -> float:
        """Kinetic + gravitational + joint-spring energy, J. The chamber torques
        are the input; with them constant (pressures held) their potential
        ``-tau_p . q`` is added so that the total is conserved without damping."""
        qd, q = self.split_state(x)
        pp, pm = self.split_pressures(x)
        spring = 0.5 * float(np.sum(self.params.stiffness_nm_rad * q * q))
        pressure = -float(self.chamber_torque(pp, pm) @ q)
        return self.body.kinetic_energy(q, qd) + self.body.potential_energy(q) + spring + pressure
