"""What `softarm tune` leaves in its output folder, besides ``study.db`` and ``tune.json``:

- ``trials.csv``: one row per trial: its state, objective, constraint margin, every
  parameter, the per-link metrics of its (first) variation, its run time and error;
- ``objective.png``: the objective against the trial number with the best so far and
  the defaults; ``importance.png``: each parameter's importance (Optuna's PED-ANOVA, which needs no scikit-learn);
  ``slices.png``: the objective against each parameter;
- ``best-preset.toml``: the best gains as a console preset (``console.presets``): copy
  it into the presets folder, or load it from the operator page;
- ``defaults/`` and ``best/``: the experiment run in full (without the space's [trial]
  changes) with the defaults and with the best, with its plots, metrics.json and the
  best run's recording; their comparison per link in ``tune.json``'s ``final``.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from console.tuning.execution import Task
from console.tuning.space import LINK_METRICS, TuneSpace

__all__ = ["write_trials_csv", "write_report", "best_preset_text", "COMPARED_METRICS"]

COMPARED_METRICS = ("rms_error_deg", "rise_time_95_s", "overshoot_pct", "goal_error_deg")
"""The per-link metrics of the final comparison (defaults against best)."""


def write_trials_csv(study, space: TuneSpace, path: Path) -> None:
    names = [p.name for p in space.params]
    metric_cols = [f"link{link}.{m}" for link in space.links for m in LINK_METRICS]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trial", "state", "objective", "constraint_margin", "feasible", "defaults", *names,
                    *metric_cols, "wall_s", "error"])
        for t in study.get_trials(deepcopy=False):
            links = t.user_attrs.get("links") or {}
            violation = t.user_attrs.get("violation")
            w.writerow([
                t.number, t.state.name, "" if t.value is None else t.value,
                "" if violation is None else violation, "" if violation is None else violation <= 0.0,
                bool(t.user_attrs.get("defaults")), *[t.params.get(n, "") for n in names],
                *[_cell(links.get(str(link), {}).get(m)) for link in space.links for m in LINK_METRICS],
                _cell(t.user_attrs.get("wall_s")), t.user_attrs.get("error", ""),
            ])


def _cell(v: Any) -> Any:
    return "" if v is None else v


def _plt():
    from console.experiments.runner import _plt as plt

    return plt()


def _complete(study):
    import optuna

    return [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]


def plot_objective(study, path: Path, title: str) -> None:
    import optuna

    plt = _plt()
    fig, ax = plt.subplots(figsize=(8, 4.2))
    trials = study.get_trials(deepcopy=False)
    done = _complete(study)
    feasible = [t for t in done if t.user_attrs.get("violation", 0.0) <= 0.0]
    infeasible = [t for t in done if t.user_attrs.get("violation", 0.0) > 0.0]
    ax.plot([t.number for t in feasible], [t.value for t in feasible], "o", ms=4, label="trial")
    if infeasible:
        ax.plot([t.number for t in infeasible], [t.value for t in infeasible], "x", color="tab:gray",
                label="breaks a constraint")
    best, xs, ys = math.inf, [], []
    for t in sorted(feasible, key=lambda t: t.number):
        best = min(best, t.value)
        xs.append(t.number)
        ys.append(best)
    if xs:
        ax.step(xs, ys, where="post", color="tab:red", label="best so far")
    defaults = next((t for t in done if t.user_attrs.get("defaults")), None)
    if defaults is not None:
        ax.axhline(defaults.value, color="tab:green", ls="--", lw=1, label="defaults (trial 0)")
    failed = [t.number for t in trials if t.state == optuna.trial.TrialState.FAIL]
    if failed and done:
        top = max(t.value for t in done)
        ax.plot(failed, [top] * len(failed), "v", color="tab:red", ms=6, label="failed")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path, title)


def plot_importance(study, space: TuneSpace, path: Path, title: str) -> dict[str, float] | None:
    import optuna

    done = _complete(study)
    if len(done) < 3 or len(space.params) < 2:
        return None
    try:
        importance = optuna.importance.get_param_importances(
            study, evaluator=optuna.importance.PedAnovaImportanceEvaluator())
    except (RuntimeError, ValueError):  # too few distinct trials
        return None
    plt = _plt()
    names = list(importance)[::-1]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(names) + 1.4))
    ax.barh(names, [importance[n] for n in names])
    ax.set_xlabel("importance (PED-ANOVA: how much the best trials' values stand out)")
    ax.grid(alpha=0.3, axis="x")
    _save(fig, path, title)
    return dict(importance)


def plot_slices(study, space: TuneSpace, path: Path, title: str) -> None:
    plt = _plt()
    done = _complete(study)
    n = len(space.params)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax, p in zip(axes.flat, space.params):
        ax.plot([t.params[p.name] for t in done], [t.value for t in done], "o", ms=4, alpha=0.7)
        ax.axvline(p.default, color="tab:green", ls="--", lw=1)
        if p.log:
            ax.set_xscale("log")
        ax.set_xlabel(p.name, fontsize=8)
        ax.set_ylabel("objective")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    _save(fig, path, title)


def _save(fig, path: Path, title: str) -> None:
    from console.experiments.runner import _save as save

    save(fig, path, title)


def best_preset_text(space: TuneSpace, params: dict[str, float], name: str) -> str:
    """The console preset (``console.presets``) of the tuned controller with ``params``:
    the plant's default weights with the tuned links' values, and, for an adaptive
    controller, its law and its adaptive gains."""
    import datetime as dt

    from console.control import ADAPTIVE_MODES
    from console.experiments.runner import _controller, _setup, _weights
    from console.experiments.schema import Experiment
    from console.presets import Preset, to_toml
    from controllers.gains import weight_set

    e = Experiment.model_validate(space.trial_doc(params, full=True))
    setup = _setup(e)
    section = e.controllers[0]
    tuned = _weights(section, setup.nominal, setup.joints).model_dump()
    weights = {k: list(v) for k, v in weight_set(setup.nominal, section.weight_set).model_dump().items()}
    for key, values in tuned.items():
        for joint, value in zip(setup.joints, values):
            weights[key][joint] = float(value)
    law = adaptive = None
    if section.name in ADAPTIVE_MODES:
        law = section.name
        ctl = _controller(setup, section, 1.0 / (section.rate_hz or e.rate_hz), section.horizon or e.horizon, None)
        adaptive = ctl.gains.model_dump(mode="json")
    preset = Preset(name=name, plant=e.plant.name, controller=section.name, weights=weights, law=law,
                    adaptive_gains=adaptive, saved_at=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"))
    return to_toml(preset)


def _compare(space: TuneSpace, defaults_run: dict | None, best_run: dict | None) -> dict:
    out: dict[str, Any] = {}
    for link in space.links:
        row = {}
        for m in COMPARED_METRICS:
            d = (defaults_run or {}).get("links", {}).get(str(link), {}).get(m)
            b = (best_run or {}).get("links", {}).get(str(link), {}).get(m)
            row[m] = {"defaults": d, "best": b}
        out[str(link)] = row
    return out


def write_report(study, space: TuneSpace, opts, out_dir: Path, pool) -> dict:
    """The plots, the preset and (with a ``pool``) the full runs; what goes into
    ``tune.json``'s ``final``."""
    from console.tuning.study import best_trial

    title = f"{space.experiment}: {space.controller_label}, {space.objective.text()}"
    plot_objective(study, out_dir / "objective.png", title)
    importance = plot_importance(study, space, out_dir / "importance.png", title)
    if _complete(study):
        plot_slices(study, space, out_dir / "slices.png", title)
    best = best_trial(study)
    final: dict[str, Any] = {"importance": importance}
    if best is None:
        final["note"] = "no trial finished: nothing to report"
        return final
    name = f"tuned-{Path(space.experiment).stem}"
    (out_dir / "best-preset.toml").write_text(best_preset_text(space, best.params, name))
    final["preset"] = "best-preset.toml"
    if pool is not None:
        timeout = max(4.0 * space.timeout_s, 600.0)
        tasks = [Task(-1, 0, space.trial_doc(space.defaults(), full=True), timeout, str(out_dir / "defaults")),
                 Task(best.number, 0, space.trial_doc(best.params, full=True), timeout, str(out_dir / "best"))]
        for t in tasks:
            Path(t.out_dir).mkdir(parents=True, exist_ok=True)
        defaults_res, best_res = pool.run(tasks)
        final["full_runs"] = {
            "defaults": defaults_res.get("error") or "defaults/metrics.json",
            "best": best_res.get("error") or "best/metrics.json",
        }
        final["comparison"] = _compare(space, defaults_res.get("run"), best_res.get("run"))
        if best_res.get("run"):
            final["recording"] = f"best/{best_res['run'].get('recording')}"
    return final


def format_comparison(final: dict) -> str:
    """The defaults against the best, per link, as a table."""
    comparison = final.get("comparison")
    if not comparison:
        return ""
    lines = [f"{'link':>4}  " + "  ".join(f"{m:>26}" for m in COMPARED_METRICS),
             f"{'':>4}  " + "  ".join(f"{'defaults -> tuned':>26}" for _ in COMPARED_METRICS)]
    for link, row in comparison.items():
        cells = []
        for m in COMPARED_METRICS:
            d, b = row[m]["defaults"], row[m]["best"]
            cells.append(f"{_fmt(d):>12} -> {_fmt(b):<11}")
        lines.append(f"{link:>4}  " + "  ".join(f"{c:>26}" for c in cells))
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{float(v):.3g}"
