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

A tick is four stages, each one compiled call or a few Pinocchio calls, with
no numpy glue between them worth the name (``softarm bench`` times them):
the continuous model (:class:`~controllers.linearization.FixedStateModel`
for FS and CT; the ABA derivatives for TS), its exact discretization split
into the problems (:func:`controllers.kernels.discretize_groups`, one
exponential that exploits the augmented matrix's structure), the Riccati
recursion for every problem, and for the problems whose bounds bind only,
condensing and DAQP (:class:`~controllers.condensed.CondensedMPC`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from controllers import linearization as lin
from controllers.condensed import CondensedMPC, Plan, QuadraticCost
from controllers.discretization import AffineModel
from controllers.gains import MPCWeights, default_weights, weight_tables
from controllers.kernels import discretize_groups
from plant.model import ArmModel

__all__ = ["Method", "METHODS", "LinearizedMPC", "ControlOutput"]

Method = Literal["ts", "fs", "ct"]
METHODS: tuple[str, ...] = ("ts", "fs", "ct")


@dataclass
class ControlOutput:
    """What one tick decided: the full input ``u`` for the plant and the plan.

    ``model`` is the (stacked) discrete model the plan was made with;
    ``nominal`` the full discrete model of the whole arm at this state without
    the acceleration offset (``linearize``'s ``accel_offset``), what an
    adaptive law predicts the next state with.
    """

    u: np.ndarray
    plan: Plan
    model: AffineModel
    nominal: AffineModel | None = None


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
        self._state_idx = np.ascontiguousarray(self._arrange(states), dtype=np.int64)
        self._input_idx = np.ascontiguousarray(self._arrange(inputs), dtype=np.int64)
        self._q_pos = 1  # q is the second state of each joint (Eq 3.24, 3.32)
        self._u_lo, self._u_hi = model.u_min, model.u_max  # the whole input, fixed
        self._u_min = self._u_lo[self._input_idx]  # per problem, fixed
        self._u_max = self._u_hi[self._input_idx]
        self._fixed_state = lin.FixedStateModel(self.model)
        self._no_offset = np.zeros(model.n_joints)
        self._sizes = (model.n_states, model.n_inputs)
        self._group_shape = self._state_idx.shape + (self._input_idx.shape[1],)
        k = len(self.joints)  # where each controlled joint's q goal sits in the problems' x_ref
        self._goal_at = (np.arange(k), np.full(k, self._q_pos)) if method == "ct" else \
            (np.zeros(k, int), self._q_pos * k + np.arange(k))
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
        c = np.ascontiguousarray
        self._cost = QuadraticCost(c(arranged(state_w)), c(arranged(rate_w)), c(arranged(target_w)),
                                   c(arranged(u_target)))

    def _scatter_rows(self, table: np.ndarray) -> np.ndarray:
        """A (len(joints), k) table in the problem layout of :meth:`_arrange`
        (CT's layout is the table itself: one problem per controlled joint)."""
        if self.method == "ct":
            return np.ascontiguousarray(table, dtype=float)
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
        return self._fixed_state(x)  # CT is the Fixed-State model split per joint (Sec 3.2.3)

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
        return self._discretize(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float),
                                accel_offset, linear)[0]

    def _discretize(
        self, x: np.ndarray, u: np.ndarray, accel_offset: np.ndarray | None, linear: lin.LinearModel | None
    ) -> tuple[AffineModel, AffineModel]:
        """:meth:`linearize`'s stacked model, and the nominal full discrete model
        (without the offset) of the same exponential."""
        linear = linear or self.continuous_model(x, u)
        nx, nu = self._sizes
        batch, ms, mu = self._group_shape
        a_g, b_g, d_g = np.empty((batch, ms, ms)), np.empty((batch, ms, mu)), np.empty((batch, ms))
        nominal = np.empty((nx, nx + nu + 1))
        offset = self._no_offset if accel_offset is None else np.ascontiguousarray(accel_offset, dtype=float)
        c = np.ascontiguousarray
        discretize_groups(c(linear.A), c(linear.B), c(linear.c), offset, self.dt_s, x, c(u), self._state_idx,
                          self._input_idx, a_g, b_g, d_g, nominal)
        full = AffineModel(nominal[:, :nx], nominal[:, nx : nx + nu], nominal[:, nx + nu])
        return AffineModel(a_g, b_g, d_g), full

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
        x, u, q_goal = self.tick_inputs(x, q_goal_rad)
        linear = linear or self.continuous_model(x, u)
        model, nominal = self.discretize(x, u, linear, accel_offset)
        problem = self.problem(model, x, u, q_goal, u_target)
        self.plan(problem)
        return self.finish(problem, model, nominal)

    def plan(self, problem) -> None:
        """Every problem's plan: the unconstrained optimum (the Riccati recursion) where the
        bounds do not bind, the QP solver where they do."""
        binding = self._mpc.shortcut(problem)
        if binding.size:
            self._mpc.condense(problem, binding)
            self._mpc.solve_binding(problem, binding)

    # -- the stages of a step (softarm bench times them one by one) --------------
    @property
    def solver(self) -> CondensedMPC:
        """The condensed MPC of the problems (its stages: shortcut, condense, solve_binding)."""
        return self._mpc

    def tick_inputs(self, x: np.ndarray, q_goal_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, the input held now, the controlled joints' goals), as the stages take them."""
        if self.u_applied is None:
            self.u_applied = self.model.rest_input()
        q_goal = np.asarray(q_goal_rad, dtype=float)
        if q_goal.size == self._no_offset.size and len(self.joints) != self._no_offset.size:
            q_goal = q_goal[list(self.joints)]
        return np.ascontiguousarray(x, dtype=float), self.u_applied, q_goal

    def discretize(
        self, x: np.ndarray, u: np.ndarray, linear: lin.LinearModel, accel_offset: np.ndarray | None = None
    ) -> tuple[AffineModel, AffineModel]:
        """The problems' discrete models (:meth:`linearize`) and the arm's whole
        discrete model without the offset, from one exponential."""
        return self._discretize(x, u, accel_offset, linear)

    def problem(self, model: AffineModel, x: np.ndarray, u: np.ndarray, q_goal: np.ndarray,
                u_target: np.ndarray | None = None):
        """The stack of problems of this tick for :attr:`solver` (states, goals,
        previous inputs, cost and bounds laid out per problem)."""
        x_ref = np.zeros(self._state_idx.shape)
        x_ref[self._goal_at] = q_goal
        cost = self._cost
        if u_target is not None:
            cost = QuadraticCost(cost.state_weight, cost.rate_weight, cost.target_weight,
                                 self._scatter_rows(np.asarray(u_target, float)))
        return self._mpc.problem(model, x[self._state_idx], x_ref, u[self._input_idx], cost, self._u_min,
                                 self._u_max)

    def finish(self, problem, model: AffineModel, nominal: AffineModel | None) -> ControlOutput:
        """The plan, and the full input it starts with (clipped to the input limits), now held."""
        plan = self._mpc.finish(problem)
        u_new = self.u_applied.copy()
        u_new[self._input_idx] = plan.u[:, 0]
        np.clip(u_new, self._u_lo, self._u_hi, out=u_new)
        self.u_applied = u_new
        return ControlOutput(u_new, plan, model, nominal)
