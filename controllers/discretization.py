"""Exact discretization of affine models by the matrix exponential (Eq 3.18).

``xdot = A x + B u + c`` with u and c held over a step of ``dt`` becomes
``x+ = A_d x + B_d u + w`` with, from one augmented exponential,

    expm(dt [[A, B, c], [0, 0, 0]]) = [[A_d, B_d, w], [0, I, 0], [0, 0, 1]].

Everything works on stacks of models (leading batch axes), so the
Coupling-Torque method discretizes all its per-joint models in one call. A
single model (the control loop's case) takes the structured exponential of
:func:`controllers.kernels.affine_exponential`, which computes only the top
rows [A_d, B_d, w] (the rows below are [0, I, 0], [0, 0, 1] at every power):
the same scaling and squaring and the same Taylor polynomial, in a third of
the arithmetic of the full augmented matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.kernels import c2d_affine, expm_stack

__all__ = ["AffineModel", "c2d", "expm"]


@dataclass(frozen=True)
class AffineModel:
    """A discrete affine model ``x+ = A x + B u + w`` (or a stack of them).

    Shapes: A (..., nx, nx), B (..., nx, nu), w (..., nx).
    """

    A: np.ndarray
    B: np.ndarray
    w: np.ndarray

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x+ for x (..., nx) and u (..., nu)."""
        return (self.A @ x[..., None])[..., 0] + (self.B @ u[..., None])[..., 0] + self.w


def expm(x: np.ndarray) -> np.ndarray:
    """Matrix exponential of a square matrix or a stack of them (..., m, m).

    Scaling and squaring with a degree-10 Taylor polynomial, compiled
    (:func:`controllers.kernels.expm_stack`); as accurate as
    ``scipy.linalg.expm`` on these matrices (tested) and much faster on the
    small ones MPC makes.
    """
    x = np.asarray(x, dtype=float)
    stack = np.ascontiguousarray(x.reshape((-1,) + x.shape[-2:]))
    return expm_stack(stack).reshape(x.shape)


def c2d(a: np.ndarray, b: np.ndarray, c: np.ndarray, dt_s: float) -> AffineModel:
    """Discretize ``xdot = A x + B u + c`` exactly for a zero-order hold of ``dt_s``.

    Shapes: a (..., nx, nx), b (..., nx, nu), c (..., nx); batch axes broadcast.
    """
    if a.ndim == 2 and b.ndim == 2 and c.ndim == 1:  # the control loop's case, compiled end to end
        ad, bd, w = c2d_affine(np.ascontiguousarray(a, float), np.ascontiguousarray(b, float),
                               np.ascontiguousarray(c, float), float(dt_s))
        return AffineModel(ad, bd, w)
    nx, nu = a.shape[-1], b.shape[-1]
    batch = np.broadcast_shapes(a.shape[:-2], b.shape[:-2], c.shape[:-1])
    aug = np.zeros(batch + (nx + nu + 1, nx + nu + 1))
    aug[..., :nx, :nx] = a * dt_s
    aug[..., :nx, nx : nx + nu] = b * dt_s
    aug[..., :nx, -1] = c * dt_s
    e = expm(aug)
    return AffineModel(A=e[..., :nx, :nx], B=e[..., :nx, nx : nx + nu], w=e[..., :nx, -1])
