"""Fixed-step integration of ``xdot = f(x, u)`` with the input held."""

from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["rk4_step"]

Dynamics = Callable[[np.ndarray, np.ndarray], np.ndarray]


def rk4_step(f: Dynamics, x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """One classical Runge-Kutta step of ``xdot = f(x, u)``, ``u`` held over the step.

    Local error O(dt^5); on a linear plant ``f = A x + B u`` it reproduces the
    matrix exponential's Taylor series through the dt^4 term.
    """
    k1 = f(x, u)
    k2 = f(x + (0.5 * dt_s) * k1, u)
    k3 = f(x + (0.5 * dt_s) * k2, u)
    k4 = f(x + dt_s * k3, u)
    return x + (dt_s / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
