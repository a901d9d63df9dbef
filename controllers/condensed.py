"""Condensed linear MPC over a stack of affine models (Sec 3.4.1-3.4.2).

For each of ``b`` independent problems (one per joint for CT-MPC, a single
coupled one for TS/FS-MPC) with the model ``x+ = A x + B u + w`` held over
the horizon, the plan ``U = [u_0 .. u_{T-1}]`` minimizes

    sum_{k=1..T} ||x_k - x_ref||^2_Q + sum_{k=0..T-1} ||u_k - u_{k-1}||^2_R
                                     + sum_{k=0..T-1} ||u_k - u_target||^2_S
    subject to  u_min <= u_k <= u_max,   u_{-1} = the input applied now,

which is Eq 3.39 for Baxter (Q: alpha on q, beta on qd; R: gamma) and
Eq 3.40-3.41 for the pneumatic arms (Q: alpha on q; R: beta; S: gamma with
u_target = p_target). The states are eliminated (x_k = A^k x0 + ...), so
each problem is a dense box QP in T * nu variables (:mod:`controllers.qp`).

An exact shortcut keeps the hot path short: the unconstrained minimizer is
found first by a Riccati recursion (:func:`controllers.kernels.lq_unconstrained`,
O(T) in the horizon), and a problem whose minimizer already satisfies the
bounds takes it (for a convex QP that is the constrained optimum) without
building or solving a QP. Only the others are condensed (a compiled loop over
the impulse responses A^m B of the weighted states,
:func:`controllers.kernels.condense`) and sent to the QP solver. A problem the solver fails on falls back to the previous plan,
shifted by one step and clamped to the bounds, and is counted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from controllers.discretization import AffineModel
from controllers.kernels import condense, lq_unconstrained
from controllers.qp import BoxQPSolver, make_solver

__all__ = ["QuadraticCost", "Plan", "CondensedMPC"]




@dataclass(frozen=True)
class QuadraticCost:
    """Diagonal weights of the stage cost, per problem in the stack.

    Shapes: state_weight (b, nx), rate_weight (b, nu), target_weight (b, nu),
    u_target (b, nu).
    """

    state_weight: np.ndarray
    rate_weight: np.ndarray
    target_weight: np.ndarray
    u_target: np.ndarray


@dataclass
class Plan:
    """One MPC solve.

    Attributes:
        u: the planned inputs (b, T, nu); ``u[:, 0]`` is applied.
        ok: per problem, solved (by the shortcut or the solver).
        unconstrained: per problem, the bounds were inactive (no solver call).
        fallback: per problem, the previous plan was used instead.
        status: per problem, the solver's status (or "unconstrained").
        solver_time_s: the QP solver's own time, summed over the stack.
        total_time_s: wall time of the whole solve (building included).
    """

    u: np.ndarray
    ok: np.ndarray
    unconstrained: np.ndarray
    fallback: np.ndarray
    status: list[str]
    solver_time_s: float
    total_time_s: float
    iterations: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


class CondensedMPC:
    """Condensed MPC for a stack of ``batch`` problems of equal size.

    Args:
        horizon: T, the number of steps planned.
        n_states, n_inputs: size of each problem's state and input.
        batch: number of problems solved together (joints for CT).
        backend: "daqp" or "osqp".
        shortcut: take the unconstrained minimizer where it respects the bounds
            (exact); ``False`` sends every problem to the solver (for benchmarks).
    """

    def __init__(
        self, horizon: int, n_states: int, n_inputs: int, batch: int, backend: str = "daqp", shortcut: bool = True
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.horizon, self.nx, self.nu, self.batch = horizon, n_states, n_inputs, batch
        self.backend = backend
        self.shortcut = shortcut
        n_var = horizon * n_inputs
        self._solvers: list[BoxQPSolver] = [make_solver(backend, n_var) for _ in range(batch)]
        self._previous: np.ndarray | None = None  # (b, T, nu)
        self._bounds_cache: tuple | None = None
        self.failures = 0

    def reset(self) -> None:
        """Forget the previous plan (warm start and fallback)."""
        self._previous = None

    # -- building -----------------------------------------------------------
    def _bounds(self, u_min: np.ndarray, u_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds over the horizon, cached until they change."""
        key = (u_min.tobytes(), u_max.tobytes())
        if self._bounds_cache is None or self._bounds_cache[0] != key:
            self._bounds_cache = (key, (np.tile(u_min, (1, self.horizon)), np.tile(u_max, (1, self.horizon))))
        return self._bounds_cache[1]

    def solve(
        self,
        model: AffineModel,
        x0: np.ndarray,
        x_ref: np.ndarray,
        u_prev: np.ndarray,
        cost: QuadraticCost,
        u_min: np.ndarray,
        u_max: np.ndarray,
    ) -> Plan:
        """Plan for each problem. Shapes: model (b, ...), x0 and x_ref (b, nx),
        u_prev, u_min, u_max (b, nu). Never raises on a bad solve."""
        t0 = time.perf_counter()
        b, t, nu = self.batch, self.horizon, self.nu
        c = np.ascontiguousarray
        terms = (
            c(model.A), c(model.B), c(model.w), c(x0), c(x_ref), c(u_prev), c(cost.state_weight),
            c(cost.rate_weight), c(cost.target_weight), c(cost.u_target), t,
        )
        lb, ub = self._bounds(u_min, u_max)

        # The unconstrained optimum by a Riccati recursion; where it respects the
        # bounds it is the constrained optimum too, and no QP is built or solved.
        if self.shortcut:
            plans, unconstrained = lq_unconstrained(*terms, lb, ub)
        else:
            plans, unconstrained = np.zeros((b, t * nu)), np.zeros(b, bool)
        ok = unconstrained.copy()
        fallback = np.zeros(b, bool)
        status = ["unconstrained"] * b
        iterations = np.zeros(b, int)
        solver_time = 0.0
        if not unconstrained.all():
            h, f = condense(*terms)
            previous = self._shifted_previous(u_prev, u_min, u_max).reshape(b, t * nu)
            for i in np.flatnonzero(~unconstrained):
                solution = self._solvers[i].solve(h[i], f[i], lb[i], ub[i], previous[i])
                solver_time += solution.solve_time_s
                status[i], iterations[i] = solution.status, solution.iterations
                if solution.ok:
                    plans[i], ok[i] = solution.x, True
                else:
                    plans[i], fallback[i] = previous[i], True
                    self.failures += 1
        u = np.clip(plans, lb, ub).reshape(b, t, nu)
        self._previous = u
        return Plan(u, ok, unconstrained, fallback, status, solver_time, time.perf_counter() - t0, iterations)

    def _shifted_previous(self, u_prev: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> np.ndarray:
        """The previous plan advanced one step (last input repeated), clamped;
        without one, the input applied now held over the horizon."""
        if self._previous is None:
            held = np.repeat(u_prev[:, None, :], self.horizon, axis=1)
        else:
            held = np.concatenate([self._previous[:, 1:], self._previous[:, -1:]], axis=1)
        return np.clip(held, u_min[:, None, :], u_max[:, None, :])

