"""Controllers by name: what experiments, the bench and the console build.

Names are the contract of DESIGN.md: ``ts-mpc``, ``fs-mpc``, ``ct-mpc``,
``integrator``, ``nl-ctl`` (and, as they arrive, ``mrac-mpc``,
``mrac-direct``). Every controller offers ``reset(u_applied)``,
``step(x, q_goal_rad) -> ControlOutput``, ``set_weights(weights)`` and a
``failures`` count.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from controllers.gains import MPCWeights
from controllers.integrator import IntegratorGains, IntegratorMPC
from controllers.mpc import LinearizedMPC
from controllers.nl_ctl import NonlinearMPC
from plant.model import ArmModel

__all__ = ["CONTROLLER_NAMES", "make_controller"]

_MPC_METHOD = {"ts-mpc": "ts", "fs-mpc": "fs", "ct-mpc": "ct"}
CONTROLLER_NAMES: tuple[str, ...] = ("ts-mpc", "fs-mpc", "ct-mpc", "integrator", "nl-ctl")
_NL_CTL_OPTIONS = ("max_iterations", "substeps", "tolerance")


def make_controller(
    name: str,
    model: ArmModel,
    dt_s: float,
    horizon: int,
    *,
    weights: MPCWeights | None = None,
    joints: Sequence[int] | None = None,
    backend: str = "daqp",
    options: dict[str, Any] | None = None,
) -> LinearizedMPC | IntegratorMPC | NonlinearMPC:
    """The controller ``name`` for the nominal ``model`` (see the module docstring).

    ``options`` holds controller-specific settings: for ``integrator``,
    ``ki_1_s`` and ``max_shift_deg``; for ``nl-ctl``, ``max_iterations``,
    ``substeps`` and ``tolerance`` (see :class:`NonlinearMPC`).
    """
    options = dict(options or {})
    if name in _MPC_METHOD:
        if options:
            raise ValueError(f"{name} takes no options, got {sorted(options)}")
        return LinearizedMPC(model, _MPC_METHOD[name], dt_s, horizon, weights, joints, backend)
    if name == "integrator":
        known = {"ki_1_s", "max_shift_deg"}
        if set(options) - known:
            raise ValueError(f"integrator options are {sorted(known)}, got {sorted(options)}")
        gains = IntegratorGains(
            ki_1_s=options.get("ki_1_s", IntegratorGains.ki_1_s),
            max_shift_rad=np.deg2rad(options["max_shift_deg"]) if "max_shift_deg" in options else IntegratorGains.max_shift_rad,
        )
        return IntegratorMPC(LinearizedMPC(model, "ct", dt_s, horizon, weights, joints, backend), gains)
    if name == "nl-ctl":
        unknown = set(options) - set(_NL_CTL_OPTIONS)
        if unknown:
            raise ValueError(f"nl-ctl options are {list(_NL_CTL_OPTIONS)}, got {sorted(options)}")
        return NonlinearMPC(model, dt_s, horizon, weights, joints, backend, **options)
    raise ValueError(f"unknown controller {name!r}; known controllers: {', '.join(CONTROLLER_NAMES)}")
