"""Compiled inner loops (numba) of one MPC tick.

Where a control tick does many small operations in a row they are written
as plain loops and compiled once (``cache=True`` keeps the machine code in
``__pycache__``), so they cost microseconds instead of the hundreds that as
many separate numpy calls cost:

- the Fixed-State model from the rigid-body terms (:func:`fixed_state_model`,
  Eq 3.8-3.9 / 3.16-3.17);
- its exact discretization (:func:`affine_exponential`, :func:`c2d_affine`,
  Eq 3.18), an exponential that exploits the structure of the augmented
  matrix, and the Coupling-Torque split (:func:`discretize_groups`,
  :func:`decouple_groups`, Eq 3.21-3.38);
- the unconstrained plan by a Riccati recursion (:func:`lq_unconstrained`),
  scalar-unrolled for softarm's joint-model sizes (:mod:`controllers.riccati_unrolled`,
  written by :mod:`controllers.riccati_codegen` from the looped kernel here);
- condensing the problems whose bounds bind (:func:`condense_into`).

The math is documented where it is used: :mod:`controllers.discretization`,
:mod:`controllers.linearization` and :mod:`controllers.condensed`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "expm_stack",
    "affine_exponential",
    "c2d_affine",
    "fixed_state_model",
    "discretize_groups",
    "decouple_groups",
    "condense",
    "condense_into",
    "lq_unconstrained",
    "riccati_kernel",
    "looped_riccati_kernel",
    "primal_active_set",
]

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


def condense(
    a: np.ndarray, bm: np.ndarray, w: np.ndarray, x0: np.ndarray, x_ref: np.ndarray, u_prev: np.ndarray,
    state_w: np.ndarray, rate_w: np.ndarray, target_w: np.ndarray, u_target: np.ndarray, horizon: int,
) -> tuple[np.ndarray, np.ndarray]:
    """H (b, T nu, T nu) and f (b, T nu) of the condensed cost 0.5 U'HU + f'U of
    every problem (:func:`condense_into`, allocating)."""
    b, n = bm.shape[0], horizon * bm.shape[2]
    h, f = np.zeros((b, n, n)), np.zeros((b, n))
    condense_into(a, bm, w, x0, x_ref, u_prev, state_w, rate_w, target_w, u_target, horizon, np.arange(b), h, f)
    return h, f


@njit(cache=True)
def condense_into(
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
    problems: np.ndarray,  # (k,) the problems to condense
    h_out: np.ndarray,  # (b, T nu, T nu), written for ``problems`` only
    f_out: np.ndarray,  # (b, T nu), written for ``problems`` only
) -> None:
    """H (T nu, T nu) and f (T nu) of the condensed cost 0.5 U'HU + f'U of each
    of ``problems``, into ``h_out[i]`` and ``f_out[i]``.

    x_k = A^k x0 + sum_{j<k} A^(k-1-j) (B u_j + w); the state cost only visits
    the weighted components, through the impulse responses h_m = A^m B.
    """
    nx, nu = bm.shape[1], bm.shape[2]
    t = horizon
    n = t * nu
    for i in problems:
        h_out[i] = 0.0
        f_out[i] = 0.0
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
def _scaled_squarings(top: np.ndarray, norm_cols: int) -> int:
    """The squarings s that bring ``top``'s max row sum over its first
    ``norm_cols`` columns to <= 1/2 (the scaling of :func:`expm_stack`)."""
    norm = 0.0
    for r in range(top.shape[0]):
        acc = 0.0
        for c in range(norm_cols):
            acc += abs(top[r, c])
        norm = max(norm, acc)
    squarings = 0
    while norm > 0.5:
        norm *= 0.5
        squarings += 1
    return squarings


@njit(cache=True)
def affine_exponential(top: np.ndarray, norm_cols: int, out: np.ndarray) -> None:
    """The first nx rows of exp([[F, G], [0, 0]]), written to ``out`` (nx, nx + ng),
    for ``top`` = [F, G] (nx, nx + ng).

    The same scaling and squaring with the degree-10 Taylor polynomial as
    :func:`expm_stack` (squarings from the max row sum of ``top``'s first
    ``norm_cols`` columns), on the structure of the matrix: its last rows are
    zero, so every power keeps the form [[E, P], [0, I]] and only the top rows
    are computed, ``[F, G] [[R, S], [0, c I]] = [F R, F S + c G]`` (the
    polynomial, by Paterson-Stockmeyer) and ``[E, P]^2 = [E E, E P + P]``
    (squaring), two small matrix products each (BLAS). Columns of G past
    ``norm_cols`` are carried along without changing the scaling (more affine
    terms of the same model)."""
    nx, m = top.shape
    ng = m - nx
    squarings = _scaled_squarings(top, norm_cols)
    scale = 1.0 / (2.0**squarings)
    f, g = np.empty((nx, nx)), np.empty((nx, ng))
    for r in range(nx):
        for c in range(nx):
            f[r, c] = top[r, c] * scale
        for c in range(ng):
            g[r, c] = top[r, nx + c] * scale
    # The Taylor polynomial T(X) = sum_k X^k / k!, k <= 10, by Paterson-Stockmeyer in
    # blocks of three: T = B0 + X3 (B1 + X3 (B2 + X3 B3)), B_j = c_3j I + c_3j+1 X + c_3j+2 X2,
    # with X = [F, G], X2 = X X = [F F, F G], X3 = [F F2, F2 G]: five products instead of
    # Horner's nine. Every block keeps the form [[E, P], [0, c I]] (the constant term
    # sits on the identity block below), carried as (E, P, its constant).
    f2, g2 = np.empty((nx, nx)), np.empty((nx, ng))
    np.dot(f, f, f2)
    np.dot(f, g, g2)
    f3, g3 = np.empty((nx, nx)), np.empty((nx, ng))
    np.dot(f, f2, f3)
    np.dot(f, g2, g3)
    coef = np.empty(_TAYLOR_DEGREE + 1)
    coef[0] = 1.0
    for k in range(1, _TAYLOR_DEGREE + 1):
        coef[k] = coef[k - 1] / k
    e, p = np.empty((nx, nx)), np.empty((nx, ng))  # the running [E, P]; its constant block is `low`
    fe, fp = np.empty((nx, nx)), np.empty((nx, ng))
    # innermost block B3 = c9 I + c10 X
    for r in range(nx):
        for c in range(nx):
            e[r, c] = coef[10] * f[r, c]
        e[r, r] += coef[9]
        for c in range(ng):
            p[r, c] = coef[10] * g[r, c]
    low = coef[9]
    for j in range(2, -1, -1):  # [E, P] <- B_j + X3 [E, P]: X3 [[E, P], [0, low I]] = [F3 E, F3 P + low G3]
        np.dot(f3, e, fe)
        np.dot(f3, p, fp)
        c0, c1, c2 = coef[3 * j], coef[3 * j + 1], coef[3 * j + 2]
        for r in range(nx):
            for c in range(nx):
                e[r, c] = fe[r, c] + (c1 * f[r, c] + c2 * f2[r, c])
            e[r, r] += c0
            for c in range(ng):
                p[r, c] = (fp[r, c] + low * g3[r, c]) + (c1 * g[r, c] + c2 * g2[r, c])
        low = c0
    # squaring: [E, P] <- [E E, E P + P]
    for _ in range(squarings):
        np.dot(e, e, fe)
        np.dot(e, p, fp)
        for r in range(nx):
            for c in range(nx):
                e[r, c] = fe[r, c]
            for c in range(ng):
                p[r, c] += fp[r, c]
    for r in range(nx):
        for c in range(nx):
            out[r, c] = e[r, c]
        for c in range(ng):
            out[r, nx + c] = p[r, c]


@njit(cache=True)
def c2d_affine(a: np.ndarray, b: np.ndarray, c: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A_d, B_d, w of one affine model: exp(dt [[A, B, c], [0, 0, 0]]) split up."""
    nx, nu = a.shape[0], b.shape[1]
    m = nx + nu + 1
    top = np.empty((nx, m))
    for r in range(nx):
        for k in range(nx):
            top[r, k] = a[r, k] * dt_s
        for k in range(nu):
            top[r, nx + k] = b[r, k] * dt_s
        top[r, m - 1] = c[r] * dt_s
    e = np.empty((nx, m))
    affine_exponential(top, m, e)
    return e[:, :nx].copy(), e[:, nx : nx + nu].copy(), e[:, m - 1].copy()


@njit(cache=True)
def fixed_state_model(
    minv: np.ndarray, coriolis: np.ndarray, gravity: np.ndarray, torque_x: np.ndarray, torque_u: np.ndarray,
    rates_x: np.ndarray, rates_u: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray,
) -> None:
    """The Fixed-State model of Eq 3.8-3.9 / 3.16-3.17 into a (nx, nx), b (nx, nu),
    c (nx,): ``A = [[M^-1 (T_x - [C, 0])], [L_x]]``, ``B = [[M^-1 T_u], [L_u]]``,
    ``c = [-M^-1 g, 0]`` (:class:`plant.actuation.ActuationForm`)."""
    n = minv.shape[0]
    nx, nu = torque_x.shape[1], torque_u.shape[1]
    for r in range(n):
        for col in range(nx):
            acc = 0.0
            for k in range(n):
                t = torque_x[k, col] - coriolis[k, col] if col < n else torque_x[k, col]
                acc += minv[r, k] * t
            a[r, col] = acc
        for col in range(nu):
            acc = 0.0
            for k in range(n):
                acc += minv[r, k] * torque_u[k, col]
            b[r, col] = acc
        acc = 0.0
        for k in range(n):
            acc += minv[r, k] * gravity[k]
        c[r] = -acc
    for r in range(nx - n):
        for col in range(nx):
            a[n + r, col] = rates_x[r, col]
        for col in range(nu):
            b[n + r, col] = rates_u[r, col]
        c[n + r] = 0.0


@njit(cache=True)
def discretize_groups(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, accel_offset: np.ndarray, dt_s: float, x0: np.ndarray,
    u0: np.ndarray, state_groups: np.ndarray, input_groups: np.ndarray, a_g: np.ndarray, b_g: np.ndarray,
    d_g: np.ndarray, nominal: np.ndarray,
) -> None:
    """Discretize ``xdot = A x + B u + c + [accel_offset, 0]`` for a zero-order hold
    of dt (Eq 3.18) and split it into the groups of :func:`decouple_groups`
    (Eq 3.21-3.38), into a_g, b_g, d_g; without forming the full A_d, B_d.

    ``nominal`` (nx, nx + nu + 1) receives [A_d, B_d, w] of the model without
    the offset (the affine term of c alone, carried as one more column of the
    same exponential, whose scaling stays that of the model with the offset):
    what an adaptive law compares the measured motion with."""
    nx, nu = b.shape
    n = accel_offset.shape[0]
    m = nx + nu + 2  # [A, B, c + offset, c]
    top = np.empty((nx, m))
    for r in range(nx):
        for k in range(nx):
            top[r, k] = a[r, k] * dt_s
        for k in range(nu):
            top[r, nx + k] = b[r, k] * dt_s
        top[r, nx + nu] = (c[r] + (accel_offset[r] if r < n else 0.0)) * dt_s
        top[r, nx + nu + 1] = c[r] * dt_s
    e = np.empty((nx, m))
    affine_exponential(top, nx + nu + 1, e)
    for r in range(nx):
        for k in range(nx + nu):
            nominal[r, k] = e[r, k]
        nominal[r, nx + nu] = e[r, nx + nu + 1]
    # one-step prediction x1 = A_d x0 + B_d u0 + w, then the groups (Eq 3.27-3.28, 3.35-3.38)
    x1 = np.empty(nx)
    for r in range(nx):
        acc = e[r, nx + nu]
        for k in range(nx):
            acc += e[r, k] * x0[k]
        for k in range(nu):
            acc += e[r, nx + k] * u0[k]
        x1[r] = acc
    g_count, ms = state_groups.shape
    mu = input_groups.shape[1]
    for g in range(g_count):
        for r in range(ms):
            row = state_groups[g, r]
            acc = x1[row]
            for k in range(ms):
                v = e[row, state_groups[g, k]]
                a_g[g, r, k] = v
                acc -= v * x0[state_groups[g, k]]
            for k in range(mu):
                v = e[row, nx + input_groups[g, k]]
                b_g[g, r, k] = v
                acc -= v * u0[input_groups[g, k]]
            d_g[g, r] = acc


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


_RICCATI: dict[tuple[int, int], object] = {}


def riccati_kernel(nx: int, nu: int):
    """:func:`lq_unconstrained`'s kernel for models of ``nx`` states and ``nu``
    inputs: the scalar-unrolled one of :mod:`controllers.riccati_unrolled` for
    the sizes of softarm's joints (2 x 1 Baxter, 4 x 2 pneumatic), else the
    looped one compiled with the sizes as constants."""
    from controllers.riccati_unrolled import KERNELS  # generated from this module's looped kernel

    key = (int(nx), int(nu))
    if key not in _RICCATI:
        _RICCATI[key] = KERNELS.get(key) or looped_riccati_kernel(*key)
    return _RICCATI[key]


def looped_riccati_kernel(nx: int, nu: int):
    """The Riccati recursion with loops over the model's sizes (constants of the
    compiled code): the reference :mod:`controllers.riccati_unrolled` is written
    from, and the kernel of the sizes it has no unrolled version for."""
    return _make_riccati(int(nx), int(nu))


def lq_unconstrained(
    a: np.ndarray, bm: np.ndarray, w: np.ndarray, x0: np.ndarray, x_ref: np.ndarray, u_prev: np.ndarray,
    state_w: np.ndarray, rate_w: np.ndarray, target_w: np.ndarray, u_target: np.ndarray, horizon: int,
    lb: np.ndarray, ub: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The unconstrained minimizer of the condensed cost by a Riccati recursion,
    and whether it lies within lb..ub (see :func:`riccati_kernel`'s kernels).

    The minimizer of :func:`condense`'s 0.5 U'HU + f'U, in O(T (nx + nu)^3)
    instead of the O((T nu)^3) of factoring H: the state is augmented with the
    previous input, z_k = [x_k, u_{k-1}], so the rate term is a stage cost;
    V_k(z) = z'P z + 2 p'z, u_k = K_k z_k + k_k. A Quu that is not positive
    definite gives ``inside = False`` (the QP solver then decides).
    Shapes: a (b, nx, nx), bm (b, nx, nu), ...; returns plans (b, T nu), inside (b,).
    """
    b, nx, nu = bm.shape
    plans = np.zeros((b, horizon * nu))
    inside = np.zeros(b, np.bool_)
    riccati_kernel(nx, nu)(a, bm, w, x0, x_ref, u_prev, state_w, rate_w, target_w, u_target, horizon, lb, ub,
                           plans, inside)
    return plans, inside


def _make_riccati(nx: int, nu: int):
    nz = nx + nu

    @njit(cache=True)
    def riccati(
        a, bm, w, x0, x_ref, u_prev, state_w, rate_w, target_w, u_target, horizon, lb, ub, plans, inside,
    ):
        """Riccati recursion of :func:`lq_unconstrained` into ``plans`` (b, T nu) and ``inside`` (b,)."""
        b = bm.shape[0]
        t = horizon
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
            inside[i] = False
            plans[i] = 0.0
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
                for r in range(nx):  # (rows of P F past nx are not needed)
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

    return riccati


@njit(cache=True)
def primal_active_set(x: np.ndarray, lb: np.ndarray, ub: np.ndarray, sense: np.ndarray) -> None:
    """DAQP's working set from a primal guess (its ``daqp_primal_init_active``):
    a bound within 1e-9 of x is active, the upper one first (sense 1: active
    at the upper bound, 3: active at the lower)."""
    for i in range(x.shape[0]):
        if abs(x[i] - ub[i]) < 1e-9:
            sense[i] = 1
        elif abs(x[i] - lb[i]) < 1e-9:
            sense[i] = 3
        else:
            sense[i] = 0
