"""Compiled inner loops (numba): the matrix exponential and MPC condensing.

These are the two places where a control tick does many small operations in
a row; written as plain loops and compiled once (``cache=True`` keeps the
machine code in ``__pycache__``), they cost microseconds instead of the
hundreds that as many separate numpy calls cost. The math is documented
where it is used: :mod:`controllers.discretization` and
:mod:`controllers.condensed`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["expm_stack", "c2d_affine", "decouple_groups", "condense", "solve_unconstrained"]

_TAYLOR_DEGREE = 10


@njit(cache=True)
def expm_stack(x: np.ndarray) -> np.ndarray:
    """exp of each matrix of a stack (b, m, m): scaling and squaring with a
    degree-10 Taylor polynomial in Horner form, after scaling to ||X|| <= 1/2
    (max row sum), so the truncation is below 2e-11 relative."""
    b, m = x.shape[0], x.shape[1]
    out = np.empty_like(x)
    eye = np.eye(m)
    for i in range(b):
        norm = 0.0
        for r in range(m):
            s = 0.0
            for c in range(m):
                s += abs(x[i, r, c])
            norm = max(norm, s)
        squarings = 0
        while norm > 0.5:
            norm *= 0.5
            squarings += 1
        xs = x[i] / (2.0**squarings)
        result = eye + xs / _TAYLOR_DEGREE
        for k in range(_TAYLOR_DEGREE - 1, 0, -1):
            result = eye + (xs @ result) / k
        for _ in range(squarings):
            result = result @ result
        out[i] = result
    return out


@njit(cache=True)
def condense(
    a: np.ndarray,  # (b, nx, nx)
    bm: np.ndarray,  # (b, nx, nu)
    w: np.ndarray,  # (b, nx)
    x0: np.ndarray,  # (b, nx)
    x_ref: np.ndarray,  # (b, nx)
    u_prev: np.ndarray,  # (b, nu)
    state_w: np.ndarray,  # (b, nx) weights on x_k - x_ref, k = 1..T
    rate_w: np.ndarray,  # (b, nu) weights on u_k - u_{k-1}
    target_w: np.ndarray,  # (b, nu) weights on u_k - u_target
    u_target: np.ndarray,  # (b, nu)
    horizon: int,
) -> tuple[np.ndarray, np.ndarray]:
    """H (b, T nu, T nu) and f (b, T nu) of the condensed cost 0.5 U'HU + f'U.

    x_k = A^k x0 + sum_{j<k} A^(k-1-j) (B u_j + w); the state cost only visits
    the weighted components, through the impulse responses h_m = A^m B.
    """
    b, nx, nu = bm.shape[0], bm.shape[1], bm.shape[2]
    t = horizon
    n = t * nu
    h_out = np.zeros((b, n, n))
    f_out = np.zeros((b, n))
    for i in range(b):
        weighted = np.empty(nx, np.int64)
        ms = 0
        for s in range(nx):
            if state_w[i, s] > 0.0:
                weighted[ms] = s
                ms += 1
        imp = np.empty((t, ms, nu))  # imp[m] = rows of A^m B
        resid = np.empty((t, ms))  # free response x_{k+1} - x_ref on the weighted rows
        power_b = bm[i].copy()  # A^m B
        next_b = np.empty_like(power_b)
        x = x0[i].copy()
        next_x = np.empty_like(x)
        ai = a[i]
        for k in range(t):
            for r in range(ms):
                for c in range(nu):
                    imp[k, r, c] = power_b[weighted[r], c]
            # x <- A x + w and A^m B <- A A^m B, as loops: no allocation, no BLAS call
            for r in range(nx):
                acc = w[i, r]
                for c in range(nx):
                    acc += ai[r, c] * x[c]
                next_x[r] = acc
                for d in range(nu):
                    acc = 0.0
                    for c in range(nx):
                        acc += ai[r, c] * power_b[c, d]
                    next_b[r, d] = acc
            x, next_x = next_x, x
            power_b, next_b = next_b, power_b
            for r in range(ms):
                resid[k, r] = x[weighted[r]] - x_ref[i, weighted[r]]
        h = h_out[i]
        f = f_out[i]
        q = np.empty(ms)
        for r in range(ms):
            q[r] = state_w[i, weighted[r]]
        # tracking, gradient: f_(j,c) = sum_{k>=j} sum_r q_r imp[k-j, r, c] resid[k, r]
        for j in range(t):
            for c in range(nu):
                acc = 0.0
                for k in range(j, t):
                    for r in range(ms):
                        acc += q[r] * imp[k - j, r, c] * resid[k, r]
                f[j * nu + c] += acc
        # tracking, Hessian: H_(j,c),(j+d,e) = sum_{m < T-j-d} sum_r q_r imp[m+d, r, c] imp[m, r, e],
        # a prefix sum over m for each lag d (Toeplitz structure): O(T^2) instead of O(T^3)
        cum = np.empty((t + 1, nu, nu))
        for d in range(t):
            cum[0] = 0.0
            for m in range(t - d):
                for c in range(nu):
                    for e in range(nu):
                        acc = 0.0
                        for r in range(ms):
                            acc += q[r] * imp[m + d, r, c] * imp[m, r, e]
                        cum[m + 1, c, e] = cum[m, c, e] + acc
            for j in range(t - d):
                length = t - j - d
                for c in range(nu):
                    for e in range(nu):
                        h[(j + d) * nu + e, j * nu + c] += cum[length, c, e]  # lower triangle
        # input rate (u_{-1} = u_prev) and input target
        for k in range(t):
            for c in range(nu):
                p = k * nu + c
                h[p, p] += target_w[i, c] + rate_w[i, c] * (2.0 if k < t - 1 else 1.0)
                f[p] -= target_w[i, c] * u_target[i, c]
                if k > 0:
                    h[p, p - nu] -= rate_w[i, c]
        for c in range(nu):
            f[c] -= rate_w[i, c] * u_prev[i, c]
        # the loops filled the lower triangle (the diagonal blocks fully): mirror it
        for r in range(n):
            for c in range(r + 1, n):
                h[r, c] = h[c, r]
    return h_out, f_out


@njit(cache=True)
def solve_unconstrained(h: np.ndarray, f: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per problem, the minimizer -H^-1 f (Cholesky) and whether it lies within
    lb..ub (then it is the box-constrained optimum too). A Hessian that is not
    positive definite gives ``inside = False``, so the QP solver decides."""
    b, n = f.shape[0], f.shape[1]
    x_out = np.zeros((b, n))
    inside = np.zeros(b, np.bool_)
    low = np.empty((n, n))
    y = np.empty(n)
    for i in range(b):
        ok = True
        for r in range(n):  # H = L L'
            for c in range(r + 1):
                acc = h[i, r, c]
                for k in range(c):
                    acc -= low[r, k] * low[c, k]
                if r == c:
                    if acc <= 0.0:
                        ok = False
                        break
                    low[r, r] = np.sqrt(acc)
                else:
                    low[r, c] = acc / low[c, c]
            if not ok:
                break
        if not ok:
            continue
        for r in range(n):  # L y = -f
            acc = -f[i, r]
            for k in range(r):
                acc -= low[r, k] * y[k]
            y[r] = acc / low[r, r]
        feasible = True
        for r in range(n - 1, -1, -1):  # L' x = y
            acc = y[r]
            for k in range(r + 1, n):
                acc -= low[k, r] * x_out[i, k]
            x_out[i, r] = acc / low[r, r]
            v = x_out[i, r]
            if not (v >= lb[i, r] - 1e-9 and v <= ub[i, r] + 1e-9):  # NaN fails too
                feasible = False
        inside[i] = feasible
    return x_out, inside


@njit(cache=True)
def c2d_affine(a: np.ndarray, b: np.ndarray, c: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A_d, B_d, w of one affine model: exp(dt [[A, B, c], [0, 0, 0]]) split up."""
    nx, nu = a.shape[0], b.shape[1]
    m = nx + nu + 1
    aug = np.zeros((1, m, m))
    for r in range(nx):
        for k in range(nx):
            aug[0, r, k] = a[r, k] * dt_s
        for k in range(nu):
            aug[0, r, nx + k] = b[r, k] * dt_s
        aug[0, r, m - 1] = c[r] * dt_s
    e = expm_stack(aug)[0]
    return e[:nx, :nx].copy(), e[:nx, nx : nx + nu].copy(), e[:nx, m - 1].copy()


@njit(cache=True)
def decouple_groups(
    a: np.ndarray, b: np.ndarray, w: np.ndarray, x0: np.ndarray, u0: np.ndarray,
    state_groups: np.ndarray, input_groups: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per group g: A_g, B_g (the entries among its own states and inputs) and
    d_g = x1_g - A_g x0_g - B_g u0_g with x1 = A x0 + B u0 + w."""
    g_count, m = state_groups.shape
    mu = input_groups.shape[1]
    nx, nu = a.shape[0], b.shape[1]
    x1 = np.empty(nx)
    for r in range(nx):
        acc = w[r]
        for k in range(nx):
            acc += a[r, k] * x0[k]
        for k in range(nu):
            acc += b[r, k] * u0[k]
        x1[r] = acc
    a_g = np.empty((g_count, m, m))
    b_g = np.empty((g_count, m, mu))
    d_g = np.empty((g_count, m))
    for g in range(g_count):
        for r in range(m):
            row = state_groups[g, r]
            acc = x1[row]
            for k in range(m):
                v = a[row, state_groups[g, k]]
                a_g[g, r, k] = v
                acc -= v * x0[state_groups[g, k]]
            for k in range(mu):
                v = b[row, input_groups[g, k]]
                b_g[g, r, k] = v
                acc -= v * u0[input_groups[g, k]]
            d_g[g, r] = acc
    return a_g, b_g, d_g
