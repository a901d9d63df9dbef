"""NL-CTL: nonlinear MPC over the true model by Gauss-Newton SQP (Sec 3.4.3).

The thesis's non-linear controller ("NL-CTL" in Fig 3.3 and Table 3.2)
optimizes the inputs over the horizon with the simulation's own nonlinear
model, as a best-case reference for the linearized MPCs. Here it minimizes
the cost of :class:`~controllers.mpc.LinearizedMPC` (Eq 3.39 for Baxter, Eq
3.40-3.41 for the pneumatic arms; the same weights and per-joint mapping),

    J(U) = sum_{k=1..T} ||x_k - x_ref||^2_Q + sum_{k=0..T-1} ||u_k - u_{k-1}||^2_R
                                           + sum_{k=0..T-1} ||u_k - u_target||^2_S,
    u_min <= u_k <= u_max,   u_{-1} = the input applied now,

with ``x_k`` the nonlinear model's own trajectory (``xdot = f(x, u)``, Eq 3.4
or Eq 3.10-3.13, integrated by RK4 at the control step with the input held,
the plant's zero-order hold). It is solved by sequential quadratic
programming (Gauss-Newton SQP, i.e. iterative LTV-MPC). At each control
tick, from the previous plan shifted by one step:

1. roll the nonlinear model out over the horizon under the current plan Ū;
2. linearize along that rollout: ``A_k, B_k`` from the analytic Jacobians
   (Eq 3.19) at ``(x̄_k, ū_k)``, discretized exactly per stage for the
   zero-order hold (Eq 3.18, :func:`~controllers.discretization.c2d`, one
   batched call), and ``w_k = x̄_{k+1} - A_k x̄_k - B_k ū_k``, so that the
   affine time-varying model passes exactly through the rollout;
3. condense that time-varying model (:func:`ltv_prediction_matrix`) and solve
   the box QP of the same cost for a new plan (:mod:`controllers.qp`);
4. line-search on the true nonlinear cost J between Ū and the QP's plan
   (backtracking, Armijo test on the QP's predicted decrease), so every
   accepted iterate lowers J;

until the predicted or achieved decrease of J falls below ``tolerance``
(relative) or after ``max_iterations`` QPs. The QP's Hessian is the
Gauss-Newton one (the rollout's second derivatives are dropped), positive
definite whenever the rate weights are.

Safety: every plan is clamped to ``u_min .. u_max``. If the measured state,
the goal or the rollout of the starting plan is not finite, or the first QP
fails, the controller sends the shifted previous plan and counts a failure;
a QP that fails in a later iteration keeps the last accepted iterate (an
improvement on the shifted previous plan, within the bounds) and is counted
too. A line-search trial whose rollout diverges is simply rejected.

It is an offline reference: every iteration costs ``T (4 substeps + 1)``
model evaluations driven from Python, slower than real time at 300 Hz with
T = 30.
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
from controllers.gains import MPCWeights, default_weights, weight_tables
from controllers.mpc import ControlOutput
from controllers.qp import BoxQPSolver, make_solver
from plant.integrators import rk4_step
from plant.model import ArmModel

__all__ = ["NonlinearMPC", "SQPResult", "ltv_prediction_matrix"]

_ARMIJO = 1e-4  # sufficient-decrease fraction of the QP's predicted decrease
_BACKTRACKS = 6  # step lengths 1, 1/2, ..., 1/32
_ABS_TOL = 1e-14  # decreases of J below this count as none


@dataclass(frozen=True)
class SQPResult:
    """The SQP of one tick (:meth:`NonlinearMPC.solve`).

    Attributes
    ----------
    u : np.ndarray, shape (T, nu)
        The best plan found (the last accepted iterate), within the bounds.
    costs : np.ndarray, shape (accepted + 1,)
        The nonlinear cost J of the starting plan and of every accepted
        iterate, in order (non-increasing); inf for a starting plan whose
        rollout is not finite.
    predicted : np.ndarray, shape (qps,)
        The QP's predicted decrease of J at each successful QP.
    steps : np.ndarray, shape (accepted,)
        The line-search step length of each accepted iterate.
    qp_status : tuple of str
        The solver's status per QP ("unconstrained" where the bounds were
        inactive and the solver was not called).
    converged : bool
        The last QP predicted, or the last step achieved, a relative decrease
        below the tolerance.
    qp_failed : bool
        A QP failed (the plan is then the last accepted iterate).
    solver_time_s : float
        The QP solver's own time, summed over the QPs.
    model : AffineModel or None
        The last QP's time-varying model, A (T, nx, nx), B (T, nx, nu),
        w (T, nx); None where no QP was set up.
    """

    u: np.ndarray
    costs: np.ndarray
    predicted: np.ndarray
    steps: np.ndarray
    qp_status: tuple[str, ...]
    converged: bool
    qp_failed: bool
    solver_time_s: float
    model: AffineModel | None

    @property
    def start_finite(self) -> bool:
        """Whether the starting plan's rollout (and so its cost) was finite."""
        return bool(math.isfinite(self.costs[0]))


def ltv_prediction_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Condensed input-to-state map of ``x_{k+1} = A_k x_k + B_k u_k + w_k``.

    Block ``(k, j)`` is ``A_k A_{k-1} ... A_{j+1} B_j`` for ``j <= k`` and zero
    above the diagonal, so that ``x_{k+1} = (free response) + sum_j G[k, :, j]
    u_j``: the time-varying form of the condensing of Sec 3.4 (CondensedMPC's
    ``A^(k-j) B`` for a model held over the horizon).

    Parameters
    ----------
    a : np.ndarray, shape (T, nx, nx)
        A_0 .. A_{T-1}.
    b : np.ndarray, shape (T, nx, nu)
        B_0 .. B_{T-1}.

    Returns
    -------
    np.ndarray, shape (T, nx, T, nu)
        G, with ``G[k, :, j]`` the response of x_{k+1} to u_j.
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

    The interface is :class:`~controllers.mpc.LinearizedMPC`'s: ``reset``,
    ``step -> ControlOutput``, ``set_weights``, ``failures``, ``joints``.

    Parameters
    ----------
    model : ArmModel
        The nominal model; the controller keeps its own copy. The thesis's
        NL-CTL used the simulation's model itself.
    dt_s : float
        Control period, also the MPC step, s.
    horizon : int
        T_c, the steps planned.
    weights : ImpedanceMPCWeights or PressureMPCWeights, optional
        Per controlled joint (:mod:`controllers.gains`); default the thesis's
        (Table 3.1, Sec 3.4.2).
    joints : sequence of int, optional
        Controlled joints, 0-based (default all). The others' inputs are held
        where they are; their motion is part of the rollout, unweighted.
    backend : str
        QP backend, "daqp" (default) or "osqp".
    max_iterations : int
        The most QPs per tick.
    substeps : int
        RK4 steps per control step in the rollout.
    tolerance : float
        Relative decrease of J (predicted by a QP, or achieved by a step)
        below which the SQP stops.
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
        # The coupled layout of TS/FS-MPC: block by block (all qd, all q, ...).
        self._state_idx = states[rows].T.reshape(-1)
        self._input_idx = inputs[rows].T.reshape(-1)
        self._q_idx = states[rows, 1]  # q is the second state of each joint (Eq 3.6, 3.14)
        self._nu = self._input_idx.size
        self._solver: BoxQPSolver = make_solver(backend, self.horizon * self._nu)
        self._u_lo = self.model.u_min[self._input_idx]
        self._u_hi = self.model.u_max[self._input_idx]
        self._lb = np.tile(self._u_lo, self.horizon)
        self._ub = np.tile(self._u_hi, self.horizon)
        self.set_weights(weights or default_weights(model, self.joints))
        self.u_applied: np.ndarray | None = None
        self._previous: np.ndarray | None = None  # (T, nu), the last plan
        self.failures = 0
        self.last_result: SQPResult | None = None

    # -- gains ---------------------------------------------------------------
    def set_weights(self, weights: MPCWeights) -> None:
        """Swap in new weights (they take effect at the next step).

        The mapping is :func:`controllers.gains.weight_tables` (Eq 3.39, 3.40),
        as for :class:`~controllers.mpc.LinearizedMPC`.

        Parameters
        ----------
        weights : ImpedanceMPCWeights or PressureMPCWeights
            One value per controlled joint.

        Raises
        ------
        TypeError
            For the other plant kind's weights.
        ValueError
            For weights of another number of joints.
        """
        state_w, rate_w, target_w, u_target = weight_tables(self.model, weights, len(self.joints))
        q_full = np.zeros(self.model.n_states)
        q_full[self._state_idx] = state_w.T.reshape(-1)
        t, nu = self.horizon, self._nu
        rate, target, u_t = rate_w.T.reshape(-1), target_w.T.reshape(-1), u_target.T.reshape(-1)
        # D' R D for the input differences u_k - u_{k-1} (u_{-1} enters f), plus S.
        d = np.eye(t) - np.eye(t, k=-1)
        h_const = np.einsum("kl,i,ij->kilj", d.T @ d, rate, np.eye(nu)).reshape(t * nu, t * nu)
        h_const[np.arange(t * nu), np.arange(t * nu)] += np.tile(target, t)
        self.weights = weights
        self._state_w = q_full
        self._sel = np.flatnonzero(q_full > 0)
        self._q_w = np.tile(q_full[self._sel], t)
        self._rate_w, self._target_w, self._u_target = rate, target, u_t
        self._h_const = h_const
        self._f_const = -np.tile(target * u_t, t)

    # -- state ---------------------------------------------------------------
    def reset(self, u_applied: np.ndarray | None = None) -> None:
        """Forget the plan; ``u_applied`` (n_inputs,) is the input the plant holds now."""
        self._previous = None
        self.last_result = None
        self.u_applied = None if u_applied is None else np.array(u_applied, dtype=float)

    def _held_input(self) -> np.ndarray:
        if self.u_applied is None:
            self.u_applied = self.model.rest_input()
        return self.u_applied

    def shifted_previous(self) -> np.ndarray:
        """The previous plan advanced one step (its last input repeated), clamped.

        Returns
        -------
        np.ndarray, shape (T, nu)
            Without a previous plan, the input applied now held over the horizon.
        """
        if self._previous is None:
            held = np.repeat(self._held_input()[self._input_idx][None], self.horizon, axis=0)
        else:
            held = np.concatenate([self._previous[1:], self._previous[-1:]], axis=0)
        return np.clip(held, self._u_lo, self._u_hi)

    def goal_state(self, q_goal_rad: np.ndarray) -> np.ndarray:
        """x_ref of the cost: the goal angles of the controlled joints, zero elsewhere.

        Parameters
        ----------
        q_goal_rad : np.ndarray, shape (len(joints),) or (n_joints,)
            Goal angles, rad.

        Returns
        -------
        np.ndarray, shape (n_states,)
        """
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
        """Full input vectors over the horizon.

        Parameters
        ----------
        u_plan : np.ndarray, shape (T, nu)
            The controlled inputs.
        u_held : np.ndarray, shape (n_inputs,), optional
            The value of the other inputs (default the input applied now).

        Returns
        -------
        np.ndarray, shape (T, n_inputs)
        """
        base = self._held_input() if u_held is None else np.asarray(u_held, dtype=float)
        u_full = np.repeat(base[None], self.horizon, axis=0)
        u_full[:, self._input_idx] = u_plan
        return u_full

    def rollout(self, x0: np.ndarray, u_full: np.ndarray) -> np.ndarray:
        """The nonlinear model's trajectory (Eq 3.4 / 3.13) under a held input.

        Parameters
        ----------
        x0 : np.ndarray, shape (n_states,)
            The state now.
        u_full : np.ndarray, shape (T, n_inputs)
            Input k held over step k (RK4, ``substeps`` per step).

        Returns
        -------
        np.ndarray, shape (T + 1, n_states)
            x_0 .. x_T; from the first state that is not finite on, NaN.
        """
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
        """J of the module docstring from a rollout; inf where it is not finite."""
        if not np.all(np.isfinite(xs)):
            return math.inf
        e = xs[1:] - x_ref
        du = np.diff(np.vstack([u_prev[None], u_plan]), axis=0)
        j = float(
            np.sum(self._state_w * e * e)
            + np.sum(self._rate_w * du * du)
            + np.sum(self._target_w * (u_plan - self._u_target) ** 2)
        )
        return j if math.isfinite(j) else math.inf

    def cost(
        self, x0: np.ndarray, q_goal_rad: np.ndarray, u_plan: np.ndarray, u_applied: np.ndarray | None = None
    ) -> float:
        """The nonlinear cost J (Eq 3.39 / 3.40 over the nonlinear rollout) of a plan.

        Parameters
        ----------
        x0 : np.ndarray, shape (n_states,)
            The state now.
        q_goal_rad : np.ndarray
            Goal angles of the controlled joints or of all joints, rad.
        u_plan : np.ndarray, shape (T, nu) or (T * nu,)
            The controlled inputs over the horizon, in the order of ``Plan.u[0]``.
        u_applied : np.ndarray, shape (n_inputs,), optional
            The input held now: u_{-1} of the rate term and the value of the
            inputs not controlled (default the controller's).

        Returns
        -------
        float
            J; inf where the rollout is not finite.
        """
        u_plan = np.asarray(u_plan, dtype=float).reshape(self.horizon, self._nu)
        u_held = self._held_input() if u_applied is None else np.asarray(u_applied, dtype=float)
        xs = self.rollout(np.asarray(x0, dtype=float), self.full_inputs(u_plan, u_held))
        return self._cost_of(xs, self.goal_state(q_goal_rad), u_plan, u_held[self._input_idx])

    def linearize(self, xs: np.ndarray, u_full: np.ndarray) -> AffineModel:
        """The time-varying discrete model along a rollout (Eq 3.18-3.19 per stage).

        ``A_k, B_k`` (controlled inputs only) come from the analytic Jacobians
        at ``(x_k, u_k)``, discretized exactly for the zero-order hold in one
        batched exponential; ``w_k`` makes the model pass through the rollout.

        Parameters
        ----------
        xs : np.ndarray, shape (T + 1, n_states)
            A rollout (:meth:`rollout`).
        u_full : np.ndarray, shape (T, n_inputs)
            The inputs it was made with.

        Returns
        -------
        AffineModel
            A (T, nx, nx), B (T, nx, nu), w (T, nx).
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
        """H, f of ``min 0.5 U'HU + f'U``, half of J on the LTV model about (xs, Ū)."""
        t, nu, sel = self.horizon, self._nu, self._sel
        g = ltv_prediction_matrix(ltv.A, ltv.B)[:, sel].reshape(t * sel.size, t * nu)
        resid = (xs[1:, sel] - x_ref[sel]).reshape(-1) - g @ u_bar.reshape(-1)  # free response - x_ref
        gq = np.ascontiguousarray(g.T) * self._q_w  # contiguous: matmul on a transposed view is slow
        h = gq @ g + self._h_const
        f = gq @ resid + self._f_const
        f[:nu] -= self._rate_w * u_prev
        return h, f

    def _solve_qp(self, h: np.ndarray, f: np.ndarray, u_warm: np.ndarray) -> tuple[np.ndarray, bool, str, float]:
        """The box QP: the unconstrained minimizer where it respects the bounds
        (exact for a convex QP), else the solver, warm-started at ``u_warm``."""
        if not (np.all(np.isfinite(h)) and np.all(np.isfinite(f))):
            return u_warm, False, "non-finite QP", 0.0
        try:
            u = np.linalg.solve(h, -f)
            if np.all(np.isfinite(u)) and np.all(u >= self._lb - 1e-9) and np.all(u <= self._ub + 1e-9):
                return np.clip(u, self._lb, self._ub), True, "unconstrained", 0.0
        except np.linalg.LinAlgError:
            pass
        sol = self._solver.solve(h, f, self._lb, self._ub, u_warm)
        if not sol.ok:
            return u_warm, False, sol.status, sol.solve_time_s
        return np.clip(sol.x, self._lb, self._ub), True, sol.status, sol.solve_time_s

    def solve(self, x0: np.ndarray, x_ref: np.ndarray, u_start: np.ndarray, u_held: np.ndarray) -> SQPResult:
        """The Gauss-Newton SQP of one tick (module docstring, steps 1-4).

        Parameters
        ----------
        x0 : np.ndarray, shape (n_states,)
            The state now, finite.
        x_ref : np.ndarray, shape (n_states,)
            From :meth:`goal_state`.
        u_start : np.ndarray, shape (T, nu)
            The starting plan (clamped to the bounds here).
        u_held : np.ndarray, shape (n_inputs,)
            The input held now: u_{-1} and the inputs not controlled.

        Returns
        -------
        SQPResult
        """
        u_prev = u_held[self._input_idx]
        t, nu = self.horizon, self._nu
        u_bar = np.clip(np.asarray(u_start, dtype=float).reshape(t, nu), self._u_lo, self._u_hi)
        xs = self.rollout(x0, self.full_inputs(u_bar, u_held))
        j = self._cost_of(xs, x_ref, u_bar, u_prev)
        costs, predicted, steps, status = [j], [], [], []
        ltv: AffineModel | None = None
        converged = qp_failed = False
        solver_time = 0.0
        for _ in range(self.max_iterations if math.isfinite(j) else 0):
            ltv = self.linearize(xs, self.full_inputs(u_bar, u_held))
            h, f = self._qp(ltv, xs, x_ref, u_bar, u_prev)
            u_flat = u_bar.reshape(-1)
            u_qp, ok, st, qp_time = self._solve_qp(h, f, u_flat)
            solver_time += qp_time
            status.append(st)
            if not ok:
                qp_failed = True
                break
            delta = u_qp - u_flat
            # J_lin(Ū) - J_lin(U_qp) = -(2 f + H (Ū + U_qp))' delta, and J_lin(Ū) = J(Ū).
            pred = float(-(2.0 * f + h @ (u_flat + u_qp)) @ delta)
            predicted.append(pred)
            if pred <= self.tolerance * j + _ABS_TOL:
                converged = True
                break
            s, accepted = 1.0, False
            for _ in range(_BACKTRACKS):
                u_try = np.clip((u_flat + s * delta).reshape(t, nu), self._u_lo, self._u_hi)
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
            if decrease <= self.tolerance * costs[-2] + _ABS_TOL:
                converged = True
                break
        return SQPResult(
            u=u_bar, costs=np.array(costs), predicted=np.array(predicted), steps=np.array(steps),
            qp_status=tuple(status), converged=converged, qp_failed=qp_failed, solver_time_s=solver_time, model=ltv,
        )

    # -- control -------------------------------------------------------------
    def step(self, x: np.ndarray, q_goal_rad: np.ndarray) -> ControlOutput:
        """One tick: the input for the plant given the measured state.

        Parameters
        ----------
        x : np.ndarray, shape (n_states,)
            Measured state, the thesis's order (Eq 3.6 / 3.14).
        q_goal_rad : np.ndarray, shape (len(joints),) or (n_joints,)
            Goal angles, rad.

        Returns
        -------
        ControlOutput
            ``u`` (n_inputs,): the full input, the uncontrolled joints' kept,
            always within ``u_min .. u_max``. ``plan``: ``u`` (1, T, nu) in the
            coupled layout of TS/FS-MPC, ``iterations`` the QPs solved this
            tick, ``fallback`` a failure this tick (module docstring),
            ``status`` the last QP's. ``model``: the last QP's time-varying
            model with a leading problem axis, A (1, T, nx, nx), B (1, T, nx,
            nu), w (1, T, nx) (zeros where none was built). The SQP's
            iterates are in :attr:`last_result`.
        """
        t0 = time.perf_counter()
        m = self.model
        u_held = self._held_input().copy()
        start = self.shifted_previous()
        x = np.asarray(x, dtype=float).reshape(-1)
        q_goal = np.asarray(q_goal_rad, dtype=float)
        if x.shape == (m.n_states,) and np.all(np.isfinite(x)) and np.all(np.isfinite(q_goal)):
            result = self.solve(x, self.goal_state(q_goal), start, u_held)
        else:
            result = SQPResult(start, np.array([math.inf]), np.zeros(0), np.zeros(0), (), False, False, 0.0, None)
        failed = result.qp_failed or not result.start_finite
        if failed:
            self.failures += 1
        u_plan = np.clip(result.u, self._u_lo, self._u_hi)
        self._previous = u_plan
        self.last_result = result
        u_new = u_held.copy()
        u_new[self._input_idx] = u_plan[0]
        u_new = np.clip(u_new, m.u_min, m.u_max)
        self.u_applied = u_new
        ltv = result.model
        if ltv is None:
            t, nx = self.horizon, m.n_states
            ltv = AffineModel(np.zeros((t, nx, nx)), np.zeros((t, nx, self._nu)), np.zeros((t, nx)))
        if result.qp_status:
            status = result.qp_status[-1]
        else:
            status = "non-finite state, goal or rollout" if failed else "none"
        plan = Plan(
            u=u_plan[None].copy(),
            ok=np.array([not failed]),
            unconstrained=np.array([bool(result.qp_status) and result.qp_status[-1] == "unconstrained"]),
            fallback=np.array([failed]),
            status=[status],
            solver_time_s=result.solver_time_s,
            total_time_s=time.perf_counter() - t0,
            iterations=np.array([len(result.qp_status)]),
        )
        return ControlOutput(u_new, plan, AffineModel(ltv.A[None], ltv.B[None], ltv.w[None]))
