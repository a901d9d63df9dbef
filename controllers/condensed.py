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
found first by a Riccati recursion (:func:`controllers.kernels.riccati_kernel`,
O(T) in the horizon, compiled for the problem's size), and a problem whose
minimizer already satisfies the bounds takes it (for a convex QP that is the
constrained optimum) without building or solving a QP. Only the others, the
problems whose bounds bind, are condensed (a compiled loop over the impulse
responses A^m B of the weighted states, :func:`controllers.kernels.condense_into`)
and sent to the QP solver. A problem the solver fails on falls back to the
previous plan, shifted by one step and clamped to the bounds, and is counted.
The buffers of all of it are allocated once, with the solver.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from controllers.discretization import AffineModel
from controllers.kernels import condense_into, riccati_kernel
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
            Kept as :attr:`shortcut_enabled`.
    """

    def __init__(
        self, horizon: int, n_states: int, n_inputs: int, batch: int, backend: str = "daqp", shortcut: bool = True
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.horizon, self.nx, self.nu, self.batch = horizon, n_states, n_inputs, batch
        self.backend = backend
        self.shortcut_enabled = shortcut
        n_var = horizon * n_inputs
        self._solvers: list[BoxQPSolver] = [make_solver(backend, n_var) for _ in range(batch)]
        self._riccati = riccati_kernel(n_states, n_inputs)
        self._plans = np.zeros((batch, n_var))
        self._inside = np.zeros(batch, bool)
        self._h = np.zeros((batch, n_var, n_var))  # condensed Hessians of the problems that bind
        self._f = np.zeros((batch, n_var))
        self._held = np.zeros((batch, horizon, n_inputs))  # the shifted previous plan: warm start and fallback
        self._previous: np.ndarray | None = None  # (b, T, nu)
        self._bounds_cache: tuple | None = None
        self._last_qps: tuple = ()
        self.failures = 0

    def reset(self) -> None:
        """Forget the previous plan (warm start and fallback)."""
        self._previous = None

    # -- building -----------------------------------------------------------
    def _bounds(self, u_min: np.ndarray, u_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds over the horizon, cached until they change."""
        key = (u_min.tobytes(), u_max.tobytes())
        if self._bounds_cache is None or self._bounds_cache[0] != key:
            lb = np.ascontiguousarray(np.tile(u_min, (1, self.horizon)), dtype=float)
            ub = np.ascontiguousarray(np.tile(u_max, (1, self.horizon)), dtype=float)
            self._bounds_cache = (key, (lb, ub))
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
        u_prev, u_min, u_max (b, nu). Never raises on a bad solve.

        The stages, also callable one by one (``softarm bench`` times them):
        :meth:`problem`, :meth:`shortcut`, :meth:`condense`, :meth:`solve_binding`,
        :meth:`finish`."""
        problem = self.problem(model, x0, x_ref, u_prev, cost, u_min, u_max)
        binding = self.shortcut(problem)
        if binding.size:
            self.condense(problem, binding)
            self.solve_binding(problem, binding)
        return self.finish(problem)

    def problem(
        self, model: AffineModel, x0: np.ndarray, x_ref: np.ndarray, u_prev: np.ndarray, cost: QuadraticCost,
        u_min: np.ndarray, u_max: np.ndarray,
    ) -> "_Problem":
        """The stack's data as the kernels take them (contiguous), with the bounds over the horizon."""
        c = np.ascontiguousarray
        terms = (
            c(model.A), c(model.B), c(model.w), c(x0), c(x_ref), c(u_prev), c(cost.state_weight), c(cost.rate_weight),
            c(cost.target_weight), c(cost.u_target), self.horizon,
        )
        lb, ub = self._bounds(u_min, u_max)
        b = self.batch
        return _Problem(terms, lb, ub, u_min, u_max, np.zeros(b, bool), np.zeros(b, bool), ["unconstrained"] * b,
                        np.zeros(b, int), time.perf_counter())

    def shortcut(self, problem: "_Problem") -> np.ndarray:
        """The unconstrained optimum of every problem by the Riccati recursion; where
        it respects the bounds it is the constrained optimum too, and no QP is built
        or solved. Returns the problems whose bounds bind (all of them without the
        shortcut)."""
        if self.shortcut_enabled:
            self._riccati(*problem.terms, problem.lb, problem.ub, self._plans, self._inside)
        else:
            self._plans[:] = 0.0
            self._inside[:] = False
        problem.ok[:] = self._inside
        return np.flatnonzero(~self._inside)

    def condense(self, problem: "_Problem", binding: np.ndarray) -> None:
        """H and f of the condensed QPs of the ``binding`` problems (into this solver's buffers)."""
        condense_into(*problem.terms, binding, self._h, self._f)

    def solve_binding(self, problem: "_Problem", binding: np.ndarray) -> None:
        """The QP solver on each of the ``binding`` problems (condensed first),
        warm-started at the shifted previous plan, which is also the fallback."""
        b, t, nu = self.batch, self.horizon, self.nu
        u_prev = problem.terms[5]
        previous = self._shifted_previous(u_prev, problem.u_min, problem.u_max).reshape(b, t * nu)
        self._last_qps = (problem.lb, problem.ub, previous)
        for i in binding:
            solution = self._solvers[i].solve(self._h[i], self._f[i], problem.lb[i], problem.ub[i], previous[i])
            problem.solver_time_s += solution.solve_time_s
            problem.status[i], problem.iterations[i] = solution.status, solution.iterations
            if solution.ok:
                self._plans[i], problem.ok[i] = solution.x, True
            else:
                self._plans[i], problem.fallback[i] = previous[i], True
                self.failures += 1

    def condensed_qp(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Copies of the last QP problem ``i`` was sent to the solver with: H, f,
        lb, ub and the warm start (for benchmarks of the solvers)."""
        lb, ub, warm = self._last_qps
        return self._h[i].copy(), self._f[i].copy(), lb[i].copy(), ub[i].copy(), warm[i].copy()

    def finish(self, problem: "_Problem") -> Plan:
        """The plan of every problem, clamped to the bounds (and kept for the next tick)."""
        u = np.clip(self._plans, problem.lb, problem.ub).reshape(self.batch, self.horizon, self.nu)
        self._previous = u
        return Plan(u, problem.ok.copy(), self._inside.copy(), problem.fallback, problem.status, problem.solver_time_s,
                    time.perf_counter() - problem.started_s, problem.iterations)

    def _shifted_previous(self, u_prev: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> np.ndarray:
        """The previous plan advanced one step (last input repeated), clamped;
        without one, the input applied now held over the horizon (this solver's buffer)."""
        held = self._held
        if self._previous is None:
            held[:] = u_prev[:, None, :]
        else:
            held[:, :-1] = self._previous[:, 1:]
            held[:, -1] = self._previous[:, -1]
        return np.clip(held, u_min[:, None, :], u_max[:, None, :], out=held)


@dataclass
class _Problem:
    """One tick's stack as :class:`CondensedMPC`'s stages pass it along."""

    terms: tuple
    lb: np.ndarray
    ub: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    ok: np.ndarray
    fallback: np.ndarray
    status: list[str]
    iterations: np.ndarray
    started_s: float  # Plan.total_time_s runs from here
    solver_time_s: float = 0.0
