"""A receding-horizon LQR baseline on the Coupling-Torque linearization.

:class:`RecedingLQR` is CT-MPC without its constraints: each tick it linearizes and
discretizes exactly as CT-MPC does (thesis Sec 3.2, Eq 3.21-3.38), builds the same cost over
the same horizon (Eq 3.39 for Baxter, Eq 3.40-3.41 for the pneumatic arms), and takes that
cost's minimizer with the input bounds left out: the finite-horizon LQ optimum, which the
Riccati recursion of :class:`controllers.condensed.CondensedMPC` gives in closed form. The
first input is clipped to the actuator limits, as any command is. Where the bounds do not
bind the two controllers agree to the last digit; where they bind, the difference is what
the MPC's constraint handling is worth.
"""

from __future__ import annotations

import numpy as np

from controllers import linearization as lin
from controllers.mpc import ControlOutput, LinearizedMPC

__all__ = ["RecedingLQR"]


class RecedingLQR(LinearizedMPC):
    """CT-MPC's cost minimized without the input bounds, its first input clipped.

    Args: as :class:`~controllers.mpc.LinearizedMPC` (the method is always ``"ct"``; no QP
    solver is ever called).
    """

    def __init__(self, model, dt_s: float, horizon: int, weights=None, joints=None) -> None:
        super().__init__(model, "ct", dt_s, horizon, weights, joints, shortcut=True)

    def step(
        self,
        x: np.ndarray,
        q_goal_rad: np.ndarray,
        accel_offset: np.ndarray | None = None,
        linear: lin.LinearModel | None = None,
        u_target: np.ndarray | None = None,
    ) -> ControlOutput:
        """One tick (the arguments of :meth:`LinearizedMPC.step`): the LQ plan of every joint's
        problem, bounds or not; ``plan.unconstrained`` says where they would not have bound."""
        x, u, q_goal = self.tick_inputs(x, q_goal_rad)
        linear = linear or self.continuous_model(x, u)
        model, nominal = self.discretize(x, u, linear, accel_offset)
        problem = self.problem(model, x, u, q_goal, u_target)
        self.solver.shortcut(problem)  # the unconstrained minimizer of every problem
        problem.ok[:] = True  # each problem is solved: the LQ problem has no bounds to fail on
        return self.finish(problem, model, nominal)
