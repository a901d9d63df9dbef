"""A trial's score from its metrics.json run(s): the objective, the constraints, the
robust aggregate (the space file's ``[objective]`` and ``[robust]``, :mod:`console.tuning.space`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from console.tuning.space import LINK_METRICS, Objective, Robust

__all__ = ["Score", "score_run", "aggregate", "UndefinedMetric"]


UNDEFINED_MARGIN = 1e6
"""The constraint margin of a metric that is undefined in a run: infeasible, not failed."""


class UndefinedMetric(ValueError):
    """A metric the objective needs is missing (e.g. a rise time never reached)."""


@dataclass(frozen=True)
class Score:
    value: float  # the objective (minimized)
    violation: float  # the largest constraint margin: <= 0 when every constraint holds

    @property
    def feasible(self) -> bool:
        return self.violation <= 0.0


def _metric(run: dict, metric: str, link: int | None) -> float:
    if metric in LINK_METRICS:
        value = (run.get("links") or {}).get(str(link), {}).get(metric)
    elif metric.startswith("solve_time_us."):
        value = (run.get("solve_time_us") or {}).get(metric.split(".", 1)[1])
    else:
        value = run.get(metric)
    if value is None or not math.isfinite(float(value)):
        where = f" on link {link}" if metric in LINK_METRICS else ""
        raise UndefinedMetric(f"{metric}{where} is undefined in this run (e.g. never reached)")
    return float(value)


def score_run(run: dict, objective: Objective, links: tuple[int, ...]) -> Score:
    """The objective and the worst constraint margin of one run of metrics.json.

    Raises:
        UndefinedMetric: a metric the objective needs is missing (a constraint's
            missing metric makes the run infeasible instead).
    """
    chosen = objective.links or links
    per_link = []
    for link in chosen:
        per_link.append(sum(w * _metric(run, m, link) for m, w in objective.terms if m in LINK_METRICS))
    run_part = sum(w * _metric(run, m, None) for m, w in objective.terms if m not in LINK_METRICS)
    reduce = {"mean": np.mean, "max": np.max, "sum": np.sum}[objective.reduce]
    value = float(reduce(per_link)) + run_part if per_link else run_part
    margins = [-math.inf]
    for c in objective.constraints:
        for link in (chosen if c.metric in LINK_METRICS else (None,)):
            try:
                margins.append(c.margin(_metric(run, c.metric, link)))
            except UndefinedMetric:  # e.g. no overshoot to measure: the constraint cannot be shown to hold
                margins.append(UNDEFINED_MARGIN)
    return Score(value, max(margins))


def aggregate(scores: list[Score], robust: Robust) -> Score:
    """One score over the robust variations: the worst, the mean, or a quantile of
    the objective; the constraints must hold on every variation (the worst margin)."""
    values = np.array([s.value for s in scores])
    if robust.aggregate == "worst":
        value = float(values.max())
    elif robust.aggregate == "mean":
        value = float(values.mean())
    else:
        value = float(np.quantile(values, robust.quantile))
    return Score(value, max(s.violation for s in scores))
