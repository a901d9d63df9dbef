"""Writes :mod:`controllers.riccati_unrolled`: the Riccati recursion, scalar-unrolled.

The recursion of :func:`controllers.kernels.lq_unconstrained` (the unconstrained
plan of the condensed cost, Eq 3.39-3.41, with the state augmented by the
previous input) spends its time in loops over two to six elements. For the
joint models softarm has (Baxter's 2 states x 1 input, the pneumatic joints' 4
x 2) this module unrolls every one of them into straight-line code on scalars,
which the compiler keeps in registers: the same operations in the same order
as the looped kernel, minus the products with structural zeros of the
augmented system (F = [[A, 0], [0, 0]], G = [[B], [I]], the rate term) and
the lower triangles of the symmetric A'PA and P (copied from the upper ones),
so the plans are those of the looped kernel to rounding (tested). Regenerate after
changing the algorithm (a test checks the file is current)::

    .venv/bin/python -m controllers.riccati_codegen
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["SIZES", "generate", "main"]

SIZES = ((2, 1), (4, 2))
"""(states, inputs) per joint model: Baxter's joints (Eq 3.24-3.25), the pneumatic ones (Eq 3.32-3.33)."""

_TARGET = Path(__file__).with_name("riccati_unrolled.py")


class _Code:
    """Straight-line code being written; a value is a variable name or "0" (a structural zero)."""

    def __init__(self, indent: str) -> None:
        self.lines: list[str] = []
        self.indent = indent

    def emit(self, text: str) -> None:
        self.lines.append(self.indent + text)

    def sum_into(self, name: str, start: str, terms: list[tuple[str, str]], sign: str = "+") -> str:
        """name = start (+ or -) a*b for each term, in order, skipping structural zeros;
        returns the value ("0" when nothing is left)."""
        parts = [] if start == "0" else [start]
        for a, b in terms:
            if a == "0" or b == "0":
                continue
            parts.append(f"{a} * {b}")
        if not parts:
            return "0"
        expr = parts[0] if start != "0" or sign == "+" else f"-({parts[0]})"
        rest = parts[1:]
        if start == "0" and sign == "-":
            expr = f"-({parts[0]})"
        for p in rest:
            expr = f"({expr}) {sign} {p}"
        self.emit(f"{name} = {expr}")
        return name


def _riccati_source(nx: int, nu: int) -> str:
    nz = nx + nu
    c = _Code(" " * 12)
    a = [[f"a{r}{k}" for k in range(nx)] for r in range(nx)]
    b = [[f"b{r}{k}" for k in range(nu)] for r in range(nx)]
    w = [f"w{r}" for r in range(nx)]
    for r in range(nx):
        c.emit(", ".join(a[r] + b[r] + [w[r]]) + " = " + ", ".join(
            [f"A[i, {r}, {k}]" for k in range(nx)] + [f"Bm[i, {r}, {k}]" for k in range(nu)] + [f"w[i, {r}]"]))
    for r in range(nx):
        c.emit(f"sw{r}, xr{r} = state_w[i, {r}], x_ref[i, {r}]")
    for r in range(nu):
        c.emit(f"rw{r}, tw{r}, ut{r} = rate_w[i, {r}], target_w[i, {r}], u_target[i, {r}]")
    # V_T: P = diag(Q), p = -Q x_ref (on the state part)
    p_mat = [["0"] * nz for _ in range(nz)]
    p_vec = ["0"] * nz
    for r in range(nx):
        c.emit(f"P{r}{r} = sw{r}")
        c.emit(f"p{r} = -sw{r} * xr{r}")
        p_mat[r][r], p_vec[r] = f"P{r}{r}", f"p{r}"
    # after the first step every entry of P and p is a variable
    full_p = [[f"P{r}{k}" for k in range(nz)] for r in range(nz)]
    full_v = [f"p{r}" for r in range(nz)]
    for r in range(nz):
        for k in range(nz):
            if p_mat[r][k] == "0":
                c.emit(f"P{r}{k} = 0.0")
        if p_vec[r] == "0":
            c.emit(f"p{r} = 0.0")
    c.emit("ok = True")
    c.emit("for k in range(t - 1, -1, -1):")
    c.indent += "    "
    pm, pv = full_p, full_v
    ph = [c.sum_into(f"ph{r}", pv[r], [(pm[r][k], w[k]) for k in range(nx)]) for r in range(nz)]
    pg = [[c.sum_into(f"pg{r}{k}", pm[r][nx + k], [(pm[r][m], b[m][k]) for m in range(nx)]) for k in range(nu)]
          for r in range(nz)]
    quu = [["0"] * nu for _ in range(nu)]
    qu = ["0"] * nu
    for r in range(nu):
        for k in range(nu):
            quu[r][k] = c.sum_into(f"quu{r}{k}", pg[nx + r][k], [(b[m][r], pg[m][k]) for m in range(nx)])
        c.emit(f"quu{r}{r} = quu{r}{r} + (rw{r} + tw{r})")
        quu[r][r] = f"quu{r}{r}"
        c.emit(f"qu{r} = {ph[nx + r]} - tw{r} * ut{r}")
        qu[r] = c.sum_into(f"qu{r}", f"qu{r}", [(b[m][r], ph[m]) for m in range(nx)])
    qzu = [["0"] * nu for _ in range(nz)]
    for r in range(nx):
        for k in range(nu):
            qzu[r][k] = c.sum_into(f"qzu{r}{k}", "0", [(a[m][r], pg[m][k]) for m in range(nx)])
    for r in range(nu):
        qzu[nx + r][r] = f"(-rw{r})"
    qz = ["0"] * nz
    for r in range(nx):
        qz[r] = c.sum_into(f"qz{r}", "0", [(a[m][r], ph[m]) for m in range(nx)])
        c.emit(f"if k >= 1:")
        c.emit(f"    qz{r} = {qz[r]} - sw{r} * xr{r}" if qz[r] != "0" else f"    qz{r} = -(sw{r} * xr{r})")
        if qz[r] == "0":
            c.emit("else:")
            c.emit(f"    qz{r} = 0.0")
        qz[r] = f"qz{r}"
    pf = [[c.sum_into(f"pf{r}{k}", "0", [(pm[r][m], a[m][k]) for m in range(nx)]) for k in range(nx)]
          for r in range(nx)]
    qzz = [["0"] * nz for _ in range(nz)]
    for r in range(nx):
        for k in range(nx):
            if k < r:  # A' P A is symmetric: the lower triangle is the upper one
                qzz[r][k] = qzz[k][r]
                continue
            qzz[r][k] = c.sum_into(f"qzz{r}{k}", "0", [(a[m][r], pf[m][k]) for m in range(nx)])
        c.emit("if k >= 1:")
        c.emit(f"    qzz{r}{r} = {qzz[r][r]} + sw{r}")
        qzz[r][r] = f"qzz{r}{r}"
    for r in range(nu):
        qzz[nx + r][nx + r] = f"rw{r}"
    # Cholesky of Quu (nu x nu)
    low = [["0"] * nu for _ in range(nu)]
    for r in range(nu):
        for k in range(r + 1):
            acc = c.sum_into(f"acc", quu[r][k], [(low[r][m], low[k][m]) for m in range(k)], sign="-")
            if r == k:
                c.emit(f"if not {acc} > 0.0:")
                c.emit("    ok = False")
                c.emit("    break")
                c.emit(f"l{r}{r} = np.sqrt({acc})")
            else:
                c.emit(f"l{r}{k} = {acc} / l{k}{k}")
            low[r][k] = f"l{r}{k}"
    # gains: solve L L' X = -[Qzu', qu]
    for col in range(nz + 1):
        rhs = [f"(-{qzu[col][r]})" if col < nz and qzu[col][r] != "0" else ("0" if col < nz else f"(-{qu[r]})")
               for r in range(nu)]
        y = ["0"] * nu
        for r in range(nu):
            val = c.sum_into(f"y{r}", rhs[r], [(low[r][m], y[m]) for m in range(r)], sign="-")
            if val == "0":
                y[r] = "0"
            else:
                c.emit(f"y{r} = {val} / l{r}{r}")
                y[r] = f"y{r}"
        for r in range(nu - 1, -1, -1):
            val = c.sum_into(f"y{r}", y[r], [(low[m][r], y[m]) for m in range(r + 1, nu)], sign="-")
            if val == "0":
                y[r] = "0"
            else:
                c.emit(f"y{r} = {val} / l{r}{r}")
                y[r] = f"y{r}"
        for r in range(nu):
            target = f"gain[k, {r}, {col}]" if col < nz else f"ff[k, {r}]"
            c.emit(f"{target} = {y[r] if y[r] != '0' else '0.0'}")
            c.emit(f"g{r}_{col} = {target}")
    gain = [[f"g{r}_{col}" for col in range(nz)] for r in range(nu)]
    ffv = [f"g{r}_{nz}" for r in range(nu)]
    # P = Qzz + Qzu K, p = qz + Qzu k
    for r in range(nz):
        for k in range(nz):
            if k < r:  # P is symmetric: the lower triangle is the upper one
                c.emit(f"P{r}{k} = P{k}{r}")
                continue
            val = c.sum_into(f"P{r}{k}", qzz[r][k], [(qzu[r][m], gain[m][k]) for m in range(nu)])
            if val == "0":
                c.emit(f"P{r}{k} = 0.0")
        val = c.sum_into(f"p{r}", qz[r], [(qzu[r][m], ffv[m]) for m in range(nu)])
        if val == "0":
            c.emit(f"p{r} = 0.0")
    c.indent = c.indent[:-4]
    # forward pass from z_0 = [x0, u_prev]
    c.emit("if not ok:")
    c.emit("    continue")
    for r in range(nx):
        c.emit(f"z{r} = x0[i, {r}]")
    for r in range(nu):
        c.emit(f"z{nx + r} = u_prev[i, {r}]")
    c.emit("feasible = True")
    c.emit("for k in range(t):")
    c.indent += "    "
    for r in range(nu):
        c.emit(f"u{r} = ff[k, {r}]" + "".join(f" + gain[k, {r}, {col}] * z{col}" for col in range(nz)))
        c.emit(f"plans[i, k * {nu} + {r}] = u{r}")
        c.emit(f"if not (u{r} >= lb[i, k * {nu} + {r}] - 1e-9 and u{r} <= ub[i, k * {nu} + {r}] + 1e-9):")
        c.emit("    feasible = False")
    for r in range(nx):
        c.emit(f"xn{r} = w{r}" + "".join(f" + a{r}{k} * z{k}" for k in range(nx))
               + "".join(f" + b{r}{k} * u{k}" for k in range(nu)))
    c.emit(", ".join(f"z{r}" for r in range(nz)) + " = "
           + ", ".join([f"xn{r}" for r in range(nx)] + [f"u{r}" for r in range(nu)]))
    c.indent = c.indent[:-4]
    c.emit("inside[i] = feasible")
    body = "\n".join(c.lines)
    return f'''

@njit(cache=True)
def riccati_{nx}x{nu}(A, Bm, w, x0, x_ref, u_prev, state_w, rate_w, target_w, u_target, t, lb, ub, plans, inside):
    """The Riccati recursion for {nx}-state, {nu}-input problems, unrolled (see the module docstring)."""
    gain = np.empty((t, {nu}, {nz}))
    ff = np.empty((t, {nu}))
    for i in range(Bm.shape[0]):
        inside[i] = False
        plans[i] = 0.0
        if True:
{body}
'''


def generate() -> str:
    """The text of :mod:`controllers.riccati_unrolled`."""
    head = '''"""The Riccati recursion of :func:`controllers.kernels.lq_unconstrained`, scalar-unrolled.

GENERATED by :mod:`controllers.riccati_codegen` (``python -m controllers.riccati_codegen``);
do not edit. One kernel per joint-model size in ``KERNELS``; each takes the arguments
of the looped kernel and writes ``plans`` and ``inside`` the same way.
"""

import numpy as np
from numba import njit
'''
    kernels = "".join(_riccati_source(nx, nu) for nx, nu in SIZES)
    table = "\n\nKERNELS = {" + ", ".join(f"({nx}, {nu}): riccati_{nx}x{nu}" for nx, nu in SIZES) + "}\n"
    return head + kernels + table


def main() -> None:
    _TARGET.write_text(generate())
    print(f"wrote {_TARGET}")


if __name__ == "__main__":
    main()
