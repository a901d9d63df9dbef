"""Each arm's actuation as constant linear maps around its rigid body (Eq 3.4, 3.10-3.13).

Both arm kinds obey one form:

    qdd = M(q)^-1 (T_x x + T_u u - C(q, qd) qd - g(q))
    the other states' rates = L_x x + L_u u

with constant matrices: the joint torque of the actuation is linear in the
state and the input, and the remaining states (the joint angles' kinematics,
the chamber pressures) follow constant linear dynamics.

- Baxter under its impedance loop (Eq 3.3-3.4): ``tau = K_p (q_des - q) -
  K_d qd`` so T_x = [-K_d, -K_p], T_u = K_p; the rows of q are ``q' = qd``;
  g = G_true - G_compensated, the gravity the low level does not cancel.
- The inflatable arms (Eq 3.10-3.12): ``tau = K_gamma+ p+ - K_gamma- p- -
  K_s q - K_d qd`` so T_x = [-K_d, -K_s, K_gamma+, -K_gamma-], T_u = 0; the
  pressures follow ``p' = K_alpha p + K_beta p_des``; g = G.

Evaluated at the current state, the same maps give the Fixed-State model of
Eq 3.8-3.9 / 3.16-3.17: ``A = [[M^-1 (T_x - [C, 0]) ], [L_x]]``, ``B = [[M^-1
T_u], [L_u]]``, ``c = [-M^-1 g, 0]``. :class:`ActuationForm` is what the
compiled simulator (:mod:`plant.compiled_simulator`) and the controllers' lean
linearization read instead of calling :meth:`ArmModel.xdot` /
:meth:`ArmModel.state_matrices` term by term; tests hold the three equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.impedance import ImpedanceArm
from plant.model import ArmModel
from plant.pneumatic import PneumaticArm

__all__ = ["ActuationForm", "actuation_form"]


@dataclass(frozen=True)
class ActuationForm:
    """The constant maps of the module docstring for one arm.

    Attributes:
        torque_x: T_x (n, nx), the actuation torque per state.
        torque_u: T_u (n, nu), the actuation torque per input.
        rates_x: L_x (nx - n, nx), the rates of states n.. (q, then the pressures) per state.
        rates_u: L_u (nx - n, nu), the same per input.
        compensated: the low level cancels the gravity of the arm as built
            (Baxter: g = G_true - G_compensated); otherwise g = G.
    """

    torque_x: np.ndarray
    torque_u: np.ndarray
    rates_x: np.ndarray
    rates_u: np.ndarray
    compensated: bool

    @property
    def n_joints(self) -> int:
        return self.torque_x.shape[0]


def actuation_form(model: ArmModel) -> ActuationForm:
    """The :class:`ActuationForm` of ``model``'s parameters as they are now."""
    n = model.n_joints
    nx, nu = model.n_states, model.n_inputs
    torque_x = np.zeros((n, nx))
    torque_u = np.zeros((n, nu))
    rates_x = np.zeros((nx - n, nx))
    rates_u = np.zeros((nx - n, nu))
    rates_x[:n, :n] = np.eye(n)  # q' = qd (Eq 3.6 / 3.14)
    joints = np.arange(n)
    if isinstance(model, ImpedanceArm):
        p = model.params
        torque_x[joints, joints] = -p.kd_nms_rad
        torque_x[joints, n + joints] = -p.kp_nm_rad
        torque_u[joints, joints] = p.kp_nm_rad
        return ActuationForm(torque_x, torque_u, rates_x, rates_u, compensated=True)
    if isinstance(model, PneumaticArm):
        p = model.params
        torque_x[joints, joints] = -p.damping_nms_rad
        torque_x[joints, n + joints] = -p.stiffness_nm_rad
        torque_x[joints, 2 * n + joints] = p.gamma_plus_nm_kpa
        torque_x[joints, 3 * n + joints] = -p.gamma_minus_nm_kpa
        chambers = np.arange(2 * n)
        rates_x[n + chambers, 2 * n + chambers] = np.concatenate([p.alpha_plus_1_s, p.alpha_minus_1_s])
        rates_u[n + chambers, chambers] = np.concatenate([p.beta_plus_1_s, p.beta_minus_1_s])
        return ActuationForm(torque_x, torque_u, rates_x, rates_u, compensated=False)
    raise TypeError(f"no actuation form for {type(model).__name__}")
