"""Gain-tuning studies launched from the console: ``/api/tuning``.

An operator picks one of the shipped space files (``console/tuning/spaces/<experiment>.toml``,
:data:`console.tuning.SPACES_DIR`), starts a study of it from the operator page or
``POST /api/tuning``, follows its trials, stops it (it is resumable: ``softarm tune`` keeps
the finished trials in ``study.db``) and, when it is done, loads the best gains it found
into the running controller (``POST /api/tuning/{id}/load-best``).

Each study is its own ``softarm tune`` process, started like the experiments of
:mod:`console.api_experiments` (:func:`~console.api_experiments.start_low_priority`:
``nice`` 10, one BLAS thread), never in the server's process. One study runs at a time
(a second is refused with 409), and its output folder is ``<recordings>/tuning/<id>``
(beside the recordings, as the presets and theta files are). Its progress, best trial and,
when done, the comparison of the defaults with the best are read off the ``tune.json``
the CLI rewrites after every batch of trials (what it holds is read leniently: a value of
the wrong type reads as unknown); studies an earlier server left in that folder are
listed too (a study cut off with its server reads "interrupted"), and ids go on after
theirs. A new study never lands in an old study's folder (``softarm tune`` would resume
the study it finds there): its folder is created when it starts, under the first id
whose folder does not exist yet (one left without a ``tune.json``, or one another server
on the same folder just claimed, is skipped).

Loading the best copies its ``best-preset.toml`` into the console's presets
(:class:`console.presets.PresetStore`) as ``tuned-<experiment>-<id>`` and applies it with
:func:`console.presets.load_preset`: a preset of another plant is refused with 422
(nothing changed, nothing kept); a study without a best preset yet gets 409. The operator
token (:mod:`console.access`) guards the POST routes like every other state-changing one.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import weakref
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, ConfigDict, Field, field_validator

from console.api_common import ErrorResponse, StrictInt
from console.api_experiments import start_low_priority
from console.presets import Preset, PresetError, PresetStore, load_preset
from console.runtime import Runtime
from console.tuning import SPACES_DIR

__all__ = ["TuningJobs", "tuning_router", "shipped_spaces", "StudyResponse", "TuningRequest",
           "NoBestPresetError", "MAX_TRIALS"]

MAX_TRIALS = 500
"""The most trials one study started from the console may have."""
StudyState = Literal["running", "reporting", "done", "interrupted", "failed"]
_ERROR_LINES = 15  # lines of the child's stderr kept for a failed study's error
_TQDM_RE = re.compile(r"^\s*trials:\s+\d+%\|")  # the CLI's progress bar: not an error line
_STOP_WAIT_S = 10.0  # close(): how long a study gets to record its state after SIGINT


def shipped_spaces() -> dict[str, Path]:
    """The shipped space files by name (a file's stem: the experiment it tunes), sorted."""
    return {p.stem: p for p in sorted(SPACES_DIR.glob("*.toml"))}


class NoBestPresetError(LookupError):
    """The study has written no ``best-preset.toml`` (yet): it runs, or it stopped before its report."""


@dataclass
class _Study:
    id: int
    space: str
    trials: int
    workers: int
    out_dir: Path
    proc: subprocess.Popen | None  # None: a study an earlier server left in the tuning folder
    started_s: float = field(default_factory=time.time)
    ended_s: float | None = None
    returncode: int | None = None  # set once the child has exited and its output is read
    stop_requested: bool = False
    stderr_tail: deque[str] = field(default_factory=lambda: deque(maxlen=_ERROR_LINES))

    @property
    def preset_name(self) -> str:
        """The name ``load-best`` saves the study's best preset under."""
        return f"tuned-{self.space}-{self.id}"

    def status(self) -> dict[str, Any]:
        """The CLI's ``tune.json`` ({} before its first batch, or if it does not read)."""
        try:
            doc = json.loads((self.out_dir / "tune.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}


class TrialSummary(BaseModel):
    trial: int = Field(description="the trial's number (0: the experiment's own values, the defaults)")
    value: float | None = Field(description="its objective (lower is better); null if not finite")
    params: dict[str, float] = Field(description="the searched keys and their values")
    feasible: bool | None = Field(None, description="whether it met the space's constraints (best only)")


class StudyResponse(BaseModel):
    id: int
    space: str = Field(description="the shipped space file it searches (its name: the experiment it tunes)")
    experiment: str = Field(description="the experiment tuned")
    controller: str | None = Field(description="the controller tuned (from tune.json)")
    objective: str | None = Field(description="what is minimized (from tune.json)")
    state: StudyState = Field(description="running, reporting (trials done, report being written), done, "
                              "interrupted (stopped: resumable) or failed")
    stop_requested: bool = Field(description="Stop was pressed (SIGINT sent); the state follows when it exits")
    trials_total: int
    trials_done: int = Field(description="trials finished, failed ones included")
    trials_failed: int
    workers: int
    best: TrialSummary | None = Field(description="the best trial so far")
    defaults: TrialSummary | None = Field(description="trial 0: the experiment's own gains")
    comparison: dict[str, Any] | None = Field(
        description="when done: per link, per metric, the full experiment's {defaults, best}")
    best_preset: bool = Field(description="whether best-preset.toml is written (load-best can run)")
    preset_name: str = Field(description="the preset name load-best saves it under")
    started_at: float = Field(description="wall time it started, s since the epoch")
    elapsed_s: float
    returncode: int | None
    error: str | None = Field(description="the last lines the study printed, when it failed")
    out_dir: str = Field(description="its folder: tune.json, study.db, trials.csv, plots, best-preset.toml")


class TuningRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"space": "king-louie-steps", "trials": 20, "workers": 2}]},
    )
    space: str = Field(description="a shipped space (GET /api/tuning/spaces)")
    trials: StrictInt = Field(20, ge=1, le=MAX_TRIALS, description="trials in all, the defaults (trial 0) included")
    workers: StrictInt = Field(min(2, os.cpu_count() or 1), ge=1, description="trials run at once (at most the CPUs)")

    @field_validator("space")
    @classmethod
    def _shipped(cls, value: str) -> str:
        known = shipped_spaces()
        if value not in known:
            raise ValueError(f"no tuning space {value!r}; shipped: {', '.join(known) or 'none'}")
        return value

    @field_validator("workers")
    @classmethod
    def _cpus(cls, value: int) -> int:
        cpus = os.cpu_count() or 1
        if value > cpus:
            raise ValueError(f"workers must be at most the {cpus} CPU(s) of this computer, got {value}")
        return value


class SpaceInfo(BaseModel):
    name: str = Field(description="what POST /api/tuning takes as space")
    experiment: str = Field(description="the shipped experiment it tunes")
    path: str = Field(description="the space file")


class LoadBestResponse(BaseModel):
    preset: str = Field(description="the preset it was saved as (GET /api/presets/{name})")
    plant: str
    controller: str
    weights: dict[str, Any] = Field(description="the MPC weights now in use, one value per joint")
    law: str | None
    adaptive_gains: dict[str, Any] | None


class TuningJobs:
    """The tuning studies of one server: start, follow, stop, at most one running at a time.

    Args:
        tuning_dir: each study writes into ``tuning_dir/<id>`` (studies found there are listed).
        command: the program that runs a study (default: this Python's ``console.cli tune``).
    """

    def __init__(self, tuning_dir: Path, command: list[str] | None = None) -> None:
        self._dir = Path(tuning_dir)
        self._command = command or [sys.executable, "-m", "console.cli", "tune"]
        self._lock = threading.Lock()
        self._studies: dict[int, _Study] = {s.id: s for s in self._found_on_disk()}
        self._next_id = max(self._studies, default=0) + 1
        _LIVE.add(self)  # no study outlives the console, whoever created these jobs (see _close_all)

    @property
    def folder(self) -> Path:
        return self._dir

    def _found_on_disk(self) -> list[_Study]:
        """Studies an earlier server left in the tuning folder (numbered folders with a tune.json)."""
        if not self._dir.is_dir():
            return []
        found = []
        for path in self._dir.iterdir():
            if not (path.name.isdigit() and path.is_dir() and (path / "tune.json").is_file()):
                continue
            probe = _Study(int(path.name), "", 0, 0, path, None)
            status = probe.status()
            try:
                probe.space = Path(str(status["experiment"])).stem
                probe.trials, probe.workers = int(status["trials_total"]), int(status.get("workers", 1))
                probe.ended_s = (path / "tune.json").stat().st_mtime
                probe.started_s = probe.ended_s - float(status.get("elapsed_s", 0.0))
            except (KeyError, TypeError, ValueError, OSError):
                continue
            found.append(probe)
        return found

    def start(self, space: str, trials: int, workers: int) -> _Study:
        """Start a study of shipped ``space`` (validated by :class:`TuningRequest`).

        Raises:
            LookupError: not a shipped space.
            RuntimeError: a study is running already.
        """
        spaces = shipped_spaces()
        if space not in spaces:
            raise LookupError(f"no tuning space {space!r}; shipped: {', '.join(spaces)}")
        with self._lock:
            running = [s for s in self._studies.values() if s.returncode is None and s.proc is not None]
            if running:
                raise RuntimeError(f"study {running[0].id} of {running[0].space!r} is running; "
                                   "wait for it or stop it")
            study_id, out = self._claim_folder()
            args = [*self._command, space, "--space", str(spaces[space]), "--trials", str(trials),
                    "--workers", str(workers), "--out", str(out)]
            proc = start_low_priority(args)
            study = self._studies[study_id] = _Study(study_id, space, trials, workers, out, proc)
        threading.Thread(target=self._follow, args=(study,), daemon=True, name=f"tuning-{study_id}").start()
        return study

    def _claim_folder(self) -> tuple[int, Path]:
        """The next study id whose folder does not exist, and that folder, created now (so that
        it is this study's alone: ``softarm tune`` resumes whatever study it finds in its --out)."""
        self._dir.mkdir(parents=True, exist_ok=True)
        while True:
            study_id = self._next_id
            self._next_id += 1
            out = self._dir / str(study_id)
            try:
                out.mkdir()
            except FileExistsError:
                continue
            return study_id, out

    def _follow(self, study: _Study) -> None:
        """Collect the child's output until it exits; keep the last lines that are not its progress bar."""
        assert study.proc is not None
        _stdout, stderr = study.proc.communicate()
        lines = [part for part in re.split(r"[\r\n]", stderr or "") if part.strip() and not _TQDM_RE.match(part)]
        with self._lock:
            study.stderr_tail.extend(lines)
            study.ended_s = time.time()
            study.returncode = study.proc.returncode

    def get(self, study_id: int) -> _Study:
        with self._lock:
            study = self._studies.get(study_id)
        if study is None:
            raise KeyError(study_id)
        return study

    def studies(self) -> list[_Study]:
        with self._lock:
            return sorted(self._studies.values(), key=lambda s: s.id)

    def stop(self, study_id: int) -> _Study:
        """Interrupt a running study (SIGINT: it records its trials and exits, resumable); a
        finished one is left as it is. Returns at once; the state follows when it has exited."""
        study = self.get(study_id)
        with self._lock:
            if study.proc is None or study.returncode is not None:
                return study
            study.stop_requested = True
        try:
            study.proc.send_signal(signal.SIGINT)
        except ProcessLookupError:
            pass  # it exited meanwhile
        return study

    def load_best(self, study_id: int, runtime: Runtime, store: PresetStore) -> Preset:
        """Copy the study's ``best-preset.toml`` into ``store`` as :attr:`_Study.preset_name`
        and apply it to ``runtime``; the :class:`console.presets.Preset` applied.

        Raises:
            KeyError: no such study. NoBestPresetError: it has no best-preset.toml yet.
            PresetError: the preset does not fit ``runtime`` (another plant...): nothing
                changed and the copy is removed again.
        """
        study = self.get(study_id)
        source = study.out_dir / "best-preset.toml"
        state = _state(study, study.status())
        if state != "done" or not source.is_file():
            raise NoBestPresetError(f"study {study_id} has no best preset yet (it is {state}); "
                                    "it writes best-preset.toml when it is done")
        target = store.path(study.preset_name)
        existed = target.exists()
        store.folder.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.tmp")
        tmp.write_bytes(source.read_bytes())
        tmp.replace(target)  # atomic: the preset list never shows half a file
        try:
            return load_preset(runtime, store, study.preset_name)
        except PresetError:
            if not existed:
                target.unlink(missing_ok=True)
            raise

    def close(self) -> None:
        """Stop every running study (the server is shutting down): SIGINT, then SIGKILL after 10 s."""
        for study in self.studies():
            if study.proc is None or study.proc.poll() is not None:
                continue
            self.stop(study.id)
            try:
                study.proc.wait(timeout=_STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                study.proc.kill()
                study.proc.wait()


_LIVE: weakref.WeakSet[TuningJobs] = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    """At exit, stop the studies of every :class:`TuningJobs` still alive (``softarm serve``
    stops its experiments itself; its studies are stopped here, as are those of a test's app)."""
    for jobs in list(_LIVE):
        jobs.close()


def _state(study: _Study, status: dict[str, Any]) -> StudyState:
    """The study's state: the child's while it runs (tune.json's), else by how it ended."""
    written = status.get("state")
    if written not in get_args(StudyState):
        written = None  # a tune.json of another version, or a damaged one: as if it said nothing
    if study.proc is None:  # an earlier server's: one that was running then was cut off with it
        return "interrupted" if written in ("running", "reporting", None) else written
    if study.returncode is None:
        return "reporting" if written == "reporting" else "running"
    if study.returncode == 0 and written == "done":
        return "done"
    if study.stop_requested or written == "interrupted" or study.returncode in (130, -signal.SIGINT):
        return "interrupted"
    return "failed"


def _finite(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _count(value: Any, default: int = 0) -> int:
    """A count from tune.json (``default`` when it is not an integer there)."""
    return value if isinstance(value, int) and not isinstance(value, bool) else default


def _text(value: Any) -> str | None:
    """A name from tune.json (None when it is not a string there)."""
    return value if isinstance(value, str) else None


def _trial(doc: Any) -> TrialSummary | None:
    """A trial of tune.json, its values read leniently (a file another server or a crash
    left may hold anything); None when it names no trial."""
    if not isinstance(doc, dict) or _count(doc.get("trial"), -1) < 0:
        return None
    params = doc.get("params") if isinstance(doc.get("params"), dict) else {}
    feasible = doc.get("feasible")
    return TrialSummary(trial=doc["trial"], value=_finite(doc.get("value")),
                        params={str(k): float(v) for k, v in params.items() if _finite(v) is not None},
                        feasible=feasible if isinstance(feasible, bool) else None)


def _clean(value: Any) -> Any:
    """A JSON-safe copy: NaN and infinities become null (the comparison may hold them)."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _response(study: _Study) -> StudyResponse:
    status = study.status()
    state = _state(study, status)
    final = status.get("final") if state == "done" else None
    comparison = final.get("comparison") if isinstance(final, dict) else None
    error = None
    if state == "failed":
        error = "\n".join(study.stderr_tail) or f"softarm tune exited with {study.returncode}"
    return StudyResponse(
        id=study.id, space=study.space, experiment=str(status.get("experiment", study.space)),
        controller=_text(status.get("controller")), objective=_text(status.get("objective")), state=state,
        stop_requested=study.stop_requested, trials_total=_count(status.get("trials_total"), study.trials),
        trials_done=_count(status.get("trials_done")), trials_failed=_count(status.get("trials_failed")),
        workers=study.workers, best=_trial(status.get("best")), defaults=_trial(status.get("defaults")),
        comparison=_clean(comparison) if isinstance(comparison, dict) and comparison else None,
        best_preset=state == "done" and (study.out_dir / "best-preset.toml").is_file(),
        preset_name=study.preset_name, started_at=study.started_s,
        elapsed_s=(study.ended_s or time.time()) - study.started_s, returncode=study.returncode,
        error=error, out_dir=str(study.out_dir),
    )


_NO_STUDY = {404: {"model": ErrorResponse, "description": "no such study"}}


def tuning_router(jobs: TuningJobs, runtime: Runtime, presets: PresetStore) -> APIRouter:
    """``/api/tuning``: the shipped spaces; start, follow and stop studies; load a study's best
    gains into ``runtime`` (saved as a preset in ``presets``)."""
    router = APIRouter(tags=["tuning"])

    def study_of(study_id: int) -> _Study:
        try:
            return jobs.get(study_id)
        except KeyError:
            raise HTTPException(404, f"no tuning study {study_id}") from None

    @router.get("/api/tuning/spaces", response_model=list[SpaceInfo])
    def spaces() -> list[SpaceInfo]:
        """The shipped space files (``console/tuning/spaces``), each named after the experiment it tunes."""
        return [SpaceInfo(name=name, experiment=name, path=str(path)) for name, path in shipped_spaces().items()]

    @router.get("/api/tuning", response_model=list[StudyResponse])
    def list_studies() -> list[StudyResponse]:
        """Every study in the tuning folder (this server's and earlier ones'), oldest first."""
        return [_response(study) for study in jobs.studies()]

    @router.post("/api/tuning", response_model=StudyResponse, status_code=202,
                 responses={409: {"model": ErrorResponse, "description": "a study is running"},
                            422: {"model": ErrorResponse, "description": "an unknown space, trials outside "
                                  f"1..{MAX_TRIALS} or more workers than CPUs (each an integer); nothing started"}})
    def start(body: TuningRequest) -> StudyResponse:
        """Start a study of a shipped space in its own low-priority ``softarm tune`` process; follow
        it at GET /api/tuning/{id}. An unknown space, trials outside 1..500 or more workers than
        CPUs: 422, nothing started; 409 while another study runs."""
        try:
            return _response(jobs.start(body.space, body.trials, body.workers))
        except LookupError as err:  # the request model checks the space already; kept for direct callers
            raise HTTPException(422, str(err)) from None
        except RuntimeError as err:
            raise HTTPException(409, str(err)) from None

    @router.get("/api/tuning/{study_id}", response_model=StudyResponse, responses=_NO_STUDY)
    def study(study_id: int) -> StudyResponse:
        """A study's state, trials, best so far against the defaults and, when done, the comparison
        of the full experiment with both; the last lines it printed if it failed."""
        return _response(study_of(study_id))

    @router.post("/api/tuning/{study_id}/stop", response_model=StudyResponse, responses=_NO_STUDY)
    def stop(study_id: int) -> StudyResponse:
        """Interrupt a running study (SIGINT): it keeps its finished trials (state "interrupted"
        once it has exited; ``softarm tune`` with the same --out resumes it). A finished one is left."""
        study_of(study_id)
        return _response(jobs.stop(study_id))

    @router.post("/api/tuning/{study_id}/load-best", response_model=LoadBestResponse,
                 responses={**_NO_STUDY,
                            409: {"model": ErrorResponse, "description": "the study has no best preset yet"},
                            422: {"model": ErrorResponse, "description": "the preset does not fit the running "
                                  "plant (another plant...); nothing changed"}})
    def load_best(study_id: int) -> LoadBestResponse:
        """Save the study's best-preset.toml as preset ``tuned-<experiment>-<id>`` and apply it (its
        mode, weights and adaptive gains, from the next control tick)."""
        study_of(study_id)
        try:
            preset = jobs.load_best(study_id, runtime, presets)
        except NoBestPresetError as err:
            raise HTTPException(409, str(err)) from None
        except PresetError as err:
            raise HTTPException(422, str(err)) from None
        return LoadBestResponse(preset=preset.name, plant=preset.plant, controller=preset.controller,
                                weights=preset.weights, law=preset.law, adaptive_gains=preset.adaptive_gains)

    return router

