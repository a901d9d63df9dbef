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

__all__ = ["expm_stack", "c2d_affine", "decouple_groups", "condense", "lq_unconstrained"]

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
def _affine_step(a: np.ndarray, b: np.ndarray, w: np.ndarray, x: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    """out = A x + B u + w, without allocating (x and out must not alias)."""
    for r in range(a.shape[0]):
        acc = w[r]
        for k in range(a.shape[1]):
            acc += a[r, k] * x[k]
        for k in range(b.shape[1]):
            acc += b[r, k] * u[k]
        out[r] = acc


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
    nx = a.shape[0]
    x1 = np.empty(nx)
    _affine_step(a, b, w, x0, u0, x1)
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


@njit(cache=True)
def lq_unconstrained(
    a: np.ndarray, bm: np.ndarray, w: np.ndarray, x0: np.ndarray, x_ref: np.ndarray, u_prev: np.ndarray,
    state_w: np.ndarray, rate_w: np.ndarray, target_w: np.ndarray, u_target: np.ndarray, horizon: int,
    lb: np.ndarray, ub: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The unconstrained minimizer of the condensed cost by a Riccati recursion,
    and whether it lies within lb..ub.

    The minimizer of :func:`condense`'s 0.5 U'HU + f'U, in O(T (nx + nu)^3)
    instead of the O((T nu)^3) of factoring H: the state is augmented with the
    previous input, z_k = [x_k, u_{k-1}], so the rate term is a stage cost;
    V_k(z) = z'P z + 2 p'z, u_k = K_k z_k + k_k. A Quu that is not positive
    definite gives ``inside = False`` (the QP solver then decides).
    """
    b, nx, nu = bm.shape[0], bm.shape[1], bm.shape[2]
    t = horizon
    nz = nx + nu
    plans = np.zeros((b, t * nu))
    inside = np.zeros(b, np.bool_)
    gain = np.empty((t, nu, nz))
    ff = np.empty((t, nu))
    p_mat = np.empty((nz, nz))
    p_vec = np.empty(nz)
    pf = np.empty((nz, nz))  # P F (only the first nx columns of F are nonzero)
    ph = np.empty(nz)
    pg = np.empty((nz, nu))
    quu = np.empty((nu, nu))
    qu = np.empty(nu)
    qzu = np.empty((nz, nu))
    qz = np.empty(nz)
    qzz = np.empty((nz, nz))
    low = np.empty((nu, nu))
    rhs = np.empty((nu, nz + 1))
    z = np.empty(nz)
    u = np.empty(nu)
    xn = np.empty(nx)
    for i in range(b):
        ai, bi, wi = a[i], bm[i], w[i]
        # V_T: x_T cost
        p_mat[:] = 0.0
        p_vec[:] = 0.0
        for r in range(nx):
            p_mat[r, r] = state_w[i, r]
            p_vec[r] = -state_w[i, r] * x_ref[i, r]
        ok = True
        for k in range(t - 1, -1, -1):
            # next z' = F z + G u + h with F = [[A, 0], [0, 0]], G = [[B], [I]], h = [w, 0]
            # ph = P h + p
            for r in range(nz):
                acc = p_vec[r]
                for c in range(nx):
                    acc += p_mat[r, c] * wi[c]
                ph[r] = acc
            # PG = P G  (nz x nu)
            for r in range(nz):
                for c in range(nu):
                    acc = p_mat[r, nx + c]
                    for m in range(nx):
                        acc += p_mat[r, m] * bi[m, c]
                    pg[r, c] = acc
            # Quu = Luu + G'PG; qu = lu + G' ph
            for r in range(nu):
                for c in range(nu):
                    acc = pg[nx + r, c]
                    for m in range(nx):
                        acc += bi[m, r] * pg[m, c]
                    quu[r, c] = acc
                quu[r, r] += rate_w[i, r] + target_w[i, r]
                acc = ph[nx + r] - target_w[i, r] * u_target[i, r]
                for m in range(nx):
                    acc += bi[m, r] * ph[m]
                qu[r] = acc
            # Qzu = Lzu + F'PG: rows 0..nx-1 = A' PG[:nx]; rows nx.. = -R (rate term)
            qzu[:] = 0.0
            for r in range(nx):
                for c in range(nu):
                    acc = 0.0
                    for m in range(nx):
                        acc += ai[m, r] * pg[m, c]
                    qzu[r, c] = acc
            for r in range(nu):
                qzu[nx + r, r] -= rate_w[i, r]
            # qz = lz + F' ph: x rows A' ph[:nx] - Q x_ref (k >= 1); u rows 0
            qz[:] = 0.0
            for r in range(nx):
                acc = 0.0
                for m in range(nx):
                    acc += ai[m, r] * ph[m]
                if k >= 1:
                    acc -= state_w[i, r] * x_ref[i, r]
                qz[r] = acc
            # Qzz = Lzz + F'PF: x block A' P_xx A (+ Q for k >= 1); u block R
            for r in range(nz):
                for c in range(nx):
                    acc = 0.0
                    for m in range(nx):
                        acc += p_mat[r, m] * ai[m, c]
                    pf[r, c] = acc
            qzz[:] = 0.0
            for r in range(nx):
                for c in range(nx):
                    acc = 0.0
                    for m in range(nx):
                        acc += ai[m, r] * pf[m, c]
                    qzz[r, c] = acc
                if k >= 1:
                    qzz[r, r] += state_w[i, r]
            for r in range(nu):
                qzz[nx + r, nx + r] += rate_w[i, r]
            # K = -Quu^-1 Qzu', kff = -Quu^-1 qu (Cholesky of the nu x nu Quu)
            low[:] = 0.0
            for r in range(nu):
                for c in range(r + 1):
                    acc = quu[r, c]
                    for m in range(c):
                        acc -= low[r, m] * low[c, m]
                    if r == c:
                        if not acc > 0.0:
                            ok = False
                            break
                        low[r, r] = np.sqrt(acc)
                    else:
                        low[r, c] = acc / low[c, c]
                if not ok:
                    break
            if not ok:
                break
            for r in range(nu):
                for c in range(nz):
                    rhs[r, c] = -qzu[c, r]
                rhs[r, nz] = -qu[r]
            for c in range(nz + 1):  # solve L L' X = rhs, column by column
                for r in range(nu):
                    acc = rhs[r, c]
                    for m in range(r):
                        acc -= low[r, m] * rhs[m, c]
                    rhs[r, c] = acc / low[r, r]
                for r in range(nu - 1, -1, -1):
                    acc = rhs[r, c]
                    for m in range(r + 1, nu):
                        acc -= low[m, r] * rhs[m, c]
                    rhs[r, c] = acc / low[r, r]
            for r in range(nu):
                for c in range(nz):
                    gain[k, r, c] = rhs[r, c]
                ff[k, r] = rhs[r, nz]
            # P = Qzz + Qzu K, p = qz + Qzu kff (symmetric by construction)
            for r in range(nz):
                for c in range(nz):
                    acc = qzz[r, c]
                    for m in range(nu):
                        acc += qzu[r, m] * gain[k, m, c]
                    p_mat[r, c] = acc
                acc = qz[r]
                for m in range(nu):
                    acc += qzu[r, m] * ff[k, m]
                p_vec[r] = acc
        if not ok:
            continue
        # forward pass from z_0 = [x0, u_prev]
        for r in range(nx):
            z[r] = x0[i, r]
        for r in range(nu):
            z[nx + r] = u_prev[i, r]
        feasible = True
        for k in range(t):
            for r in range(nu):
                acc = ff[k, r]
                for c in range(nz):
                    acc += gain[k, r, c] * z[c]
                u[r] = acc
                plans[i, k * nu + r] = acc
                if not (acc >= lb[i, k * nu + r] - 1e-9 and acc <= ub[i, k * nu + r] + 1e-9):
                    feasible = False
            _affine_step(ai, bi, wi, z[:nx], u, xn)
            for r in range(nx):
                z[r] = xn[r]
            for r in range(nu):
                z[nx + r] = u[r]
        inside[i] = feasible
    return plans, inside
