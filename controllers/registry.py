"""Controllers by name: what experiments, the bench and the console build.

The names, and what each is, are :mod:`controllers.catalog`'s: the MPCs on the three
linearizations, ``integrator``, ``nl-ctl``, the adaptive ``mrac-mpc``, ``mrac-direct`` and
``composite-mpc`` on CT-MPC (:mod:`controllers.adaptive`), and CT-MPC with the Grub's inertia
estimated online, ``ls-mpc``, ``rls-mpc``, ``mhe-mpc`` (:mod:`controllers.inertia`). This
module builds them. Every controller offers ``reset(u_applied)``,
``step(x, q_goal_rad) -> ControlOutput``, ``set_weights(weights)``, a
``failures`` count and its nominal ``model``.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from controllers.adaptive import AdaptiveGains, AdaptiveMPC
from controllers.catalog import ADAPTIVE_NAMES, CONTROLLER_NAMES, ESTIMATOR_NAMES
from controllers.gains import MPCWeights
from controllers.inertia import EstimatingMPC, LeastSquares, MovingHorizon, RecursiveLeastSquares
from controllers.integrator import IntegratorGains, IntegratorMPC
from controllers.lqr import RecedingLQR
from controllers.mpc import LinearizedMPC
from controllers.nl_ctl import NonlinearMPC
from plant.model import ArmModel

__all__ = ["CONTROLLER_NAMES", "make_controller"]

_MPC_METHOD = {"ts-mpc": "ts", "fs-mpc": "fs", "ct-mpc": "ct"}
_NL_CTL_OPTIONS = ("max_iterations", "substeps", "tolerance")
_ESTIMATOR_OPTIONS = {
    "ls-mpc": (LeastSquares, ("min_excitation",)),
    "rls-mpc": (RecursiveLeastSquares, ("forgetting", "rho0")),
    "mhe-mpc": (MovingHorizon, ("horizon", "alpha", "beta")),
}
_SCALAR_ADAPTIVE = ("gamma", "sigma", "alpha_ref")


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
    adaptive_gains: AdaptiveGains | None = None,
    regressor: Sequence[Sequence[str]] | None = None,
    regression_model: ArmModel | None = None,
):
    """The controller ``name`` for the nominal ``model`` (see the module docstring).

    ``options`` holds controller-specific settings: for ``integrator``,
    ``ki_1_s`` and ``max_shift_deg``; for ``nl-ctl``, ``max_iterations``,
    ``substeps`` and ``tolerance`` (see :class:`NonlinearMPC`); for the
    adaptive controllers, scalar ``gamma``, ``sigma``, ``alpha_ref``
    (broadcast to every link and element) and ``deadband_deg``,
    ``forgetting``, ``covariance``, or the full ``adaptive_gains`` and the
    ``regressor`` layout; for the estimators, ``initial_kg_m2`` and the
    estimator's own (``forgetting``, ``rho0``; ``horizon``, ``alpha``,
    ``beta``; ``min_excitation``), and ``regression_model`` (whose gravity
    forms Eq 4.1's right-hand side).
    """
    options = dict(options or {})
    if name in ADAPTIVE_NAMES:
        return _adaptive(name, model, dt_s, horizon, weights, joints, backend, options, adaptive_gains, regressor)
    if name in ESTIMATOR_NAMES:
        cls, known = _ESTIMATOR_OPTIONS[name]
        unknown = set(options) - set(known) - {"initial_kg_m2"}
        if unknown:
            raise ValueError(f"{name} options are {sorted(known + ('initial_kg_m2',))}, got {sorted(unknown)}")
        mpc = LinearizedMPC(model, "ct", dt_s, horizon, weights, joints, backend)
        initial = float(options.pop("initial_kg_m2", float(mpc.model.mass_matrix(np.zeros(model.n_joints))[0, 0])))
        if "horizon" in options:
            options["horizon"] = int(options["horizon"])
        return EstimatingMPC(mpc, cls(initial, **options), dt_s, regression_model)
    if name in _MPC_METHOD:
        if options:
            raise ValueError(f"{name} takes no options, got {sorted(options)}")
        return LinearizedMPC(model, _MPC_METHOD[name], dt_s, horizon, weights, joints, backend)
    if name == "lqr":
        if options:
            raise ValueError(f"lqr takes no options, got {sorted(options)}")
        return RecedingLQR(model, dt_s, horizon, weights, joints)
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


def _adaptive(name, model, dt_s, horizon, weights, joints, backend, options, gains, regressor) -> AdaptiveMPC:
    known = set(_SCALAR_ADAPTIVE) | (set(AdaptiveGains.model_fields) - {"gamma", "sigma", "alpha_ref"})
    unknown = set(options) - known
    if unknown:
        raise ValueError(f"{name} options are {sorted(known)}, got {sorted(unknown)}")
    mpc = LinearizedMPC(model, "ct", dt_s, horizon, weights, joints, backend)
    ctl = AdaptiveMPC(mpc, name, regressor, gains)
    if options:
        base = ctl.gains.model_dump()
        layout = ctl.regressor.layout
        for key, value in options.items():
            if key in ("gamma", "sigma"):
                base[key] = tuple(tuple(float(value) for _ in link) for link in layout)
            elif key == "alpha_ref":
                base[key] = tuple(float(value) for _ in layout)
            else:
                base[key] = float(value)
        ctl.set_gains(AdaptiveGains(**base))
    return ctl
