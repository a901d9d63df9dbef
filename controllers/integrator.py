"""The "integrator" baseline: CT-MPC with integral action on the joint angle.

The lab's best controller before MRAC (thesis Sec 4.2.3, [71]): the MPC is
asked for a goal shifted by the integral of the angle error,

    q_goal' = q_goal + k_i * integral(q_goal - q) dt,

which removes the steady-state offset that model error, payloads and the
stiffness term of Eq 3.40 leave. Anti-windup: the shift is clamped to
``max_shift_rad`` and the integral stops growing while the shift is clamped
or while the joint's inputs sit at their bounds pushing the same way
(conditional integration), so it does not wind up during saturation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.mpc import ControlOutput, LinearizedMPC

__all__ = ["IntegratorGains", "IntegratorMPC"]


@dataclass(frozen=True)
class IntegratorGains:
    """Integral gain k_i (1/s) and the largest goal shift (rad), per joint or scalar."""

    ki_1_s: float | tuple[float, ...] = 0.5  # assumed (a few seconds to remove an offset)
    max_shift_rad: float | tuple[float, ...] = np.deg2rad(30.0)  # assumed (a third of the joint range)

    def __post_init__(self) -> None:
        for name in ("ki_1_s", "max_shift_rad"):
            v = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"{name} must be finite and >= 0, got {getattr(self, name)}")


class IntegratorMPC:
    """Integral action around a :class:`LinearizedMPC` (CT by default)."""

    def __init__(self, mpc: LinearizedMPC, gains: IntegratorGains | None = None) -> None:
        self.mpc = mpc
        self.gains = gains or IntegratorGains()
        n = len(mpc.joints)
        self._ki = np.broadcast_to(np.asarray(self.gains.ki_1_s, float), (n,)).copy()
        self._max = np.broadcast_to(np.asarray(self.gains.max_shift_rad, float), (n,)).copy()
        self.integral_rad_s = np.zeros(n)

    @property
    def failures(self) -> int:
        return self.mpc.failures

    def set_weights(self, weights) -> None:
        self.mpc.set_weights(weights)

    def reset(self, u_applied: np.ndarray | None = None) -> None:
        self.mpc.reset(u_applied)
        self.integral_rad_s[:] = 0.0

    def step(self, x: np.ndarray, q_goal_rad: np.ndarray) -> ControlOutput:
        mpc = self.mpc
        model = mpc.model
        joints = list(mpc.joints)
        q_goal = np.asarray(q_goal_rad, dtype=float)
        if q_goal.size == model.n_joints and len(joints) != model.n_joints:
            q_goal = q_goal[joints]
        error = q_goal - x[model.n_joints : 2 * model.n_joints][joints]
        shift = self._ki * self.integral_rad_s
        clamped = np.abs(shift) >= self._max
        pushing_bound = self._saturated_towards(np.sign(error))
        grow = ~((clamped & (np.sign(shift) == np.sign(error))) | pushing_bound)
        self.integral_rad_s += np.where(grow, error * mpc.dt_s, 0.0)
        shift = np.clip(self._ki * self.integral_rad_s, -self._max, self._max)
        return mpc.step(x, q_goal + shift)

    def _saturated_towards(self, direction: np.ndarray) -> np.ndarray:
        """Per controlled joint: are its inputs at the bounds that move it in ``direction``?"""
        mpc = self.mpc
        model = mpc.model
        u = mpc.u_applied if mpc.u_applied is not None else model.rest_input()
        n = model.n_joints
        out = np.zeros(len(mpc.joints), bool)
        for k, j in enumerate(mpc.joints):
            if model.n_inputs == n:  # q_des: pushing up means q_des at its upper bound
                at = u[j] >= model.u_max[j] if direction[k] > 0 else u[j] <= model.u_min[j]
            else:  # pressures: up means p+ at max and p- at min
                up = (u[j] >= model.u_max[j]) and (u[n + j] <= model.u_min[n + j])
                down = (u[j] <= model.u_min[j]) and (u[n + j] >= model.u_max[n + j])
                at = up if direction[k] > 0 else down
            out[k] = bool(at) and direction[k] != 0
        return out
