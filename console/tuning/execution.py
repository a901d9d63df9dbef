"""Where trials run: a local process pool (the default) or Ray tasks.

A trial is one experiment document (:meth:`console.tuning.space.TuneSpace.trial_doc`)
run headless; the worker returns its metrics.json run, or why it failed. A trial
that raises, runs past its timeout (SIGALRM inside the worker) or kills its worker
(a crash: the pool breaks, is rebuilt, and the unfinished trials are run again one
by one so that only the culprit is blamed) comes back as failed; the study goes on.
Both pools run the same function on the same documents, so for the same seeds they
give the same results (:mod:`console.tuning.study` asks and tells in batches, in
trial order, whatever finishes first). Closing a pool stops its workers at once, the
trials in progress included: that is how Ctrl-C of a study stops within moments.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

__all__ = ["Task", "LocalPool", "RayPool", "evaluate_experiment", "make_pool"]

_POLL_S = 0.5  # the longest the study's main thread waits on its trials between checks for Ctrl-C
_STOP_S = 5.0  # a worker that outlives SIGTERM this long is killed

Evaluate = Callable[[dict, "str | None"], dict]
"""evaluate(experiment_doc, out_dir or None) -> the metrics.json run of the tuned controller."""


@dataclass(frozen=True)
class Task:
    """One experiment run of one trial (``variation``: its index among the robust variations)."""

    trial: int
    variation: int
    doc: dict
    timeout_s: float
    out_dir: str | None = None  # keep its outputs (plots, recording) there


class _Timeout(Exception):
    pass


def _alarm(signum: int, frame: Any) -> None:
    raise _Timeout


def evaluate_experiment(doc: dict, out_dir: str | None) -> dict:
    """Run one experiment document; its (only) run of metrics.json. With ``out_dir``
    its plots, metrics.json and recording are written there."""
    from console.experiments.runner import run_experiment
    from console.experiments.schema import Experiment

    experiment = Experiment.model_validate(doc)
    if out_dir is not None:
        return run_experiment(experiment, Path(out_dir))["runs"][0]
    with tempfile.TemporaryDirectory(prefix="softarm-trial-") as tmp:
        return run_experiment(experiment, Path(tmp), record=False, plots=False)["runs"][0]


def run_task(evaluate: Evaluate, task: Task) -> dict:
    """In the worker: ``evaluate`` the task under its timeout; never raises."""
    t0 = time.perf_counter()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, task.timeout_s)
    try:
        run = evaluate(task.doc, task.out_dir)
        return {"status": "ok", "run": run, "wall_s": time.perf_counter() - t0}
    except _Timeout:
        return {"status": "failed", "error": f"timed out after {task.timeout_s:g} s", "wall_s": task.timeout_s}
    except Exception as err:  # noqa: BLE001 - recorded with the trial; the study goes on
        return {"status": "failed", "error": f"{type(err).__name__}: {err}", "wall_s": time.perf_counter() - t0}
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _crashed(task: Task, err: BaseException) -> dict:
    return {"status": "failed", "error": f"the worker died ({type(err).__name__}: {err})", "wall_s": None}


_ORPHAN_CHECK_S = 1.0  # how often a worker checks that its study is still there


def _init_worker() -> None:
    """In each worker: Ctrl-C is the study's to handle; and a worker whose study is gone
    (killed with SIGKILL or SIGTERM: no chance to stop its pool) exits within a second
    instead of running its trial on for nobody."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    study = os.getppid()

    def exit_when_orphaned() -> None:
        while os.getppid() == study:
            time.sleep(_ORPHAN_CHECK_S)
        os._exit(1)

    threading.Thread(target=exit_when_orphaned, name="softarm-trial-orphan-watch", daemon=True).start()


def _running(process: multiprocessing.process.BaseProcess) -> bool:
    try:
        return process.is_alive()
    except ValueError:  # closed by the pool: ended
        return False


class LocalPool:
    """``workers`` processes of this machine (spawned: a clean interpreter each)."""

    kind = "process pool"

    def __init__(self, workers: int, evaluate: Evaluate = evaluate_experiment) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers = workers
        self.evaluate = evaluate
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # the workers inherit it: one BLAS thread each
        self._executor = self._new()

    def _new(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker)

    def run(self, tasks: list[Task]) -> list[dict]:
        """Every task's result, in the order given."""
        futures = [self._executor.submit(run_task, self.evaluate, t) for t in tasks]
        # in short waits: Python runs signal handlers (Ctrl-C's KeyboardInterrupt) in the main
        # thread only, and a blocking wait there wakes only for a signal the kernel hands to that
        # thread, not for one it hands to another thread of the study (the pool's, the queue's)
        while wait(futures, timeout=_POLL_S).not_done:
            pass
        results: list[dict | None] = []
        broken = False
        for f in futures:
            try:
                results.append(f.result())
            except BrokenProcessPool:
                broken = True
                results.append(None)
        if broken:  # one task killed its worker: find it, one task at a time in a fresh pool
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = self._new()
            for i, task in enumerate(tasks):
                if results[i] is None:
                    try:
                        results[i] = self._executor.submit(run_task, self.evaluate, task).result()
                    except BrokenProcessPool as err:
                        results[i] = _crashed(task, err)
                        self._executor.shutdown(wait=False, cancel_futures=True)
                        self._executor = self._new()
        return results  # type: ignore[return-value]

    def close(self) -> None:
        """Stop the workers, a trial in progress included (Ctrl-C must not wait for it): SIGTERM,
        then SIGKILL for any still running a few seconds later."""
        processes = list((getattr(self._executor, "_processes", None) or {}).values())
        self._executor.shutdown(wait=False, cancel_futures=True)
        alive = [p for p in processes if _running(p)]
        for p in alive:
            p.terminate()
        # polled, not joined nor waited on by their sentinels: the pool's own thread reaps them
        # meanwhile and closes their sentinels
        deadline = time.monotonic() + _STOP_S
        while any(_running(p) for p in alive) and time.monotonic() < deadline:
            time.sleep(0.02)
        for p in alive:
            if _running(p):
                p.kill()


class RayPool:
    """The same tasks as Ray tasks, one CPU each, on the cluster at ``address``
    (``"local"``: start a local Ray instance with ``workers`` CPUs, as here)."""

    kind = "ray"

    def __init__(self, address: str, workers: int, evaluate: Evaluate = evaluate_experiment) -> None:
        try:
            import ray
        except ImportError:
            raise RuntimeError("--ray needs Ray: pip install 'softarm[ray]'") from None
        self._ray = ray
        self.workers = workers
        self.evaluate = evaluate
        env = {"env_vars": {"OPENBLAS_NUM_THREADS": "1"}}
        try:
            if address == "local":
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env=env,
                         configure_logging=False)
            else:
                ray.init(address=address, log_to_driver=False, runtime_env=env, configure_logging=False)
        except Exception as err:  # noqa: BLE001 - say where it failed to connect
            raise RuntimeError(f"cannot start or reach Ray at {address!r}: {err}") from err
        self._remote = ray.remote(num_cpus=1, max_retries=0)(run_task)

    def run(self, tasks: list[Task]) -> list[dict]:
        refs = [self._remote.remote(self.evaluate, t) for t in tasks]
        results = []
        for ref, task in zip(refs, tasks):
            try:
                results.append(self._ray.get(ref, timeout=task.timeout_s + 120.0))
            except self._ray.exceptions.GetTimeoutError as err:
                self._ray.cancel(ref, force=True)
                results.append(_crashed(task, err))
            except self._ray.exceptions.RayError as err:
                results.append(_crashed(task, err))
        return results

    def close(self) -> None:
        self._ray.shutdown()


def make_pool(workers: int, ray_address: str | None, evaluate: Evaluate = evaluate_experiment):
    return RayPool(ray_address, workers, evaluate) if ray_address else LocalPool(workers, evaluate)
