"""Box-constrained QP solvers behind one interface.

Every MPC of softarm reduces, after condensing, to

    minimize 0.5 x' H x + f' x   subject to   lb <= x <= ub

with H dense and positive definite. Two backends solve it:

- ``daqp``: DAQP, a dense dual active-set solver; it takes the bounds as
  simple bounds and is warm-started from a primal guess (the shifted
  previous plan). Measured much faster than OSQP on these small QPs
  (``softarm bench``), so it is the default.
- ``osqp``: OSQP 1.x, ADMM on the sparse form; the workspace is set up
  once and then updated in place (``update(Px=, q=, l=, u=)``), warm-started
  with ``warm_start(x=)``. Polishing is off: on problems with no active
  bound it only prints a notice on stdout; the tolerance is tight instead.

A solver never raises on a hard problem: it returns a :class:`QPSolution`
with ``ok=False`` and a status, and the MPC decides what to send instead.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

__all__ = ["QPSolution", "BoxQPSolver", "DaqpSolver", "OsqpSolver", "make_solver", "BACKENDS"]

BACKENDS = ("daqp", "osqp")


@dataclass(frozen=True)
class QPSolution:
    """Result of one solve. ``x`` is meaningful only when ``ok``."""

    x: np.ndarray
    ok: bool
    status: str
    iterations: int
    solve_time_s: float  # wall time of the solver call(s), wrapper included


class BoxQPSolver(Protocol):
    """A persistent solver for a sequence of box QPs of one size."""

    name: str

    def solve(
        self, h: np.ndarray, f: np.ndarray, lb: np.ndarray, ub: np.ndarray, x_warm: np.ndarray | None
    ) -> QPSolution: ...


class DaqpSolver:
    """DAQP on ``min 0.5 x'Hx + f'x, lb <= x <= ub`` (bounds as simple bounds).

    DAQP 0.11's Python wrapper silently returns wrong plans for arrays that
    are not C-contiguous (slices, transposes), with exit flag 1 all the same:
    every array is passed through ``np.ascontiguousarray`` (tested).
    """

    name = "daqp"

    def __init__(self, n: int, iter_limit: int = 1000) -> None:
        self.n = n
        self.iter_limit = iter_limit
        self._a = np.zeros((0, n))

    def solve(
        self, h: np.ndarray, f: np.ndarray, lb: np.ndarray, ub: np.ndarray, x_warm: np.ndarray | None
    ) -> QPSolution:
        kwargs = {"iter_limit": self.iter_limit}
        if x_warm is not None:
            kwargs["primal_start"] = np.ascontiguousarray(x_warm, dtype=float)
        t0 = time.perf_counter()
        try:
            x, _fval, flag, info = daqp.solve(
                np.ascontiguousarray(h, dtype=float),
                np.ascontiguousarray(f, dtype=float),
                self._a,
                np.ascontiguousarray(ub, dtype=float),
                np.ascontiguousarray(lb, dtype=float),
                **kwargs,
            )
        except Exception as exc:  # the wrapper raises on malformed data
            return QPSolution(np.zeros(self.n), False, f"daqp error: {exc}", 0, time.perf_counter() - t0)
        x = np.asarray(x, dtype=float)
        ok = flag in (1, 2) and x.shape == (self.n,) and bool(np.all(np.isfinite(x)))
        status = {1: "solved", 2: "solved (soft)", -1: "infeasible", -3: "cycling", -4: "unbounded",
                  -5: "iteration limit", -6: "nonconvex"}.get(int(flag), f"exit flag {flag}")
        return QPSolution(x, ok, status, int(info.get("iterations", 0)), time.perf_counter() - t0)


class OsqpSolver:
    """OSQP with a persistent workspace: set up on the first solve, then updated."""

    name = "osqp"

    def __init__(self, n: int, eps: float = 1e-8, max_iter: int = 10000) -> None:
        self.n = n
        self.eps = eps
        self.max_iter = max_iter
        # CSC order of the upper triangle: column by column, rows 0..j.
        cols = np.concatenate([np.full(j + 1, j) for j in range(n)])
        rows = np.concatenate([np.arange(j + 1) for j in range(n)])
        self._triu = (rows, cols)
        self._pattern = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
        self._solver: osqp.OSQP | None = None

    def solve(
        self, h: np.ndarray, f: np.ndarray, lb: np.ndarray, ub: np.ndarray, x_warm: np.ndarray | None
    ) -> QPSolution:
        px = np.ascontiguousarray(h[self._triu])
        t0 = time.perf_counter()
        try:
            if self._solver is None:
                p = sp.csc_matrix((px, self._pattern.indices, self._pattern.indptr), shape=(self.n, self.n))
                self._solver = osqp.OSQP()
                self._solver.setup(
                    P=p, q=f, A=sp.identity(self.n, format="csc"), l=lb, u=ub, verbose=False,
                    warm_starting=True, polishing=False, eps_abs=self.eps, eps_rel=self.eps,
                    max_iter=self.max_iter,
                )
            else:
                self._solver.update(Px=px, q=f, l=lb, u=ub)
            if x_warm is not None:
                self._solver.warm_start(x=x_warm)
            result = self._solver.solve(raise_error=False)
        except Exception as exc:  # setup rejects non-convex or malformed data
            self._solver = None
            return QPSolution(np.zeros(self.n), False, f"osqp error: {exc}", 0, time.perf_counter() - t0)
        info = result.info
        x = np.asarray(result.x, dtype=float)
        solved = info.status_val in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        ok = bool(solved and x.shape == (self.n,) and np.all(np.isfinite(x)))
        return QPSolution(x, ok, str(info.status), int(info.iter), time.perf_counter() - t0)


def make_solver(backend: str, n: int) -> BoxQPSolver:
    """A solver for QPs with ``n`` variables; ``backend`` is "daqp" or "osqp"."""
    if backend == "daqp":
        return DaqpSolver(n)
    if backend == "osqp":
        return OsqpSolver(n)
    raise ValueError(f"unknown QP backend {backend!r}; choose one of {', '.join(BACKENDS)}")
