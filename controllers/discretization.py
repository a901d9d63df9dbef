"""Exact discretization of affine models by the matrix exponential (Eq 3.18).

``xdot = A x + B u + c`` with u and c held over a step of ``dt`` becomes
``x+ = A_d x + B_d u + w`` with, from one augmented exponential,

    expm(dt [[A, B, c], [0, 0, 0]]) = [[A_d, B_d, w], [0, I, 0], [0, 0, 1]].

Everything works on stacks of models (leading batch axes), so the
Coupling-Torque method discretizes all its per-joint models in one call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["AffineModel", "c2d", "expm"]

_TAYLOR_DEGREE = 10  # with ||X|| <= 1/2 after scaling: truncation below 2e-11 relative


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
    """Matrix exponential of a stack of square matrices (..., m, m).

    Scaling and squaring with a degree-10 Taylor polynomial (Horner form) in
    batched matmuls: for the small matrices of MPC this is several times
    faster than ``scipy.linalg.expm`` on a stack, and as accurate (tested).
    """
    x = np.asarray(x, dtype=float)
    norm = np.abs(x).sum(axis=-1).max() if x.size else 0.0  # max row sum >= spectral radius
    squarings = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    xs = x / (2.0**squarings)
    eye = np.broadcast_to(np.eye(x.shape[-1]), x.shape)
    result = eye + xs / _TAYLOR_DEGREE
    for k in range(_TAYLOR_DEGREE - 1, 0, -1):
        result = eye + (xs @ result) / k
    for _ in range(squarings):
        result = result @ result
    return result


def c2d(a: np.ndarray, b: np.ndarray, c: np.ndarray, dt_s: float) -> AffineModel:
    """Discretize ``xdot = A x + B u + c`` exactly for a zero-order hold of ``dt_s``.

    Shapes: a (..., nx, nx), b (..., nx, nu), c (..., nx); batch axes broadcast.
    """
    nx, nu = a.shape[-1], b.shape[-1]
    batch = np.broadcast_shapes(a.shape[:-2], b.shape[:-2], c.shape[:-1])
    aug = np.zeros(batch + (nx + nu + 1, nx + nu + 1))
    aug[..., :nx, :nx] = a * dt_s
    aug[..., :nx, nx : nx + nu] = b * dt_s
    aug[..., :nx, -1] = c * dt_s
    e = expm(aug)
    return AffineModel(A=e[..., :nx, :nx], B=e[..., :nx, nx : nx + nu], w=e[..., :nx, -1])
