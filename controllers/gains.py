"""Gains of the MPC controllers: one schema for validation, docs and sliders.

Each gain is a per-joint tuple of finite, non-negative floats with a slider
range in its JSON schema (``json_schema_extra``: ``slider_min``,
``slider_max``, ``slider_step``); pydantic validates every element, strictly,
so a NaN, infinite or negative weight, a boolean or a string ("10") is refused
with a message that names the field and the joint (an integer is a number). The console's REST API, its OpenAPI document and the viser
sliders all read these classes.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from plant.impedance import ImpedanceArm
from plant.model import ArmModel

__all__ = [
    "ImpedanceMPCWeights",
    "PressureMPCWeights",
    "MPCWeights",
    "default_weights",
    "weight_set",
    "weight_tables",
    "BAXTER_TABLE_3_1",
    "WEIGHT_SETS",
    "TUNED_WEIGHTS",
]

Weight = Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)]
"""A weight: a finite number >= 0; strict, so that ``True`` is not 1 nor ``"1"`` one (the same
rule as the console's request numbers, :data:`console.api_common.StrictNumber`)."""


def _slider(lo: float, hi: float, step: float) -> dict:
    return {"slider_min": lo, "slider_max": hi, "slider_step": step}


class _PerJoint(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    @model_validator(mode="after")
    def _same_length(self) -> "_PerJoint":
        lengths = {name: len(v) for name, v in self if isinstance(v, tuple)}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"every gain needs one value per joint; got lengths {lengths}")
        return self

    @property
    def n_joints(self) -> int:
        return len(next(v for _, v in self if isinstance(v, tuple)))

    def array(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name), dtype=float)


class ImpedanceMPCWeights(_PerJoint):
    """Weights of the Baxter MPC cost, Eq 3.39, per joint (q in rad, q_des in rad)."""

    alpha: tuple[Weight, ...] = Field(description="tracking weight on (q_goal - q)^2", json_schema_extra=_slider(0, 50, 0.01))
    beta: tuple[Weight, ...] = Field(description="velocity weight on qd^2", json_schema_extra=_slider(0, 1, 0.0001))
    gamma: tuple[Weight, ...] = Field(
        description="input-rate weight on (q_des,k+1 - q_des,k)^2", json_schema_extra=_slider(0, 2000, 0.01)
    )


class PressureMPCWeights(_PerJoint):
    """Weights of the pneumatic MPC cost, Eq 3.40, per joint (q in rad, pressures in kPa)."""

    alpha: tuple[Weight, ...] = Field(description="tracking weight on (q_goal - q)^2", json_schema_extra=_slider(0, 100, 0.01))
    beta: tuple[Weight, ...] = Field(
        description="input-rate weight on (p_des,k+1 - p_des,k)^2, both chambers", json_schema_extra=_slider(0, 10, 0.001)
    )
    gamma: tuple[Weight, ...] = Field(
        description="stiffness weight on (p_des,k - p_target)^2, both chambers", json_schema_extra=_slider(0, 5e-4, 1e-8)
    )
    p_target_kpa: tuple[Weight, ...] = Field(
        description="pressure the stiffness term pulls both chambers towards", json_schema_extra=_slider(0, 137.9, 0.5)
    )


MPCWeights = ImpedanceMPCWeights | PressureMPCWeights

# Thesis Table 3.1: CT-MPC weights for the physical Baxter, joints 1-7.
BAXTER_TABLE_3_1 = {
    "alpha": (3.0, 10.0, 10.0, 5.0, 10.0, 5.0, 5.0),
    "beta": (0.02, 0.1, 0.08, 0.05, 0.08, 0.05, 0.01),
    "gamma": (150.0, 700.0, 100.0, 400.0, 100.0, 100.0, 300.0),
}


def default_weights(model: ArmModel, joints: tuple[int, ...] | None = None) -> MPCWeights:
    """The thesis's weights for ``model``'s joints (0-based indices, default all).

    Baxter: Table 3.1. Pneumatic arms: alpha = 10, beta = 0.7, gamma = 5e-5
    for every link (Sec 3.4.2); p_target is the plant's rest pressure
    (assumed: the thesis gives no value).
    """
    joints = tuple(range(model.n_joints)) if joints is None else tuple(joints)
    if isinstance(model, ImpedanceArm):
        return ImpedanceMPCWeights(**{k: tuple(v[j] for j in joints) for k, v in BAXTER_TABLE_3_1.items()})
    n = len(joints)
    return PressureMPCWeights(
        alpha=(10.0,) * n, beta=(0.7,) * n, gamma=(5e-5,) * n, p_target_kpa=(model.params.rest_pressure_kpa,) * n
    )


WEIGHT_SETS = ("thesis", "tuned")
"""The named weight sets of every plant. ``thesis``: the thesis's weights
(:func:`default_weights`), what the experiments reproduce. ``tuned``: found by
``softarm tune`` on the plant's ``<plant>-goal`` experiment (its space file in
``console/tuning/spaces/`` says how; :data:`TUNED_WEIGHTS`), what the console starts on,
because it reaches the goal: on the simulated plants the thesis's weights leave King
Louie's links 2-8 deg short of 20 deg steps (the stiffness term, Eq 3.40, pulls both
chambers towards p_target), and Baxter's light wrist joints ringing, its end effector
38 cm from the goal pose after 8 s (``softarm experiment <plant>-goal`` runs both sets)."""

TUNED_WEIGHTS: dict[str, dict[str, tuple[float, ...]]] = {
    # each from `softarm tune <plant>-goal --space console/tuning/spaces/<plant>-goal.toml` (the
    # command, its trial count and seed are at the top of the space file), rounded to the
    # sliders' steps, so that the GUI shows what runs
    "baxter": {  # trial 46 of 120
        "alpha": (15.89, 1.65, 25.87, 2.61, 1.38, 43.9, 8.8),
        "beta": (0.3763, 0.0217, 0.1012, 0.1256, 0.0558, 0.063, 0.0293),
        "gamma": (528.2, 868.2, 1.49, 8.71, 6.18, 19.8, 0.23),
    },
    "grub": {"alpha": (65.33,), "beta": (2.633,), "gamma": (8.2e-07,)},  # trial 22 of 60
    "king-louie": {  # trial 114 of 120
        "alpha": (22.29, 2.97, 2.01, 3.38),
        "beta": (0.28, 0.084, 0.086, 0.188),
        "gamma": (2.7e-07,) * 4,
    },
}
"""The ``tuned`` weights, per plant name, every joint (the gains absent here are the thesis's)."""


def weight_set(model: ArmModel, name: str, joints: tuple[int, ...] | None = None) -> MPCWeights:
    """The weight set ``name`` (one of :data:`WEIGHT_SETS`) for ``model``'s joints (0-based
    indices, default all): the thesis's weights with the tuned ones of the plant on top.

    Raises ValueError for an unknown set."""
    if name not in WEIGHT_SETS:
        raise ValueError(f"unknown weight set {name!r}; the sets are {', '.join(WEIGHT_SETS)}")
    weights = default_weights(model, joints)
    if name == "thesis":
        return weights
    joints = tuple(range(model.n_joints)) if joints is None else tuple(joints)
    tuned = {key: tuple(values[j] for j in joints) for key, values in TUNED_WEIGHTS.get(model.name, {}).items()}
    return type(weights)(**{**weights.model_dump(), **tuned})


def weight_tables(
    model: ArmModel, weights: MPCWeights, n_controlled: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cost's weights laid out per controlled joint and per state / input.

    Returns (state_w (n, states per joint), rate_w (n, inputs per joint),
    target_w (n, inputs per joint), u_target (n, inputs per joint)):

    - Baxter, Eq 3.39 (x_i = [qd, q], u_i = q_des): beta on qd, alpha on q,
      gamma on the rate of q_des, no input target.
    - Pneumatic arms, Eq 3.40 (x_i = [qd, q, p+, p-], u_i = [p_des+, p_des-]):
      alpha on q, beta on the rate of both desired pressures, gamma pulling both
      towards p_target.

    Raises TypeError for the other plant kind's weights and ValueError for
    weights of another number of joints.
    """
    expected = ImpedanceMPCWeights if isinstance(model, ImpedanceArm) else PressureMPCWeights
    if not isinstance(weights, expected):
        raise TypeError(f"{model.name} takes {expected.__name__}, got {type(weights).__name__}")
    if weights.n_joints != n_controlled:
        raise ValueError(f"weights for {weights.n_joints} joints; this controller has {n_controlled}")
    zeros = np.zeros(n_controlled)
    if isinstance(weights, ImpedanceMPCWeights):
        state_w = np.column_stack([weights.array("beta"), weights.array("alpha")])
        return state_w, weights.array("gamma")[:, None], zeros[:, None], zeros[:, None]
    state_w = np.column_stack([zeros, weights.array("alpha"), zeros, zeros])
    rate_w = np.column_stack([weights.array("beta")] * 2)
    target_w = np.column_stack([weights.array("gamma")] * 2)
    u_target = np.column_stack([weights.array("p_target_kpa")] * 2)
    return state_w, rate_w, target_w, u_target
