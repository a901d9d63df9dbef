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

from controllers.mpc import LinearizedMPC

__all__ = ["RecedingLQR"]


class RecedingLQR(LinearizedMPC):
    """CT-MPC's cost minimized without the input bounds, its first input clipped.

    Args: as :class:`~controllers.mpc.LinearizedMPC` (the method is always ``"ct"``; no QP
    solver is ever called).
    """

    def __init__(self, model, dt_s: float, horizon: int, weights=None, joints=None) -> None:
        super().__init__(model, "ct", dt_s, horizon, weights, joints, shortcut=True)

    def plan(self, problem) -> None:
        """Every problem's LQ plan, bounds or not (``plan.unconstrained`` of the output says
        where they would not have bound); no solver is called."""
        self.solver.shortcut(problem)  # the unconstrained minimizer of every problem
        problem.ok[:] = True  # each problem is solved: the LQ problem has no bounds to fail on
