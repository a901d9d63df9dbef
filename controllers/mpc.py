"""TS-, FS- and CT-MPC: linearize, discretize, condense, solve (Sec 3.4).

At every control tick :class:`LinearizedMPC` linearizes the nominal model at
the measured state with its method (:mod:`controllers.linearization`),
discretizes it at the control period, and plans the controlled joints'
inputs over the horizon with the thesis's cost (Eq 3.39 for Baxter, Eq
3.40-3.41 for the pneumatic arms, :mod:`controllers.condensed`):

- ``ct``: one small QP per joint, its coupling to the other joints held
  constant (Eq 3.21-3.38);
- ``fs`` and ``ts``: one coupled QP over all controlled joints.

Joints that are not controlled keep their input as it is; their effect on
the controlled ones is held constant over the horizon like CT's coupling.
The controller is a plain object with explicit state (the previous plan,
the input it applied, a failure count); it owns no clock and no thread.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from controllers import linearization as lin
from controllers.condensed import CondensedMPC, Plan, QuadraticCost
from controllers.discretization import AffineModel
from controllers.gains import MPCWeights, default_weights, weight_tables
from plant.model import ArmModel

__all__ = ["Method", "METHODS", "LinearizedMPC", "ControlOutput"]

Method = Literal["ts", "fs", "ct"]
METHODS: tuple[str, ...] = ("ts", "fs", "ct")


@dataclass
class ControlOutput:
    """What one tick decided: the full input ``u`` for the plant and the plan."""

    u: np.ndarray
    plan: Plan
    model: AffineModel  # the (stacked) discrete model the plan was made with


class LinearizedMPC:
    """MPC on a linearization of ``model`` (the controller's nominal model).

    Args:
        model: the nominal model; the controller keeps its own copy.
        method: "ts", "fs" or "ct".
        dt_s: control period, also the MPC step.
        horizon: T_c, steps planned.
        weights: per controlled joint; defaults to the thesis's.
        joints: controlled joints, 0-based (default all).
        backend: QP backend, "daqp" (default) or "osqp".
        shortcut: skip the solver where the unconstrained plan respects the
            bounds (exact; off only to benchmark the solvers).
    """

    def __init__(
        self,
        model: ArmModel,
        method: Method,
        dt_s: float,
        horizon: int,
        weights: MPCWeights | None = None,
        joints: Sequence[int] | None = None,
        backend: str = "daqp",
        shortcut: bool = True,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"unknown linearization {method!r}; choose one of {', '.join(METHODS)}")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        self.model = model.copy()
        self.method = method
        self.dt_s = float(dt_s)
        self.horizon = int(horizon)
        self.joints = tuple(range(model.n_joints)) if joints is None else tuple(sorted(joints))
        if not self.joints or not all(0 <= j < model.n_joints for j in self.joints):
            raise ValueError(f"joints must be indices in 0..{model.n_joints - 1}, got {joints}")
        states, inputs = lin.joint_indices(model)
        self._states_per_joint = states.shape[1]
        self._state_idx = self._arrange(states)
        self._input_idx = self._arrange(inputs)
        self._q_pos = 1  # q is the second state of each joint (Eq 3.24, 3.32)
        self._u_min = model.u_min[self._input_idx]  # per problem, fixed
        self._u_max = model.u_max[self._input_idx]
        batch, m = self._state_idx.shape
        self._mpc = CondensedMPC(self.horizon, m, self._input_idx.shape[1], batch, backend, shortcut)
        self.backend = backend
        self.set_weights(weights or default_weights(model, self.joints))
        self.u_applied: np.ndarray | None = None

    def _arrange(self, per_joint: np.ndarray) -> np.ndarray:
        """Per-joint (n, k) table -> per-problem rows: CT one row per joint,
        coupled one row ordered block by block (all qd, all q, ...)."""
        rows = per_joint[list(self.joints)]
        return rows if self.method == "ct" else rows.T.reshape(1, -1)

    # -- gains ---------------------------------------------------------------
    def set_weights(self, weights: MPCWeights) -> None:
        """Swap in new weights (takes effect at the next step)."""
        state_w, rate_w, target_w, u_target = weight_tables(self.model, weights, len(self.joints))
        arranged = self._scatter_rows
        self.weights = weights
        self._cost = QuadraticCost(arranged(state_w), arranged(rate_w), arranged(target_w), arranged(u_target))

    def _scatter_rows(self, table: np.ndarray) -> np.ndarray:
        """A (len(joints), k) table in the problem layout of :meth:`_arrange`."""
        padded = np.zeros((self.model.n_joints, table.shape[1]))
        padded[list(self.joints)] = table
        return self._arrange(padded)

    # -- control -------------------------------------------------------------
    @property
    def failures(self) -> int:
        """Solves that failed and fell back to the shifted previous plan."""
        return self._mpc.failures

    def reset(self, u_applied: np.ndarray | None = None) -> None:
        """Forget the plan; ``u_applied`` is the input the plant holds now."""
        self._mpc.reset()
        self.u_applied = None if u_applied is None else np.array(u_applied, dtype=float)

    def continuous_model(self, x: np.ndarray, u: np.ndarray) -> lin.LinearModel:
        """The continuous model this method linearizes to at (x, u): Eq 3.19
        for TS, the Fixed-State form of Eq 3.8-3.9 / 3.16-3.17 for FS and CT."""
        if self.method == "ts":
            return lin.taylor_series(self.model, x, u)
        return lin.fixed_state(self.model, x)  # CT is the Fixed-State model split per joint (Sec 3.2.3)

    def linearize(
        self,
        x: np.ndarray,
        u: np.ndarray,
        accel_offset: np.ndarray | None = None,
        linear: lin.LinearModel | None = None,
    ) -> AffineModel:
        """The stacked discrete model of the controlled joints at (x, u).

        ``accel_offset`` (n_joints,), rad/s^2, is added to the acceleration rows
        of the continuous model before it is discretized: an input-independent
        disturbance the model should expect, held over the horizon. It is how
        MRAC/MPC's Omega enters the model (Eq 4.8, with accel_offset = -Omega),
        discretized exactly with the rest. ``linear`` reuses a
        :meth:`continuous_model` the caller already has.
        """
        linear = linear or self.continuous_model(x, u)
        if accel_offset is not None:
            c = linear.c.copy()
            c[: self.model.n_joints] += accel_offset
            linear = lin.LinearModel(linear.A, linear.B, c)
        full = lin.discretize(linear, self.dt_s)
        return lin.decouple(full, x, u, self._state_idx, self._input_idx)

    def step(
        self,
        x: np.ndarray,
        q_goal_rad: np.ndarray,
        accel_offset: np.ndarray | None = None,
        linear: lin.LinearModel | None = None,
        u_target: np.ndarray | None = None,
    ) -> ControlOutput:
        """One tick: the input for the plant given the measured state x.

        Args:
            x: measured state, the thesis's order (n_states,).
            q_goal_rad: goal angles of the controlled joints (len(joints),) or
                of all joints (n_joints,).
            accel_offset, linear: see :meth:`linearize` (adaptive controllers).
            u_target: this tick's input target of the cost's target term (Eq
                3.40's p_target), per controlled joint and joint input
                (len(joints), inputs per joint); default the weights'.
        Returns the full input vector (uncontrolled joints keep theirs) and
        the plan. The input is always within the input limits.
        """
        m = self.model
        if self.u_applied is None:
            self.u_applied = m.rest_input()
        u = self.u_applied
        q_goal = np.asarray(q_goal_rad, dtype=float)
        if q_goal.size == m.n_joints and len(self.joints) != m.n_joints:
            q_goal = q_goal[list(self.joints)]
        model = self.linearize(x, u, accel_offset, linear)
        x0 = x[self._state_idx]
        x_ref = np.zeros_like(x0)
        if self.method == "ct":
            x_ref[:, self._q_pos] = q_goal
        else:
            x_ref[0, self._q_pos * len(self.joints) + np.arange(len(self.joints))] = q_goal
        u_prev = u[self._input_idx]
        cost = self._cost
        if u_target is not None:
            cost = dataclasses.replace(cost, u_target=self._scatter_rows(np.asarray(u_target, float)))
        plan = self._mpc.solve(model, x0, x_ref, u_prev, cost, self._u_min, self._u_max)
        u_new = u.copy()
        u_new[self._input_idx] = plan.u[:, 0]
        u_new = np.clip(u_new, m.u_min, m.u_max)
        self.u_applied = u_new
        return ControlOutput(u_new, plan, model)

