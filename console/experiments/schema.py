"""The experiment file: a TOML document, validated before anything runs.

Every key is checked (unknown keys are errors that name the key), every
number is finite and a number (``true`` is not 1, ``"8"`` is not 8: the types are
strict, :data:`console.api_common.StrictNumber`), and ``--set dotted.key=value``
overrides are applied to the document before validation, so a typo in an override
fails as loudly as one in the file. There are at most :data:`MAX_OVERRIDES`
overrides of at most :data:`MAX_OVERRIDE_CHARS` characters each. See docs/experiments.md
("The file format and metrics.json") for the format.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from controllers.gains import WEIGHT_SETS
from plant.names import PLANT_NAMES

from console.api_common import StrictBool, StrictInt, StrictNumber, error_text

__all__ = [
    "Experiment",
    "ExperimentError",
    "load_experiment",
    "apply_overrides",
    "named_experiments",
    "NAMED_DIR",
    "MAX_OVERRIDES",
    "MAX_OVERRIDE_CHARS",
]

NAMED_DIR = Path(__file__).parent / "named"

MAX_OVERRIDES = 20
"""The most ``--set`` overrides one experiment takes (the CLI's and the API's ``set``)."""
MAX_OVERRIDE_CHARS = 200
"""The longest override, ``KEY=VALUE``, characters."""

Finite = StrictNumber
NonNegative = Annotated[StrictNumber, Field(ge=0.0)]
Positive = Annotated[StrictNumber, Field(gt=0.0)]
Count = Annotated[StrictInt, Field(ge=1)]


class ExperimentError(ValueError):
    """A malformed or unknown experiment, or a bad override: says which key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PlantSection(_Section):
    """The true (simulated) plant and how it differs from the nominal model."""

    name: Literal[PLANT_NAMES]
    payload_kg: NonNegative = 0.0
    payload_location: Literal["com", "end"] | None = None
    joints: tuple[str, ...] | None = None  # keep a sub-arm (URDF joint names)
    payload_schedule: tuple[tuple[NonNegative, NonNegative], ...] = ()  # (t_s, kg)
    mass_scale: Positive | tuple[Positive, ...] = 1.0
    inertia_scale: Positive | tuple[Positive, ...] = 1.0
    param_scale: dict[str, Positive] = {}
    q_noise_std_deg: NonNegative = 0.0
    qd_noise_std_deg_s: NonNegative = 0.0
    pressure_noise_std_kpa: NonNegative = 0.0
    sensor_latency_s: NonNegative = 0.0
    pressure_saturation_kpa: Positive | None = None
    valve_flow_limit_kpa_s: Positive | None = None
    initial_q_deg: tuple[Finite, ...] | None = None
    backend: Literal["reference", "compiled"] = "reference"  # the simulator (plant.simulator.make_simulated_plant)


class ControllerModelSection(_Section):
    """How every controller's nominal model differs from the truth (the same for all).

    mass_perturbation / inertia_perturbation: each link's factor is drawn
    uniformly from [1 - p, 1 + p] (seeded), then kept >= 0.05 so that M stays
    invertible (p = 1 is the thesis's "up to +-100%", Fig 3.4).
    """

    payload_kg: NonNegative = 0.0
    mass_perturbation: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0
    inertia_perturbation: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0
    param_scale: dict[str, Positive] = {}  # e.g. kd_nms_rad = 3.0 (Fig 3.5)


class GoalSection(_Section):
    """The goal script: steps or a sine on the listed links (numbered from 1).

    Steps alternate between the pose ``offset_deg`` (a scalar, or one value per
    joint of the plant) and ``offset + amplitude * direction`` (``direction``
    one factor per listed link, default 1), every ``hold_s`` from ``start_s``:
    a move between two poses when several links step at once (Fig 3.7).
    """

    kind: Literal["steps", "sine"] = "steps"
    links: tuple[Count, ...]
    amplitude_deg: Finite
    offset_deg: Finite | tuple[Finite, ...] = 0.0
    direction: tuple[Finite, ...] | None = None
    hold_s: Positive = 2.0  # steps: time between goal changes
    n_steps: Count = 4
    start_s: NonNegative = 0.0  # steps: time of the first goal change
    period_s: Positive = 10.0  # sine


class ControllerSection(_Section):
    """One controller to run; weights are per controlled link (a scalar is broadcast), on top
    of the named ``weight_set`` (``thesis``, the default, or the plant's ``tuned`` weights).

    Adaptive controllers (``mrac-mpc``, ``mrac-direct``, ``composite-mpc``)
    take scalar gains in ``options`` (``gamma``, ``sigma``, ``alpha_ref``,
    ...), or all of them per link and element in ``adaptive_gains`` (the
    fields of :class:`controllers.adaptive.AdaptiveGains`), and a regressor
    layout per controlled link in ``regressor`` (Eq 4.14 / 4.15 by default).
    ``model_inertia_kg_m2`` fixes the joint inertia of this controller's
    model (1-DoF plants, Table 4.1). The estimators (``ls-mpc``, ``rls-mpc``,
    ``mhe-mpc``) form Eq 4.1's right-hand side with the gravity of the
    ``regression`` model: ``nominal`` (the controller's model) or ``true``
    (the simulated arm's, payload included, as the thesis's simulation).
    """

    name: str
    label: str | None = None
    weight_set: Literal[WEIGHT_SETS] = "thesis"  # the base weights (controllers.gains.WEIGHT_SETS)
    weights: dict[str, Finite | tuple[Finite, ...]] = {}
    options: dict[str, Finite] = {}
    rate_hz: Positive | None = None
    horizon: Annotated[StrictInt, Field(ge=1, le=500)] | None = None
    tune: StrictBool = True  # take part in [tuning] when it is on
    adaptive_gains: dict[str, Any] | None = None
    regressor: tuple[tuple[str, ...], ...] | None = None
    model_inertia_kg_m2: Positive | None = None
    regression: Literal["nominal", "true"] = "nominal"

    @property
    def display(self) -> str:
        return self.label or self.name.upper()


class TuningSection(_Section):
    """Tune every controller with the same effort: the same ``trials`` candidate
    weight sets (log-uniform factors on alpha, beta and gamma of every link,
    drawn once from ``seed``) run on a shortened copy of the experiment; each
    controller's best (lowest mean of ``objective`` over the links) is then run
    in full as "<label> tuned". ``trials = 0`` turns tuning off."""

    trials: Annotated[StrictInt, Field(ge=0, le=200)] = 0
    factor_min: Positive = 0.1
    factor_max: Positive = 10.0
    duration_s: Positive | None = None  # default: the experiment's
    objective: Literal["rms_error_deg", "goal_error_deg", "settling_time_5pct_s"] = "rms_error_deg"
    seed: Annotated[StrictInt, Field(ge=0)] = 0


class AdaptationSection(_Section):
    """theta_{m=0} (Sec 4.2.3): before its run, every adaptive controller runs
    ``warmup_s`` on the arm without payload under the same goal script, its
    theta is saved next to the outputs (``theta-m0-<label>.json``) and the run
    starts from it; or every adaptive run starts from ``theta_file``."""

    warmup_s: NonNegative = 0.0
    theta_file: str | None = None


class ThesisRow(_Section):
    """A number the thesis reports, printed beside ours; ``controller`` is a
    run's label or, failing that, its controller name."""

    controller: str
    link: Count
    metric: str
    value: Finite
    payload_kg: NonNegative | None = None  # shown only when the experiment's payload is this
    goal: Literal["steps", "sine"] | None = None  # shown only for this goal kind


class ThesisSection(_Section):
    source: str = ""
    note: str = ""
    rows: tuple[ThesisRow, ...] = ()


class ModelAccuracySection(_Section):
    """Fig 3.2: open-loop predictions of each linearization from states of the nonlinear run."""

    methods: tuple[Literal["ts", "fs", "ct"], ...] = ("ts", "fs", "ct")
    horizon_starts_s: tuple[NonNegative, ...] = (0.05, 0.2, 0.35)
    horizon_steps: Count = 150
    step_s: Positive = 0.001


class ReportSection(_Section):
    """Extra outputs: ``end_effector`` adds the distance of the end effector from
    where the goal pose puts it, over time (Fig 3.7)."""

    end_effector: StrictBool = False
    near_m: Positive = 0.05  # "reached" threshold for the time-to-goal


class Experiment(_Section):
    """A headless experiment (see the module docstring and docs/experiments.md)."""

    name: str
    description: str = ""
    kind: Literal["closed-loop", "model-accuracy"] = "closed-loop"
    seed: Annotated[StrictInt, Field(ge=0)] = 0
    duration_s: Positive
    rate_hz: Positive = 300.0
    horizon: Annotated[StrictInt, Field(ge=1, le=500)] = 30
    backend: Literal["daqp", "osqp"] = "daqp"
    plant: PlantSection
    controller_model: ControllerModelSection = ControllerModelSection()
    goal: GoalSection
    controllers: tuple[ControllerSection, ...] = ()
    model_accuracy: ModelAccuracySection = ModelAccuracySection()
    tuning: TuningSection = TuningSection()
    adaptation: AdaptationSection = AdaptationSection()
    report: ReportSection = ReportSection()
    thesis: ThesisSection = ThesisSection()

    @field_validator("controllers")
    @classmethod
    def _labels_unique(cls, v: tuple[ControllerSection, ...]) -> tuple[ControllerSection, ...]:
        labels = [c.display for c in v]
        if len(set(labels)) != len(labels):
            raise ValueError(f"controller labels must be unique, got {labels}")
        return v


def named_experiments() -> dict[str, Path]:
    """The experiments shipped with softarm, by name."""
    return {p.stem: p for p in sorted(NAMED_DIR.glob("*.toml"))}


def _parse_value(text: str) -> Any:
    """A TOML value ('3', '0.5', 'true', '[1, 2]', '"ct-mpc"'), or the bare text as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def set_key(doc: dict, key: str, value: Any, what: str = "--set") -> None:
    """Set the dotted ``key`` of an experiment document to ``value``; list items by index
    (``controllers.0.name``), missing tables created. ``what`` starts the error messages."""
    parts = key.split(".")
    node: Any = doc
    for depth, part in enumerate(parts[:-1]):
        where = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ExperimentError(f"{what} {key}: {where} is not an item of a list of {len(node)}")
            node = node[int(part)]
        else:
            node = node.setdefault(part, {})
            if not isinstance(node, (dict, list)):
                raise ExperimentError(f"{what} {key}: {where} is a value, not a table")
    last = parts[-1]
    if isinstance(node, list):
        if not last.isdigit() or int(last) >= len(node):
            raise ExperimentError(f"{what} {key}: no item {last} in a list of {len(node)}")
        node[int(last)] = value
    else:
        node[last] = value


def get_key(doc: dict, key: str) -> Any:
    """The value at the dotted ``key`` of an experiment document (as :func:`set_key`
    addresses it), or None where there is none."""
    node: Any = doc
    for part in key.split("."):
        if isinstance(node, list):
            node = node[int(part)] if part.isdigit() and int(part) < len(node) else None
        elif isinstance(node, dict):
            node = node.get(part)
        else:
            return None
        if node is None:
            return None
    return node


def apply_overrides(doc: dict, overrides: list[str]) -> dict:
    """Apply ``dotted.key=value`` overrides (:func:`set_key`), each value TOML; at most
    :data:`MAX_OVERRIDES` of them, each at most :data:`MAX_OVERRIDE_CHARS` characters."""
    if len(overrides) > MAX_OVERRIDES:
        raise ExperimentError(f"--set: {len(overrides)} overrides; an experiment takes at most {MAX_OVERRIDES}")
    for item in overrides:
        if not isinstance(item, str):
            raise ExperimentError(f"--set needs KEY=VALUE text, got {item!r}")
        if len(item) > MAX_OVERRIDE_CHARS:
            raise ExperimentError(f"--set {item[:40]}...: {len(item)} characters; an override has at most "
                                  f"{MAX_OVERRIDE_CHARS} characters")
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ExperimentError(f"--set needs KEY=VALUE, got {item!r}")
        value = _parse_value(raw.strip())
        if isinstance(value, float) and not math.isfinite(value):
            raise ExperimentError(f"--set {key}: value must be finite, got {raw.strip()}")
        set_key(doc, key, value)
    return doc


def describe_validation_error(err: ValidationError) -> str:
    """A pydantic error as 'unknown key ...' / 'key = value: what' items, joined by '; '."""
    lines = []
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"])
        if e["type"] == "extra_forbidden":
            lines.append(f"unknown key {where!r}")
        else:
            shown, what = error_text(e)
            lines.append(f"{where}{'' if shown is None else ' = ' + shown}: {what}")
    return "; ".join(lines)


def read_experiment_doc(name_or_file: str | Path) -> tuple[dict, Path]:
    """The TOML document of a shipped experiment name or a file, not yet validated, and its path."""
    named = named_experiments()
    path = named.get(str(name_or_file)) or Path(name_or_file)
    if not path.is_file():
        raise ExperimentError(
            f"no experiment {str(name_or_file)!r}: not a file, and not one of {', '.join(named) or 'none'}"
        )
    try:
        return tomllib.loads(path.read_text()), path
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ExperimentError(f"{path}: not valid TOML: {err}") from None


def load_experiment(name_or_file: str | Path, overrides: list[str] | None = None) -> Experiment:
    """A validated experiment from a shipped name or a TOML file, with overrides applied."""
    doc, path = read_experiment_doc(name_or_file)
    doc = apply_overrides(doc, list(overrides or []))
    try:
        return Experiment.model_validate(doc)
    except ValidationError as err:
        raise ExperimentError(f"{path.name}: {describe_validation_error(err)}") from None
