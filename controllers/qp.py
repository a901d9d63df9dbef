"""Box-constrained QP solvers behind one interface.

Every MPC of softarm reduces, after condensing, to

    minimize 0.5 x' H x + f' x   subject to   lb <= x <= ub

with H dense and positive definite. Two backends solve it:

- ``daqp``: DAQP, a dense dual active-set solver; it takes the bounds as
  simple bounds and is warm-started from a primal guess (the shifted
  previous plan: its working set, the bounds it sits on). One ``daqp.Model``
  workspace per solver, set up once and then updated in place from
  preallocated C-contiguous buffers, so a solve costs DAQP's own time and
  little else. Measured much faster than OSQP, quadprog and proxsuite on
  these small QPs (``softarm bench``), so it is the default.
- ``osqp``: OSQP 1.x, ADMM on the sparse form; the workspace is set up
  once and then updated in place (``update(Px=, q=, l=, u=)``), warm-started
  with ``warm_start(x=)``. Polishing is off: on problems with no active
  bound it only prints a notice on stdout; the tolerance is tight instead.

Two more, the peers ``softarm bench`` holds DAQP against on the same
recorded QPs (the optional extra ``softarm[solvers]``; not MPC backends):
``quadprog`` (Goldfarb-Idnani, dense dual active set, the bounds as 2n
general inequalities) and ``proxsuite`` (ProxQP's dense backend with box
constraints, warm-started from its previous result).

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

from controllers.kernels import primal_active_set

__all__ = [
    "QPSolution",
    "BoxQPSolver",
    "DaqpSolver",
    "OsqpSolver",
    "QuadprogSolver",
    "ProxsuiteSolver",
    "make_solver",
    "BACKENDS",
    "PEER_SOLVERS",
]

BACKENDS = ("daqp", "osqp")
PEER_SOLVERS = ("quadprog", "proxsuite")  # softarm[solvers]: for the bench's comparison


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

    Every array passes ``np.ascontiguousarray`` before DAQP sees it: DAQP 0.11's
    Python wrapper silently returns wrong plans for arrays that are not
    C-contiguous (slices, transposes), with exit flag 1 all the same (tested). The warm start is DAQP's own rule for a primal
    guess (``daqp_primal_init_active``: the bounds within 1e-9 of it start
    active), given to the persistent workspace as its constraint senses.
    """

    name = "daqp"

    def __init__(self, n: int, iter_limit: int = 1000) -> None:
        self.n = n
        self.iter_limit = iter_limit
        self._a = np.zeros((0, n))
        self._sense = np.zeros(n, dtype=np.intc)
        self._model: daqp.Model | None = None

    def solve(
        self, h: np.ndarray, f: np.ndarray, lb: np.ndarray, ub: np.ndarray, x_warm: np.ndarray | None
    ) -> QPSolution:
        t0 = time.perf_counter()
        c = np.ascontiguousarray  # (a copy only where an array is not C-contiguous float64 already)
        try:
            h, f, lb, ub = c(h, dtype=float), c(f, dtype=float), c(lb, dtype=float), c(ub, dtype=float)
            if x_warm is None:
                self._sense[:] = 0
            else:
                primal_active_set(c(x_warm, dtype=float), lb, ub, self._sense)
            if self._model is None:
                model = daqp.Model()
                model.settings = {"iter_limit": self.iter_limit}
                flag, _ = model.setup(h, f, self._a, ub, lb, self._sense)
                if flag < 0:
                    return QPSolution(np.zeros(self.n), False, _STATUS.get(int(flag), f"setup flag {flag}"), 0,
                                      time.perf_counter() - t0)
                self._model = model
            else:
                flag = self._model.update(H=h, f=f, bupper=ub, blower=lb, sense=self._sense)
                if flag < 0:
                    self._model = None  # set up afresh next time
                    return QPSolution(np.zeros(self.n), False, _STATUS.get(int(flag), f"update flag {flag}"), 0,
                                      time.perf_counter() - t0)
            x, _fval, flag, info = self._model.solve()
        except Exception as exc:  # the wrapper raises on malformed data
            self._model = None
            return QPSolution(np.zeros(self.n), False, f"daqp error: {exc}", 0, time.perf_counter() - t0)
        ok = flag in (1, 2) and x.shape == (self.n,) and bool(np.all(np.isfinite(x)))
        status = _STATUS.get(int(flag), f"exit flag {flag}")
        return QPSolution(x, ok, status, int(info.get("iterations", 0)), time.perf_counter() - t0)


_STATUS = {  # DAQP's exit flags (its include/constants.h; checked on 0.11.0)
    1: "solved", 2: "solved (soft)", -1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit",
    -5: "nonconvex", -6: "overdetermined initial working set", -7: "time limit", -8: "unsupported problem",
}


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


class QuadprogSolver:
    """quadprog (Goldfarb-Idnani) on the box QP: ``lb <= x <= ub`` as ``[I, -I]' x
    >= [lb, -ub]``. It takes no warm start. Needs the ``quadprog`` package."""

    name = "quadprog"

    def __init__(self, n: int) -> None:
        import quadprog

        self.n = n
        self._solve_qp = quadprog.solve_qp
        self._c = np.ascontiguousarray(np.hstack([np.eye(n), -np.eye(n)]))
        self._b = np.zeros(2 * n)

    def solve(
        self, h: np.ndarray, f: np.ndarray, lb: np.ndarray, ub: np.ndarray, x_warm: np.ndarray | None
    ) -> QPSolution:
        t0 = time.perf_counter()
        self._b[: self.n], self._b[self.n :] = lb, -np.asarray(ub)
        try:
            x, _f, _xu, iterations, _lag, _act = self._solve_qp(np.ascontiguousarray(h, float),
                                                              -np.ascontiguousarray(f, float), self._c, self._b, 0)
        except ValueError as exc:  # "matrix G is not positive definite", "constraints are inconsistent"
            return QPSolution(np.zeros(self.n), False, f"quadprog: {exc}", 0, time.perf_counter() - t0)
        ok = bool(np.all(np.isfinite(x)))
        return QPSolution(np.asarray(x, float), ok, "solved" if ok else "non-finite", int(iterations[0]),
                          time.perf_counter() - t0)


class ProxsuiteSolver:
    """ProxQP (proxsuite's dense backend, box constraints), its workspace set up on
    the first solve and then updated, warm-started with the previous result.
    Needs the ``proxsuite`` package."""

    name = "proxsuite"

    def __init__(self, n: int, eps: float = 1e-9) -> None:
        from proxsuite import proxqp

        self.n = n
        self.eps = eps
        self._proxqp = proxqp
        self._qp = None

    def solve(
        self, h: np.ndarray, f: np.ndarray, lb: np.ndarray, ub: np.ndarray, x_warm: np.ndarray | None
    ) -> QPSolution:
        proxqp = self._proxqp
        c = np.ascontiguousarray
        t0 = time.perf_counter()
        try:
            if self._qp is None:
                qp = proxqp.dense.QP(self.n, 0, 0, True)
                qp.settings.eps_abs, qp.settings.eps_rel, qp.settings.verbose = self.eps, 0.0, False
                qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                qp.init(c(h, float), c(f, float), None, None, None, None, None, c(lb, float), c(ub, float))
                self._qp = qp
            else:
                self._qp.update(H=c(h, float), g=c(f, float), l_box=c(lb, float), u_box=c(ub, float))
            self._qp.solve()
        except Exception as exc:  # noqa: BLE001 - a failed solve is a status
            self._qp = None
            return QPSolution(np.zeros(self.n), False, f"proxsuite error: {exc}", 0, time.perf_counter() - t0)
        info = self._qp.results.info
        x = np.array(self._qp.results.x, dtype=float)
        ok = info.status == proxqp.QPSolverOutput.PROXQP_SOLVED and bool(np.all(np.isfinite(x)))
        return QPSolution(x, ok, str(info.status), int(info.iter), time.perf_counter() - t0)


_SOLVERS = {"daqp": DaqpSolver, "osqp": OsqpSolver, "quadprog": QuadprogSolver, "proxsuite": ProxsuiteSolver}


def make_solver(backend: str, n: int) -> BoxQPSolver:
    """A solver for QPs with ``n`` variables; ``backend`` is "daqp" or "osqp" (the
    MPC's), or a peer of :data:`PEER_SOLVERS` (needs ``softarm[solvers]``)."""
    if backend not in _SOLVERS:
        raise ValueError(f"unknown QP backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    return _SOLVERS[backend](n)
