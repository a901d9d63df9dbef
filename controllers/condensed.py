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

Two exact shortcuts keep the hot path short: the prediction matrices come
from one pass of matrix powers shared by all problems in the stack, and a
problem whose unconstrained minimizer already satisfies the bounds takes it
(for a convex QP that is the constrained optimum) without calling the QP
solver. A problem the solver fails on falls back to the previous plan,
shifted by one step and clamped to the bounds, and is counted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from controllers.discretization import AffineModel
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
        # Block-Toeplitz gather: block (k, j) of the input-to-state map is A^(k-j) B.
        k, j = np.meshgrid(np.arange(horizon), np.arange(horizon), indexing="ij")
        self._toeplitz_index = np.where(k >= j, k - j, 0)
        self._toeplitz_mask = (k >= j).astype(float)[None, :, :, None, None]
        self._previous: np.ndarray | None = None  # (b, T, nu)
        self._cost_cache: tuple | None = None
        self.failures = 0

    def reset(self) -> None:
        """Forget the previous plan (warm start and fallback)."""
        self._previous = None

    # -- building -----------------------------------------------------------
    def _cost_terms(self, cost: QuadraticCost, u_min: np.ndarray, u_max: np.ndarray) -> dict:
        """Everything that depends on the weights and bounds only, cached until they change."""
        key = (id(cost), u_min.tobytes(), u_max.tobytes())
        if self._cost_cache is not None and self._cost_cache[0] == key:
            return self._cost_cache[1]
        b, t, nu = self.batch, self.horizon, self.nu
        sel = np.flatnonzero(np.any(cost.state_weight > 0, axis=0))
        # D' R D for the input differences u_k - u_{k-1} (u_{-1} enters f).
        d = np.eye(t) - np.eye(t, k=-1)
        rate_h = np.einsum("kl,bi,ij->bkilj", d.T @ d, cost.rate_weight, np.eye(nu)).reshape(b, t * nu, t * nu)
        s_tiled = np.tile(cost.target_weight, (1, t))
        rate_h[:, np.arange(t * nu), np.arange(t * nu)] += s_tiled
        terms = {
            "sel": sel,
            "q_w": np.tile(cost.state_weight[:, sel], (1, t)),
            "h_const": rate_h,
            "f_const": -s_tiled * np.tile(cost.u_target, (1, t)),
            "rate_w": cost.rate_weight,
            "lb": np.tile(u_min, (1, t)),
            "ub": np.tile(u_max, (1, t)),
        }
        self._cost_cache = (key, terms)
        return terms

    def _powers(self, a: np.ndarray) -> np.ndarray:
        """A^0 .. A^T, (b, T+1, nx, nx), by doubling: log2(T) batched products."""
        t = self.horizon
        p = np.empty((self.batch, t + 1, self.nx, self.nx))
        p[:, 0] = np.eye(self.nx)
        p[:, 1] = a
        have = 2  # p[:, :have] known
        while have <= t:
            take = min(have, t + 1 - have)
            p[:, have : have + take] = p[:, :take] @ (p[:, have - 1] @ a)[:, None]
            have += take
        return p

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
        c = self._cost_terms(cost, u_min, u_max)
        sel = c["sel"]
        ms = sel.size
        powers = self._powers(model.A)
        akb = powers[:, :t, sel] @ model.B[:, None]  # (b, T, ms, nu): rows of A^j B that are weighted
        akw = np.cumsum(powers[:, :t, sel] @ model.w[:, None, :, None], axis=1)[..., 0]  # sum_{j<k} A^j w
        x_free = (powers[:, 1:, sel] @ x0[:, None, :, None])[..., 0] + akw  # x_k, k = 1..T
        gam = akb[:, self._toeplitz_index] * self._toeplitz_mask  # (b, T, T, ms, nu)
        gam = gam.transpose(0, 1, 3, 2, 4).reshape(b, t * ms, t * nu)
        resid = (x_free - x_ref[:, None, sel]).reshape(b, t * ms)
        gq = gam.transpose(0, 2, 1) * c["q_w"][:, None, :]
        h = gq @ gam + c["h_const"]
        f = (gq @ resid[..., None])[..., 0] + c["f_const"]
        f[:, :nu] -= c["rate_w"] * u_prev
        lb, ub = c["lb"], c["ub"]

        # Unconstrained minimizers; where they respect the bounds they are optimal.
        try:
            if not self.shortcut:
                raise np.linalg.LinAlgError
            plans = np.linalg.solve(h, -f[..., None])[..., 0]
            unconstrained = np.all((plans >= lb - 1e-9) & (plans <= ub + 1e-9) & np.isfinite(plans), axis=1)
        except np.linalg.LinAlgError:
            plans, unconstrained = np.zeros((b, t * nu)), np.zeros(b, bool)
        ok = unconstrained.copy()
        fallback = np.zeros(b, bool)
        status = ["unconstrained"] * b
        iterations = np.zeros(b, int)
        solver_time = 0.0
        if not unconstrained.all():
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

    @staticmethod
    def predict(model: AffineModel, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States x_1..x_T (b, T, nx) of ``model`` from x0 (b, nx) under u (b, T, nu)."""
        x = x0
        out = np.empty(u.shape[:2] + x0.shape[-1:])
        for k in range(u.shape[1]):
            x = model.step(x, u[:, k])
            out[:, k] = x
        return out

    def _shifted_previous(self, u_prev: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> np.ndarray:
        """The previous plan advanced one step (last input repeated), clamped;
        without one, the input applied now held over the horizon."""
        if self._previous is None:
            held = np.repeat(u_prev[:, None, :], self.horizon, axis=1)
        else:
            held = np.concatenate([self._previous[:, 1:], self._previous[:, -1:]], axis=1)
        return np.clip(held, u_min[:, None, :], u_max[:, None, :])

