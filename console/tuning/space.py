"""What `softarm tune` searches: the space file (TOML), checked before any trial runs.

A space file names the experiment run to tune, the keys to search with their
ranges, the objective and, optionally, the plant variations to be robust to::

    controller = "CT-MPC"        # the experiment's run to tune (its label or name; default: the first)
    [trial]                      # optional: how each trial differs from the experiment
    duration_s = 12.0            # e.g. shorter runs; the final comparison runs the full experiment
    timeout_s = 300.0            # a trial running longer is recorded as failed

    [params."controller.weights.alpha"]   # a key of the tuned controller's table ...
    low = 1.0
    high = 100.0
    log = true
    per_link = true              # one parameter per controlled link: ...alpha[2], ...alpha[3], ...
    [params.horizon]             # ... or of the experiment (dotted as for `softarm experiment --set`)
    low = 10
    high = 60
    int = true

    [objective]
    metric = "rms_error_deg"     # or terms = [{ metric = "rms_error_deg", weight = 1.0 }, ...]
    links = "all"                # or [2, 3]: the experiment's link numbers
    reduce = "mean"              # over the links: mean, max or sum
    constraints = ["overshoot_pct < 10"]   # on every one of those links

    [robust]                     # optional: each candidate runs on every combination
    seeds = [0, 1, 2]
    payload_kg = [0.0, 0.68, 1.36]
    mass_scale = [0.9, 1.1]      # any [plant] key of the experiment, a list of values
    aggregate = "worst"          # worst, mean or quantile (with quantile = 0.9)

Keys starting with ``controller.`` are inside the tuned run's ``[[controllers]]``
table; the others are the experiment's own. Every trial runs only the tuned
controller. The defaults of each key (the experiment's value, or the thesis's
weights) are trial 0, so the study starts from what the experiment runs today.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import ValidationError

from controllers.metrics import LINK_METRIC_NAMES

from console.experiments.schema import (
    Experiment,
    ExperimentError,
    describe_validation_error,
    get_key,
    read_experiment_doc,
    set_key,
)

__all__ = ["Param", "Objective", "Robust", "TuneSpace", "SpaceError", "load_space", "LINK_METRICS", "RUN_METRICS"]

LINK_METRICS = LINK_METRIC_NAMES
"""Per-link metrics of metrics.json (:data:`controllers.metrics.LINK_METRIC_NAMES`)."""
RUN_METRICS = ("solve_time_us.median", "solve_time_us.p99", "solve_time_us.max", "solver_failures")
"""Per-run metrics of metrics.json."""
_CONSTRAINT = re.compile(r"^\s*([a-z0-9_.]+)\s*(<=|<|>=|>)\s*([-+0-9.eE]+)\s*$")
_PARAM_KEYS = {"low", "high", "log", "int", "per_link", "default", "grid"}
_TOP_KEYS = {"controller", "trial", "params", "objective", "robust"}


class SpaceError(ValueError):
    """A space file that cannot be searched; the message names the key."""


@dataclass(frozen=True)
class Param:
    """One searched value. ``key`` is the dotted experiment key; for a per-link
    weight, ``link`` is the link number and the value goes to that link's entry."""

    name: str  # as in the trial table: the key, with [link] for a per-link one
    key: str
    low: float
    high: float
    log: bool = False
    integer: bool = False
    link: int | None = None
    default: float | None = None
    grid: tuple[float, ...] | None = None


@dataclass(frozen=True)
class Constraint:
    metric: str
    op: str
    bound: float

    def margin(self, value: float) -> float:
        """<= 0 when satisfied (Optuna's convention), the violation otherwise."""
        if self.op in ("<", "<="):
            return value - self.bound
        return self.bound - value

    def text(self) -> str:
        return f"{self.metric} {self.op} {self.bound:g}"


@dataclass(frozen=True)
class Objective:
    terms: tuple[tuple[str, float], ...]  # (metric, weight)
    links: tuple[int, ...] | None  # None: every controlled link
    reduce: Literal["mean", "max", "sum"] = "mean"
    constraints: tuple[Constraint, ...] = ()

    def text(self) -> str:
        body = " + ".join(f"{w:g} {m}" if w != 1.0 else m for m, w in self.terms)
        where = "all links" if self.links is None else "links " + ", ".join(map(str, self.links))
        return f"{self.reduce} over {where} of {body}"


@dataclass(frozen=True)
class Robust:
    variations: dict[str, tuple[Any, ...]] = field(default_factory=dict)  # "seed" or a [plant] key
    aggregate: Literal["worst", "mean", "quantile"] = "worst"
    quantile: float = 0.9

    def combinations(self) -> list[dict[str, Any]]:
        combos: list[dict[str, Any]] = [{}]
        for key, values in self.variations.items():
            combos = [{**c, key: v} for c in combos for v in values]
        return combos


@dataclass(frozen=True)
class TuneSpace:
    """A checked space file (module docstring) for one experiment."""

    experiment: str  # the name or path given
    experiment_doc: dict  # the experiment's TOML with only the tuned controller, trial overrides applied
    controller_label: str
    params: tuple[Param, ...]
    objective: Objective
    robust: Robust
    timeout_s: float
    links: tuple[int, ...]  # the experiment's controlled links
    source: str  # the space file's text
    full_doc: dict  # as experiment_doc, without the [trial] changes (the final comparison)

    def defaults(self) -> dict[str, float]:
        return {p.name: p.default for p in self.params}  # type: ignore[misc]

    def trial_doc(self, values: dict[str, float], variation: dict[str, Any] | None = None,
                  full: bool = False) -> dict:
        """The experiment document of one candidate (and one robust variation);
        ``full``: without the [trial] shortening (the final comparison)."""
        doc = copy.deepcopy(self.full_doc if full else self.experiment_doc)
        per_link: dict[str, dict[int, float]] = {}
        for p in self.params:
            v = values[p.name]
            v = int(round(v)) if p.integer else float(v)
            if p.link is not None:
                per_link.setdefault(p.key, {})[p.link] = v
            else:
                set_key(doc, _doc_key(p.key), v)
        for key, by_link in per_link.items():
            current = get_key(doc, _doc_key(key))
            base = list(current) if isinstance(current, (list, tuple)) else [current] * len(self.links)
            for link, v in by_link.items():
                base[self.links.index(link)] = v
            set_key(doc, _doc_key(key), base)
        for key, v in (variation or {}).items():
            if key == "seed":
                doc["seed"] = v
            else:
                doc.setdefault("plant", {})[key] = v
        return doc


def _doc_key(key: str) -> str:
    """A space key as a key of the experiment document: ``controller.`` is the tuned run."""
    return "controllers.0." + key[len("controller."):] if key.startswith("controller.") else key


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SpaceError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _select_controller(doc: dict, wanted: str | None) -> tuple[dict, str]:
    runs = doc.get("controllers") or []
    if not runs:
        raise SpaceError("the experiment has no [[controllers]] to tune")
    if wanted is None:
        run = runs[0]
    else:
        matches = [r for r in runs if r.get("label") == wanted] or [r for r in runs if r.get("name") == wanted]
        if not matches:
            names = ", ".join(repr(r.get("label") or r.get("name")) for r in runs)
            raise SpaceError(f"controller = {wanted!r}: the experiment's runs are {names}")
        run = matches[0]
    run = dict(run)
    run["tune"] = False
    return run, str(run.get("label") or run["name"])


def _parse_params(table: Any) -> list[tuple[str, dict]]:
    if not isinstance(table, dict) or not table:
        raise SpaceError("[params] is empty: name at least one key to search")
    out = []
    for key, spec in table.items():
        where = f"params.{key!r}"
        if not isinstance(spec, dict):
            raise SpaceError(f"{where} must be a table with low and high")
        unknown = set(spec) - _PARAM_KEYS
        if unknown:
            raise SpaceError(f"{where}: unknown setting(s) {sorted(unknown)}; known: {sorted(_PARAM_KEYS)}")
        if "low" not in spec or "high" not in spec:
            raise SpaceError(f"{where} needs low and high")
        low, high = _number(f"{where}.low", spec["low"]), _number(f"{where}.high", spec["high"])
        if not low < high:
            raise SpaceError(f"{where}: empty range: low = {low:g} is not below high = {high:g}")
        if spec.get("log") and low <= 0:
            raise SpaceError(f"{where}: a log range needs low > 0, got {low:g}")
        out.append((key, spec))
    return out


def _parse_objective(table: Any, links: tuple[int, ...]) -> Objective:
    if not isinstance(table, dict):
        raise SpaceError("[objective] is missing: name the metric to minimize")
    known = {"metric", "terms", "links", "reduce", "constraints"}
    unknown = set(table) - known
    if unknown:
        raise SpaceError(f"objective: unknown setting(s) {sorted(unknown)}; known: {sorted(known)}")
    if "metric" in table and "terms" in table:
        raise SpaceError("objective: give metric or terms, not both")
    if "terms" in table:
        terms = []
        for i, t in enumerate(table["terms"]):
            if not isinstance(t, dict) or "metric" not in t:
                raise SpaceError(f"objective.terms[{i}] must be {{ metric = ..., weight = ... }}")
            terms.append((str(t["metric"]), _number(f"objective.terms[{i}].weight", t.get("weight", 1.0))))
    elif "metric" in table:
        terms = [(str(table["metric"]), 1.0)]
    else:
        raise SpaceError("objective: name a metric (metric = \"rms_error_deg\") or terms")
    for metric, _ in terms:
        if metric not in LINK_METRICS + RUN_METRICS:
            raise SpaceError(f"objective: {metric!r} is no metric of metrics.json; known: "
                             f"{', '.join(LINK_METRICS + RUN_METRICS)}")
    which = table.get("links", "all")
    if which == "all":
        chosen = None
    elif isinstance(which, list) and which and all(isinstance(x, int) for x in which):
        bad = [x for x in which if x not in links]
        if bad:
            raise SpaceError(f"objective.links: {bad} not among the experiment's links {list(links)}")
        chosen = tuple(which)
    else:
        raise SpaceError(f"objective.links must be \"all\" or a list of link numbers, got {which!r}")
    reduce = table.get("reduce", "mean")
    if reduce not in ("mean", "max", "sum"):
        raise SpaceError(f"objective.reduce must be mean, max or sum, got {reduce!r}")
    constraints = []
    for text in table.get("constraints", []):
        m = _CONSTRAINT.match(str(text))
        if not m:
            raise SpaceError(f"objective.constraints: {text!r} is not 'metric < number' (<, <=, >, >=)")
        if m.group(1) not in LINK_METRICS + RUN_METRICS:
            raise SpaceError(f"objective.constraints: {m.group(1)!r} is no metric of metrics.json")
        constraints.append(Constraint(m.group(1), m.group(2), float(m.group(3))))
    return Objective(tuple(terms), chosen, reduce, tuple(constraints))


def _parse_robust(table: Any, plant_keys: set[str]) -> Robust:
    if table is None:
        return Robust()
    if not isinstance(table, dict):
        raise SpaceError("[robust] must be a table")
    aggregate = table.get("aggregate", "worst")
    if aggregate not in ("worst", "mean", "quantile"):
        raise SpaceError(f"robust.aggregate must be worst, mean or quantile, got {aggregate!r}")
    quantile = _number("robust.quantile", table.get("quantile", 0.9))
    if not 0.0 < quantile <= 1.0:
        raise SpaceError(f"robust.quantile must be in (0, 1], got {quantile:g}")
    variations: dict[str, tuple[Any, ...]] = {}
    for key, values in table.items():
        if key in ("aggregate", "quantile"):
            continue
        name = "seed" if key == "seeds" else key
        if name != "seed" and name not in plant_keys:
            raise SpaceError(f"robust.{key}: not a [plant] key of the experiment (known: seeds, "
                             f"{', '.join(sorted(plant_keys))})")
        if not isinstance(values, list) or not values:
            raise SpaceError(f"robust.{key} must be a non-empty list of values")
        variations[name] = tuple(values)
    return Robust(variations, aggregate, quantile)


def load_space(experiment: str, space_path: str | Path) -> TuneSpace:
    """Read and check a space file against ``experiment`` (a shipped name or a TOML
    file): every key resolves, every range is non-empty, the objective names metrics,
    the defaults validate as an experiment. Raises :class:`SpaceError`."""
    path = Path(space_path)
    if not path.is_file():
        raise SpaceError(f"no space file {str(space_path)!r}")
    source = path.read_text()
    try:
        space = tomllib.loads(source)
    except tomllib.TOMLDecodeError as err:
        raise SpaceError(f"{path}: not valid TOML: {err}") from None
    unknown = set(space) - _TOP_KEYS
    if unknown:
        raise SpaceError(f"{path.name}: unknown key(s) {sorted(unknown)}; known: {sorted(_TOP_KEYS)}")
    try:
        doc, _ = read_experiment_doc(experiment)
    except ExperimentError as err:
        raise SpaceError(str(err)) from None
    run, label = _select_controller(doc, space.get("controller"))
    full = copy.deepcopy(doc)
    full["controllers"] = [run]
    # trials (and the final full runs) on the compiled simulator: the reference simulator's
    # trajectories within the integration tolerance (tests/test_compiled_simulator.py), about
    # twice the trials a minute; a space's [trial] may still ask "plant.backend" = "reference"
    full.setdefault("plant", {}).setdefault("backend", "compiled")
    full.get("tuning", {}).pop("trials", None)
    trial = dict(space.get("trial") or {})
    timeout_s = _number("trial.timeout_s", trial.pop("timeout_s", 600.0))
    if timeout_s <= 0:
        raise SpaceError(f"trial.timeout_s must be positive, got {timeout_s:g}")
    shortened = copy.deepcopy(full)
    try:
        for key, value in trial.items():
            if isinstance(value, float) and not math.isfinite(value):
                raise SpaceError(f"trial.{key} must be finite, got {value}")
            set_key(shortened, key, value, what="trial:")
        base = Experiment.model_validate(shortened)
    except ValidationError as err:
        raise SpaceError(f"trial: {describe_validation_error(err)}") from None
    except ExperimentError as err:
        raise SpaceError(f"trial: {err}") from None
    links = tuple(base.goal.links)

    # the defaults: the experiment's values, or the thesis's weights
    from console.experiments.runner import _controller, _setup, _weights

    setup = _setup(base)
    section = base.controllers[0]
    weights = _weights(section, setup.nominal, setup.joints)
    params: list[Param] = []
    for key, spec in _parse_params(space.get("params")):
        where = f"params.{key!r}"
        current = get_key(shortened, _doc_key(key))
        parts = key.split(".")
        if current is None and parts[:2] == ["controller", "weights"] and len(parts) == 3:
            current = getattr(weights, parts[2], None)
            if current is None:
                raise SpaceError(f"{where}: unknown weight {parts[2]!r}; known: "
                                 f"{', '.join(type(weights).model_fields)}")
        if current is None and key in type(base).model_fields:
            current = getattr(base, key)
        if "default" in spec:
            current = spec["default"]
        if current is None:
            raise SpaceError(f"{where}: the experiment does not set it: give its default (default = ...)")
        low, high, log = float(spec["low"]), float(spec["high"]), bool(spec.get("log", False))
        integer = bool(spec.get("int", False))
        grid = tuple(float(x) for x in spec["grid"]) if "grid" in spec else None
        if spec.get("per_link"):
            values = list(current) if isinstance(current, (list, tuple)) else [current] * len(links)
            if len(values) != len(links):
                raise SpaceError(f"{where}: {len(values)} values for {len(links)} links")
            for link, v in zip(links, values):
                params.append(Param(f"{key}[{link}]", key, low, high, log, integer, link, _number(where, v), grid))
        else:
            if isinstance(current, (list, tuple)):
                if len(set(current)) != 1:
                    raise SpaceError(f"{where}: the experiment sets one value per link {list(current)}: "
                                     "search it per_link = true")
                current = current[0]
            params.append(Param(key, key, low, high, log, integer, None, _number(where, current), grid))
    for p in params:
        if not p.low <= p.default <= p.high:  # type: ignore[operator]
            raise SpaceError(f"params.{p.key!r}: the experiment's value {p.default:g} lies outside "
                             f"[{p.low:g}, {p.high:g}]: widen the range (the defaults are trial 0)")
    objective = _parse_objective(space.get("objective"), links)
    robust = _parse_robust(space.get("robust"), set(type(base.plant).model_fields))
    out = TuneSpace(experiment, shortened, label, tuple(params), objective, robust, timeout_s, links, source, full)
    # every key resolves: the defaults, and the corners of the ranges, make valid experiments
    for values in (out.defaults(), {p.name: p.low for p in params}, {p.name: p.high for p in params}):
        for variation in robust.combinations()[:1] + robust.combinations()[-1:]:
            doc_ = out.trial_doc(values, variation)
            try:
                e = Experiment.model_validate(doc_)
                s = _setup(e)
                sec = e.controllers[0]
                _controller(s, sec, 1.0 / (sec.rate_hz or e.rate_hz), sec.horizon or e.horizon, None)
            except ValidationError as err:
                raise SpaceError(f"{path.name}: a trial would not run: {describe_validation_error(err)}") from None
            except ValueError as err:  # ExperimentError included
                raise SpaceError(f"{path.name}: a trial would not run: {err}") from None
    return out
