"""NL-CTL: nonlinear MPC over the true model by Gauss-Newton SQP (Sec 3.4.3).

The thesis's non-linear controller (Fig 3.3, Table 3.2, "NL-CTL") optimizes
the inputs over the horizon with the simulation's own nonlinear model, as a
best-case reference for the linearized MPCs. Here it minimizes the same cost
as :class:`~controllers.mpc.LinearizedMPC` (Eq 3.39 for Baxter, Eq 3.40-3.41
for the pneumatic arms, same weights and per-joint weight mapping),

    J(U) = sum_{k=1..T} ||x_k - x_ref||^2_Q + sum_{k=0..T-1} ||u_k - u_{k-1}||^2_R
                                           + sum_{k=0..T-1} ||u_k - u_target||^2_S,
    u_min <= u_k <= u_max,   u_{-1} = the input applied now,

but with ``x_k`` the nonlinear model's own trajectory (``xdot = f(x, u)``,
Eq 3.4 or Eq 3.10-3.13, integrated by RK4 at the control step with the input
held, the zero-order hold of the plant). It is solved by sequential
quadratic programming (Gauss-Newton SQP, i.e. iterative LTV-MPC); at each
control tick, from the previous plan shifted by one step:

1. roll the nonlinear model out over the horizon under the current plan Ū;
2. linearize along that trajectory: ``A_k, B_k`` from the analytic Jacobians
   (Eq 3.19) at ``(x̄_k, ū_k)``, discretized exactly per stage (Eq 3.18,
   :func:`~controllers.discretization.c2d`, one batched call), with
   ``w_k = x̄_{k+1} - A_k x̄_k - B_k ū_k`` so that the affine time-varying
   model passes exactly through the rollout;
3. condense that time-varying model (:func:`ltv_prediction_matrix`) and solve
   the box QP of the same cost for a new plan (:mod:`controllers.qp`);
4. line-search on the true nonlinear cost J between Ū and the QP's plan
   (backtracking with an Armijo test on the QP's predicted decrease), so
   every accepted iterate lowers J;

until the predicted or achieved decrease is small or ``max_iterations``
QPs. The QP's Hessian is the Gauss-Newton one (the state residuals'
second derivatives are dropped), positive definite with any rate weight.

Safety: every plan is clamped to ``u_min .. u_max``. If the measured state,
the goal or the rollout of the starting plan is not finite, or the first QP
fails, the controller sends the shifted previous plan and counts a failure;
a QP that fails in a later iteration keeps the last accepted iterate (it
already improves on the shifted previous plan) and is counted too.

It is an offline reference: with T = 30 on three Baxter joints a tick costs
tens of milliseconds of Python-driven model evaluations, slower than real
time at 300 Hz.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from controllers import linearization as lin
from controllers.condensed import Plan
from controllers.discretization import AffineModel, c2d
from controllers.gains import ImpedanceMPCWeights, MPCWeights, PressureMPCWeights, default_weights
from controllers.mpc import ControlOutput
from controllers.qp import BoxQPSolver, make_solver
from plant.impedance import ImpedanceArm
from plant.integrators import rk4_step
from plant.model import ArmModel

__all__ = ["NonlinearMPC", "SQPTrace", "ltv_prediction_matrix"]

_ARMIJO = 1e-4  # sufficient-decrease fraction of the QP's predicted decrease
_BACKTRACKS = 6  # step lengths 1, 1/2, ..., 1/32


@dataclass(frozen=True)
class SQPTrace:
    """The SQP iterates of one tick.

    Attributes:
        costs: the nonlinear cost J of the starting plan and of every accepted
            iterate, in order (non-increasing), shape (accepted + 1,).
        predicted: the QP's predicted decrease of J at each QP, shape (qps,).
        steps: the accepted line-search step length of each accepted iterate.
        qp_status: the QP solver's status per QP ("unconstrained" when the
            bounds were inactive).
        converged: the last QP predicted (or the last step achieved) a
            decrease below the tolerance.
    """

    costs: np.ndarray
    predicted: np.ndarray
    steps: np.ndarray
    qp_status: tuple[str, ...]
    converged: bool


def ltv_prediction_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Condensed input-to-state map of a time-varying model ``x_{k+1} = A_k x_k + B_k u_k + w_k``.

    Block ``(k, j)`` is ``A_k A_{k-1} ... A_{j+1} B_j`` for ``j <= k`` and 0
    above the diagonal: ``x_{k+1} = (free response) + sum_j G[k, :, j, :] u_j``.

    Args:
        a: A_0 .. A_{T-1}, shape (T, nx, nx).
        b: B_0 .. B_{T-1}, shape (T, nx, nu).
    Returns:
        G, shape (T, nx, T, nu).
    """
    t, nx, nu = b.shape
    g = np.zeros((t, nx, t, nu))
    for k in range(t):
        if k:
            g[k, :, :k] = (a[k] @ g[k - 1, :, :k].reshape(nx, k * nu)).reshape(nx, k, nu)
        g[k, :, k] = b[k]
    return g


class NonlinearMPC:
    """NL-CTL: MPC over the nonlinear ``model`` by Gauss-Newton SQP (module docstring).

    Args:
        model: the nominal model; the controller keeps its own copy. The
            thesis's NL-CTL used the simulation's model itself.
        dt_s: control period, also the MPC step.
        horizon: T_c, steps planned.
        weights: per controlled joint, the classes of :mod:`controllers.gains`;
            default the thesis's (Table 3.1 / Sec 3.4.2).
        joints: controlled joints, 0-based (default all); the others' inputs
            are held where they are, their motion is part of the rollout.
        backend: QP backend, "daqp" (default) or "osqp".
        max_iterations: the most QPs per tick.
        substeps: RK4 steps per control step in the rollout.
        tolerance: relative decrease of J below which the SQP stops.
    """

    def __init__(
        self,
        model: ArmModel,
        dt_s: float,
        horizon: int,
        weights: MPCWeights | None = None,
        joints: Sequence[int] | None = None,
        backend: str = "daqp",
        max_iterations: int = 5,
        substeps: int = 1,
        tolerance: float = 1e-6,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if int(max_iterations) < 1 or int(substeps) < 1:
            raise ValueError(f"max_iterations and substeps must be >= 1, got {max_iterations}, {substeps}")
        if not (math.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"tolerance must be finite and >= 0, got {tolerance}")
        self.model = model.copy()
        self.dt_s = float(dt_s)
        self.horizon = int(horizon)
        self.max_iterations = int(max_iterations)
        self.substeps = int(substeps)
        self.tolerance = float(tolerance)
        self.backend = backend
        self.joints = tuple(range(model.n_joints)) if joints is None else tuple(sorted(joints))
        if not self.joints or not all(0 <= j < model.n_joints for j in self.joints):
            raise ValueError(f"joints must be indices in 0..{model.n_joints - 1}, got {joints}")
        states, inputs = lin.joint_indices(model)
        rows = list(self.joints)
        # Coupled layout of LinearizedMPC: block by block (all qd, all q, ...).
        self._state_idx = states[rows].T.reshape(-1)
        self._input_idx = inputs[rows].T.reshape(-1)
        self._q_idx = states[rows, 1]  # q is the second state of each joint (Eq 3.6, 3.14)
        self._nu = self._input_idx.size
        n_var = self.horizon * self._nu
        self._solver: BoxQPSolver = make_solver(backend, n_var)
        self._lb = np.tile(self.model.u_min[self._input_idx], self.horizon)
        self._ub = np.tile(self.model.u_max[self._input_idx], self.horizon)
        self.set_weights(weights or default_weights(model, self.joints))
        self.u_applied: np.ndarray | None = None
        self._previous: np.ndarray | None = None  # (T, nu) plan of the controlled inputs
        self.failures = 0
        self.last_trace: SQPTrace | None = None

    # -- gains ---------------------------------------------------------------
    def set_weights(self, weights: MPCWeights) -> None:
        """Swap in new weights (takes effect at the next step).

        The mapping is :meth:`LinearizedMPC.set_weights`'s: Baxter (Eq 3.39)
        beta on qd, alpha on q, gamma on the rate of q_des; pneumatic arms
        (Eq 3.40) alpha on q, beta on the rate of both desired pressures,
        gamma pulling both towards p_target.
        """
        expected = ImpedanceMPCWeights if isinstance(self.model, ImpedanceArm) else PressureMPCWeights
        if not isinstance(weights, expected):
            raise TypeError(f"{self.model.name} takes {expected.__name__}, got {type(weights).__name__}")
        n = len(self.joints)
        if weights.n_joints != n:
            raise ValueError(f"weights for {weights.n_joints} joints; this controller has {n}")
        zeros = np.zeros(n)
        if isinstance(weights, ImpedanceMPCWeights):  # x_i = [qd, q], u_i = q_des (Eq 3.39)
            state_w = np.column_stack([weights.array("beta"), weights.array("alpha")])
            rate_w = weights.array("gamma")[:, None]
            target_w, u_target = zeros[:, None], zeros[:, None]
        else:  # x_i = [qd, q, p+, p-], u_i = [p_des+, p_des-] (Eq 3.40)
            state_w = np.column_stack([zeros, weights.array("alpha"), zeros, zeros])
            rate_w = np.column_stack([weights.array("beta")] * 2)
            target_w = np.column_stack([weights.array("gamma")] * 2)
            u_target = np.column_stack([weights.array("p_target_kpa")] * 2)
        q_full = np.zeros(self.model.n_states)
        q_full[self._state_idx] = state_w.T.reshape(-1)
        t, nu = self.horizon, self._nu
        rate, target, u_t = rate_w.T.reshape(-1), target_w.T.reshape(-1), u_target.T.reshape(-1)
        sel = np.flatnonzero(q_full > 0)
        # D' R D for the input differences u_k - u_{k-1} (u_{-1} enters f), plus S.
        d = np.eye(t) - np.eye(t, k=-1)
        h_const = np.einsum("kl,i,ij->kilj", d.T @ d, rate, np.eye(nu)).reshape(t * nu, t * nu)
        h_const[np.arange(t * nu), np.arange(t * nu)] += np.tile(target, t)
        self.weights = weights
        self._state_w = q_full
        self._sel = sel
        self._q_w = np.tile(q_full[sel], t)
        self._rate_w, self._target_w, self._u_target = rate, target, u_t
        self._h_const = h_const
        self._f_const = -np.tile(target * u_t, t)

    # -- state ---------------------------------------------------------------
    def reset(self, u_applied: np.ndarray | None = None) -> None:
        """Forget the plan; ``u_applied`` is the input the plant holds now."""
        self._previous = None
        self.last_trace = None
        self.u_applied = None if u_applied is None else np.array(u_applied, dtype=float)

    def _held_input(self) -> np.ndarray:
        if self.u_applied is None:
            self.u_applied = self.model.rest_input()
        return self.u_applied

    def shifted_previous(self) -> np.ndarray:
        """The previous plan advanced one step (last input repeated), clamped;
        without one, the input applied now held. Shape (T, nu)."""
        u = self._held_input()
        if self._previous is None:
            held = np.repeat(u[self._input_idx][None], self.horizon, axis=0)
        else:
            held = np.concatenate([self._previous[1:], self._previous[-1:]], axis=0)
        return np.clip(held, self.model.u_min[self._input_idx], self.model.u_max[self._input_idx])

    def goal_state(self, q_goal_rad: np.ndarray) -> np.ndarray:
        """x_ref: the goal angles of the controlled joints, zero elsewhere (n_states,)."""
        q_goal = np.asarray(q_goal_rad, dtype=float).reshape(-1)
        m = self.model
        if q_goal.size == m.n_joints and len(self.joints) != m.n_joints:
            q_goal = q_goal[list(self.joints)]
        if q_goal.size != len(self.joints):
            raise ValueError(f"q_goal_rad needs {len(self.joints)} or {m.n_joints} values, got {q_goal.size}")
        x_ref = np.zeros(m.n_states)
        x_ref[self._q_idx] = q_goal
        return x_ref

    # -- the nonlinear problem -----------------------------------------------
    def full_inputs(self, u_plan: np.ndarray, u_held: np.ndarray | None = None) -> np.ndarray:
        """Full input vectors over the horizon (T, n_inputs): the plan for the
        controlled inputs, ``u_held`` (default the input applied now) elsewhere."""
        base = self._held_input() if u_held is None else np.asarray(u_held, dtype=float)
        u_full = np.repeat(base[None], self.horizon, axis=0)
        u_full[:, self._input_idx] = u_plan
        return u_full

    def rollout(self, x0: np.ndarray, u_full: np.ndarray) -> np.ndarray:
        """x_0 .. x_T (T+1, n_states) of the nonlinear model under ``u_full``
        (T, n_inputs), each held over its step (RK4, ``substeps`` per step).
        Stops early, leaving NaN, once the state is no longer finite."""
        f = self.model.xdot
        h = self.dt_s / self.substeps
        xs = np.full((self.horizon + 1, x0.size), np.nan)
        x = np.asarray(x0, dtype=float)
        xs[0] = x
        for k in range(self.horizon):
            for _ in range(self.substeps):
                x = rk4_step(f, x, u_full[k], h)
            if not np.all(np.isfinite(x)):
                break
            xs[k + 1] = x
        return xs

    def _cost_of(self, xs: np.ndarray, x_ref: np.ndarray, u_plan: np.ndarray, u_prev: np.ndarray) -> float:
        if not np.all(np.isfinite(xs)):
            return math.inf
        e = xs[1:] - x_ref
        du = np.diff(np.vstack([u_prev[None], u_plan]), axis=0)
        return float(
            np.sum(self._state_w * e * e)
            + np.sum(self._rate_w * du * du)
            + np.sum(self._target_w * (u_plan - self._u_target) ** 2)
        )

    def cost(
        self, x0: np.ndarray, q_goal_rad: np.ndarray, u_plan: np.ndarray, u_applied: np.ndarray | None = None
    ) -> float:
        """The nonlinear cost J (module docstring) of a plan.

        Args:
            x0: the state now (n_states,).
            q_goal_rad: goal angles, controlled joints or all joints.
            u_plan: the controlled inputs over the horizon, (T, nu) or flat,
                in the order of ``Plan.u[0]``.
            u_applied: the full input held now (u_{-1}, and the value of the
                inputs not controlled); default the controller's.
        Returns J, inf where the rollout is not finite.
        """
        u_plan = np.asarray(u_plan, dtype=float).reshape(self.horizon, self._nu)
        u_held = self._held_input() if u_applied is None else np.asarray(u_applied, dtype=float)
        xs = self.rollout(np.asarray(x0, dtype=float), self.full_inputs(u_plan, u_held))
        return self._cost_of(xs, self.goal_state(q_goal_rad), u_plan, u_held[self._input_idx])

    def linearize(self, xs: np.ndarray, u_full: np.ndarray) -> AffineModel:
        """The time-varying discrete model along a rollout (Eq 3.18-3.19 per stage).

        ``A_k, B_k`` (controlled inputs only) from the analytic Jacobians at
        ``(x_k, u_k)``, discretized exactly for the zero-order hold in one
        batched exponential; ``w_k`` makes the model pass through the
        rollout. Shapes: A (T, nx, nx), B (T, nx, nu), w (T, nx).
        """
        t, nx = self.horizon, xs.shape[1]
        a = np.empty((t, nx, nx))
        b = np.empty((t, nx, self.model.n_inputs))
        for k in range(t):
            a[k], b[k] = self.model.xdot_jacobians(xs[k], u_full[k])
        b = b[:, :, self._input_idx]
        d = c2d(a, b, np.zeros((t, nx)), self.dt_s)
        u_c = u_full[:, self._input_idx]
        w = xs[1:] - (d.A @ xs[:-1, :, None])[..., 0] - (d.B @ u_c[:, :, None])[..., 0]
        return AffineModel(d.A, d.B, w)

    def _qp(
        self, ltv: AffineModel, xs: np.ndarray, x_ref: np.ndarray, u_bar: np.ndarray, u_prev: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """H, f of ``min 0.5 U'HU + f'U`` (half the linearized J) about (xs, Ū)."""
        t, nu, sel = self.horizon, self._nu, self._sel
        g = ltv_prediction_matrix(ltv.A, ltv.B)[:, sel].reshape(t * sel.size, t * nu)
        u_flat = u_bar.reshape(-1)
        resid = (xs[1:, sel] - x_ref[sel]).reshape(-1) - g @ u_flat  # free response - x_ref
        gq = np.ascontiguousarray(g.T) * self._q_w  # contiguous: a transposed view is slow in matmul
        h = gq @ g + self._h_const
        f = gq @ resid + self._f_const
        f[:nu] -= self._rate_w * u_prev
        return h, f

    def solve(
        self, x0: np.ndarray, x_ref: np.ndarray, u_start: np.ndarray, u_held: np.ndarray
    ) -> tuple[np.ndarray, SQPTrace, AffineModel | None, dict]:
        """Run the SQP from the plan ``u_start`` (T, nu), feasible.

        Args:
            x0: the state now; x_ref: from :meth:`goal_state`;
            u_held: the full input held now (u_{-1} and the inputs not controlled).
        Returns the best plan (T, nu), its trace, the last QP's LTV model
        (None if none was built) and solver facts: "qp_failed", "start_finite",
        "solver_time_s", "unconstrained" (the last QP's bounds were inactive).
        """
        u_prev = u_held[self._input_idx]
        u_bar = np.clip(u_start, self._lb[: self._nu], self._ub[: self._nu])
        xs = self.rollout(x0, self.full_inputs(u_bar, u_held))
        j = self._cost_of(xs, x_ref, u_bar, u_prev)
        facts = {"qp_failed": False, "start_finite": math.isfinite(j), "solver_time_s": 0.0, "unconstrained": False}
        costs, predicted, steps, status = [j], [], [], []
        ltv = None
        converged = False
        if not math.isfinite(j):
            return u_bar, SQPTrace(np.array(costs), np.zeros(0), np.zeros(0), (), False), None, facts
        t, nu = self.horizon, self._nu
        for _ in range(self.max_iterations):
            u_full = self.full_inputs(u_bar, u_held)
            ltv = self.linearize(xs, u_full)
            h, f = self._qp(ltv, xs, x_ref, u_bar, u_prev)
            u_qp, ok, st, qp_time = self._solve_qp(h, f, u_bar.reshape(-1))
            facts["solver_time_s"] += qp_time
            facts["unconstrained"] = st == "unconstrained"
            status.append(st)
            if not ok:
                facts["qp_failed"] = True
                break
            delta = u_qp - u_bar.reshape(-1)
            # J_lin(Ū) - J_lin(U_qp) = -(2 f + H (Ū + U_qp))' delta; J_lin(Ū) = J(Ū).
            pred = float(-(2.0 * f + h @ (u_bar.reshape(-1) + u_qp)) @ delta)
            predicted.append(pred)
            if pred <= self.tolerance * j + 1e-14:
                converged = True
                break
            accepted = False
            s = 1.0
            for _ in range(_BACKTRACKS):
                u_try = np.clip((u_bar.reshape(-1) + s * delta).reshape(t, nu), self._lb[:nu], self._ub[:nu])
                xs_try = self.rollout(x0, self.full_inputs(u_try, u_held))
                j_try = self._cost_of(xs_try, x_ref, u_try, u_prev)
                if j_try <= j - _ARMIJO * s * pred:
                    accepted = True
                    break
                s *= 0.5
            if not accepted:
                break  # no descent along the Gauss-Newton step: the best iterate stands
            decrease = j - j_try
            u_bar, xs, j = u_try, xs_try, j_try
            costs.append(j)
            steps.append(s)
            if decrease <= self.tolerance * costs[-2] + 1e-14:
                converged = True
                break
        trace = SQPTrace(np.array(costs), np.array(predicted), np.array(steps), tuple(status), converged)
        return u_bar, trace, ltv, facts

    def _solve_qp(self, h: np.ndarray, f: np.ndarray, u_warm: np.ndarray) -> tuple[np.ndarray, bool, str, float]:
        """The box QP: the unconstrained minimizer where it respects the bounds
        (exact for a convex QP), else the solver warm-started at ``u_warm``."""
        try:
            u = np.linalg.solve(h, -f)
            if np.all(np.isfinite(u)) and np.all(u >= self._lb - 1e-9) and np.all(u <= self._ub + 1e-9):
                return np.clip(u, self._lb, self._ub), True, "unconstrained", 0.0
        except np.linalg.LinAlgError:
            pass
        if not (np.all(np.isfinite(h)) and np.all(np.isfinite(f))):
            return u_warm, False, "non-finite QP", 0.0
        sol = self._solver.solve(h, f, self._lb, self._ub, u_warm)
        return (np.clip(sol.x, self._lb, self._ub) if sol.ok else u_warm), sol.ok, sol.status, sol.solve_time_s

    # -- control -------------------------------------------------------------
    def step(self, x: np.ndarray, q_goal_rad: np.ndarray) -> ControlOutput:
        """One tick: the input for the plant given the measured state x.

        Args:
            x: measured state, the thesis's order (n_states,).
            q_goal_rad: goal angles of the controlled joints (len(joints),) or
                of all joints (n_joints,).
        Returns the full input vector (uncontrolled joints keep theirs), always
        within the input limits, and the plan: ``Plan.u`` (1, T, nu) in the
        coupled layout of TS/FS-MPC, ``Plan.iterations`` the QPs solved,
        ``Plan.fallback`` a failure this tick (module docstring). ``model`` is
        the last QP's time-varying model with a leading problem axis: A (1, T,
        nx, nx), B (1, T, nx, nu), w (1, T, nx). The iterates are in
        :attr:`last_trace`.
        """
        t0 = time.perf_counter()
        m = self.model
        u_held = self._held_input().copy()
        start = self.shifted_previous()
        x = np.asarray(x, dtype=float).reshape(-1)
        q_goal = np.asarray(q_goal_rad, dtype=float)
        ltv: AffineModel | None = None
        facts = {"qp_failed": False, "start_finite": False, "solver_time_s": 0.0, "unconstrained": False}
        if x.shape == (m.n_states,) and np.all(np.isfinite(x)) and np.all(np.isfinite(q_goal)):
            u_plan, trace, ltv, facts = self.solve(x, self.goal_state(q_goal), start, u_held)
        else:
            u_plan, trace = start, SQPTrace(np.array([math.inf]), np.zeros(0), np.zeros(0), (), False)
        failed = facts["qp_failed"] or not facts["start_finite"]
        if failed:
            self.failures += 1
        u_plan = np.clip(u_plan, m.u_min[self._input_idx], m.u_max[self._input_idx])
        self._previous = u_plan
        self.last_trace = trace
        u_new = u_held.copy()
        u_new[self._input_idx] = u_plan[0]
        u_new = np.clip(u_new, m.u_min, m.u_max)
        self.u_applied = u_new
        if ltv is None:
            nx = m.n_states
            ltv = AffineModel(np.zeros((self.horizon, nx, nx)), np.zeros((self.horizon, nx, self._nu)),
                              np.zeros((self.horizon, nx)))
        plan = Plan(
            u=u_plan[None].copy(),
            ok=np.array([not failed]),
            unconstrained=np.array([bool(facts["unconstrained"])]),
            fallback=np.array([failed]),
            status=[trace.qp_status[-1] if trace.qp_status else ("non-finite" if failed else "none")],
            solver_time_s=float(facts["solver_time_s"]),
            total_time_s=time.perf_counter() - t0,
            iterations=np.array([len(trace.qp_status)]),
        )
        return ControlOutput(u_new, plan, AffineModel(ltv.A[None], ltv.B[None], ltv.w[None]))
