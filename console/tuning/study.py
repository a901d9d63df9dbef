"""`softarm tune`: an Optuna study over a space file, its trials run by a pool.

The study lives in ``OUT/study.db`` (Optuna's SQLite storage): run the same command
again after Ctrl-C (or a crash) and it goes on where it stopped; the finished
trials are not repeated, the ones cut off are run again with the same parameters.
Trials are asked and told in batches of ``workers``, in trial order, so the
parameters the sampler proposes (seeded) do not depend on which trial finished
first, nor on whether a process pool or Ray ran them. Trial 0 is the experiment's
own values (the thesis's defaults). Each trial's score is the space's objective
(:mod:`console.tuning.objective`), worst-cased (or averaged, or a quantile) over
the robust variations; a trial that breaks a constraint is kept but never best
while a feasible one exists. When the study is done, the defaults and the best
are run again in full (the experiment without the space's [trial] changes) and
the report is written (:mod:`console.tuning.report`).

Ctrl-C (SIGINT) stops a study within moments whatever its trials are doing: the
workers of the batch in flight are stopped, the state "interrupted" is recorded and
KeyboardInterrupt goes on to the caller (:class:`_CtrlC`).
"""

from __future__ import annotations

import json
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from console.tuning.execution import Evaluate, Task, evaluate_experiment, make_pool
from console.tuning.objective import Score, UndefinedMetric, aggregate, score_run
from console.tuning.space import TuneSpace

__all__ = ["SAMPLERS", "StudyError", "TuneOptions", "run_tuning", "study_status"]

SAMPLERS = ("tpe", "random", "grid", "cmaes")
_STUDY = "softarm-tune"
logger = logging.getLogger(__name__)


class StudyError(RuntimeError):
    """The output folder holds another study, or the sampler cannot run this space."""


@dataclass(frozen=True)
class TuneOptions:
    trials: int = 30
    workers: int = 2
    sampler: str = "tpe"
    seed: int = 0
    ray: str | None = None  # None: the local process pool; "local" or a cluster address
    final_runs: bool = True  # run the defaults and the best in full, with plots and a recording

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ValueError(f"trials must be at least 1, got {self.trials}")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")


Progress = Callable[[dict], None]
"""on_progress(status): called after every batch with :func:`study_status`'s dict."""


def _optuna():
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def _distributions(space: TuneSpace) -> dict:
    optuna = _optuna()
    out = {}
    for p in space.params:
        if p.integer:
            out[p.name] = optuna.distributions.IntDistribution(int(p.low), int(p.high), log=p.log)
        else:
            out[p.name] = optuna.distributions.FloatDistribution(p.low, p.high, log=p.log)
    return out


def _grid(space: TuneSpace, points: int = 4) -> dict[str, list[float]]:
    import numpy as np

    grid = {}
    for p in space.params:
        if p.grid is not None:
            values = list(p.grid)
        elif p.log:
            values = list(np.geomspace(p.low, p.high, points))
        else:
            values = list(np.linspace(p.low, p.high, points))
        if p.integer:
            values = sorted({int(round(v)) for v in values})
        grid[p.name] = [float(v) if not p.integer else int(v) for v in values]
    return grid


def _sampler(opts: TuneOptions, seed: int):
    optuna = _optuna()
    if opts.sampler == "tpe":
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=8)  # constraints: Trial.set_constraint
    if opts.sampler in ("random", "grid"):  # grid: every point is enqueued (_open_study), nothing sampled
        return optuna.samplers.RandomSampler(seed=seed)
    try:
        import cmaes  # noqa: F401
    except ImportError:
        raise StudyError("--sampler cmaes needs the cmaes package (pip install cmaes)") from None
    return optuna.samplers.CmaEsSampler(seed=seed)


def _fingerprint(space: TuneSpace, opts: TuneOptions) -> str:
    return json.dumps({"experiment": space.experiment, "space": space.source, "sampler": opts.sampler,
                       "seed": opts.seed, "workers": opts.workers})


def _open_study(space: TuneSpace, opts: TuneOptions, out_dir: Path):
    optuna = _optuna()
    storage = f"sqlite:///{(out_dir / 'study.db').resolve()}"
    study = optuna.create_study(study_name=_STUDY, storage=storage, load_if_exists=True, direction="minimize",
                                sampler=_sampler(opts, opts.seed))
    existing = len(study.get_trials(deepcopy=False))
    if existing:  # resumed: a sampler seeded as at the start would propose its first values again
        study.sampler = _sampler(opts, opts.seed + existing)
    stored = study.user_attrs.get("fingerprint")
    mine = _fingerprint(space, opts)
    if stored is None:
        study.set_user_attr("fingerprint", mine)
        study.set_user_attr("experiment", space.experiment)
        study.set_user_attr("controller", space.controller_label)
        study.enqueue_trial(space.defaults(), user_attrs={"defaults": True})
        if opts.sampler == "grid":
            import itertools

            grid = _grid(space)
            for values in itertools.product(*grid.values()):
                study.enqueue_trial(dict(zip(grid, values)), user_attrs={"grid": True})
    elif stored != mine:
        raise StudyError(f"{out_dir} holds a study of another experiment, space, sampler, seed or worker "
                         "count: resume it with the same command, or give another --out")
    # trials cut off by an interruption: failed now, run again with the same parameters
    for t in study.get_trials(deepcopy=False):
        if t.state == optuna.trial.TrialState.RUNNING:
            study._storage.set_trial_user_attr(t._trial_id, "error", "interrupted")
            study.tell(t.number, state=optuna.trial.TrialState.FAIL)
            study.enqueue_trial(t.params, user_attrs={"rerun_of": t.number, **(
                {"defaults": True} if t.user_attrs.get("defaults") else {})})
    return study


def _counted(study) -> int:
    """Trials that count toward --trials: finished, or failed for a reason of their own."""
    optuna = _optuna()
    return sum(1 for t in study.get_trials(deepcopy=False)
               if t.state == optuna.trial.TrialState.COMPLETE
               or (t.state == optuna.trial.TrialState.FAIL and t.user_attrs.get("error") != "interrupted"))


def _summary(run: dict, links: tuple[int, ...]) -> dict:
    return {str(link): {k: v for k, v in (run.get("links") or {}).get(str(link), {}).items()} for link in links}


def _score(results: list[dict], space: TuneSpace) -> tuple[Score | None, list[Score], str | None]:
    """The trial's score over its variations, each variation's, or why there is none."""
    failed = [r for r in results if r["status"] != "ok"]
    if failed:
        return None, [], failed[0]["error"]
    try:
        scores = [score_run(r["run"], space.objective, space.links) for r in results]
    except UndefinedMetric as err:
        return None, [], str(err)
    return aggregate(scores, space.robust), scores, None


def best_trial(study) -> Any:
    """The lowest objective among the trials that meet every constraint (among all
    finished ones when none does); None before any finished."""
    optuna = _optuna()
    done = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        return None
    feasible = [t for t in done if t.user_attrs.get("violation", 0.0) <= 0.0]
    return min(feasible or done, key=lambda t: (t.value, t.number))


def study_status(study, space: TuneSpace, opts: TuneOptions, state: str, started: float) -> dict:
    optuna = _optuna()
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    failed = [t for t in trials if t.state == optuna.trial.TrialState.FAIL and t.user_attrs.get("error") != "interrupted"]
    best = best_trial(study)
    defaults = next((t for t in complete if t.user_attrs.get("defaults")), None)
    return {
        "state": state, "experiment": space.experiment, "controller": space.controller_label,
        "objective": space.objective.text(), "sampler": opts.sampler, "seed": opts.seed, "workers": opts.workers,
        "executor": "ray " + opts.ray if opts.ray else "process pool",
        "trials_total": opts.trials, "trials_done": len(complete) + len(failed), "trials_failed": len(failed),
        "elapsed_s": time.time() - started,
        "best": None if best is None else {"trial": best.number, "value": best.value, "params": best.params,
                                           "feasible": best.user_attrs.get("violation", 0.0) <= 0.0},
        "defaults": None if defaults is None else {"trial": defaults.number, "value": defaults.value,
                                                   "params": defaults.params},
    }


def _write_status(out_dir: Path, status: dict) -> None:
    tmp = out_dir / "tune.json.tmp"
    tmp.write_text(json.dumps(status, indent=2, default=float))
    tmp.replace(out_dir / "tune.json")


class _CtrlC:
    """While a study runs in the main thread, SIGINT raises KeyboardInterrupt there, whatever
    disposition the process inherited. A shell starts a script's background jobs (``softarm
    tune ... &``), and job runners often start their children, with SIGINT ignored, and Python
    then leaves it ignored: Ctrl-C or ``kill -INT`` would not stop the study, each trial would
    run to its timeout. A handler of the caller's own (a Python function) is left alone, as is
    any handler outside the main thread (only it runs Python's signal handlers). :meth:`hold`
    ignores further presses while the study stops: a second Ctrl-C must not cut short the
    recording of the state or the stop of the workers. The previous disposition is put back
    on exit."""

    def __enter__(self) -> _CtrlC:
        self._previous: Any = None
        if threading.current_thread() is threading.main_thread():
            current = signal.getsignal(signal.SIGINT)
            if current in (signal.SIG_IGN, signal.SIG_DFL, signal.default_int_handler):
                self._previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        return self

    def hold(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, signal.SIG_IGN)

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def run_tuning(space: TuneSpace, out_dir: Path, opts: TuneOptions, on_progress: Progress | None = None,
               evaluate: Evaluate = evaluate_experiment) -> dict:
    """Run (or resume) the study into ``out_dir``; the final status (also ``OUT/tune.json``).

    Raises:
        StudyError: ``out_dir`` holds another study; the sampler cannot run.
        KeyboardInterrupt: on SIGINT (Ctrl-C), after recording the state ("interrupted") and
            stopping the pool (the trials in progress too); the same call then resumes the study.
    """
    with _CtrlC() as ctrl_c:
        return _run_study(space, out_dir, opts, on_progress, evaluate, ctrl_c)


def _run_study(space: TuneSpace, out_dir: Path, opts: TuneOptions, on_progress: Progress | None,
               evaluate: Evaluate, ctrl_c: _CtrlC) -> dict:
    from console.tuning import report

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "space.toml").write_text(space.source)
    study = _open_study(space, opts, out_dir)
    distributions = _distributions(space)
    combos = space.robust.combinations()
    started = time.time()
    state = "running"
    pool = None
    try:
        pool = make_pool(opts.workers, opts.ray, evaluate)
        limit = opts.trials
        if opts.sampler == "grid":  # the grid and the defaults, at most
            limit = min(limit, math.prod(len(v) for v in _grid(space).values()) + 1)
        while _counted(study) < limit:
            batch = [study.ask(distributions) for _ in range(min(opts.workers, limit - _counted(study)))]
            tasks = [Task(t.number, i, space.trial_doc(t.params, combo), space.timeout_s)
                     for t in batch for i, combo in enumerate(combos)]
            results = pool.run(tasks)
            for k, trial in enumerate(batch):
                mine = results[k * len(combos):(k + 1) * len(combos)]
                score, scores, error = _score(mine, space)
                walls = [r["wall_s"] for r in mine if r.get("wall_s") is not None]
                trial.set_user_attr("wall_s", sum(walls))
                if score is None:
                    trial.set_user_attr("error", error)
                    study.tell(trial, state=_optuna().trial.TrialState.FAIL)
                    logger.warning("trial %d failed: %s", trial.number, error)
                    continue
                trial.set_user_attr("violation", score.violation)
                if space.objective.constraints:
                    trial.set_constraint("constraints", score.violation)  # TPE prefers feasible trials
                trial.set_user_attr("links", _summary(mine[0]["run"], space.links))
                trial.set_user_attr("variation_values", [v.value for v in scores])
                study.tell(trial, score.value)
            status = study_status(study, space, opts, state, started)
            report.write_trials_csv(study, space, out_dir / "trials.csv")
            _write_status(out_dir, status)
            if on_progress is not None:
                on_progress(status)
        state = "reporting"
        _write_status(out_dir, study_status(study, space, opts, state, started))
        final = report.write_report(study, space, opts, out_dir, pool if opts.final_runs else None)
        state = "done"
        status = study_status(study, space, opts, state, started)
        status["final"] = final
        _write_status(out_dir, status)
        return status
    except KeyboardInterrupt:
        ctrl_c.hold()  # stopping: record it and stop the workers, whatever is pressed meanwhile
        state = "interrupted"
        _write_status(out_dir, study_status(study, space, opts, state, started))
        raise
    except BaseException:
        _write_status(out_dir, study_status(study, space, opts, "failed", started))
        raise
    finally:
        ctrl_c.hold()
        if pool is not None:
            pool.close()  # the workers of a batch in flight too: its trials are not waited for
