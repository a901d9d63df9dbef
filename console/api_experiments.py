"""Headless experiments launched from the console: ``/api/experiments``.

An operator starts one of the shipped experiments (``softarm experiment --list``)
from the operator page or ``POST /api/experiments/{name}``, follows its
progress and reads its table (ours beside the thesis's) when it is done.

Each experiment runs as its own ``softarm experiment`` process at a lower
priority (``nice`` 10, one BLAS thread), never in the server's process: an
experiment simulates thousands of controller steps as fast as it can, and in
the server it would take the GIL from the real-time loop. One experiment runs
at a time (a second is refused with 409: the machine has few cores and the
live loop comes first). Each job writes into its own folder,
``<recordings>/experiments/<name>/<start time>-job<id>`` (the job's ``out_dir``),
as from the command line (metrics.json, plots, recordings), and reads its table and
metrics from there: a later run of the same experiment never overwrites an earlier
one's. Progress is read off the child's tqdm bars.

Runs started here are bounded (the command line is not): at most
:data:`MAX_API_DURATION_S` of simulated time per run (``duration_s``,
``adaptation.warmup_s``, ``tuning.duration_s``) and control rates of at most
:data:`MAX_API_RATE_HZ` (the experiment's and each controller's ``rate_hz``; the
model-accuracy prediction step at least its period), with at most
:data:`~console.experiments.schema.MAX_OVERRIDES` overrides: a request beyond them is
refused with 422 before any process starts.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, ConfigDict, Field

from console.api_common import ErrorResponse
from console.experiments.schema import (
    MAX_OVERRIDE_CHARS,
    MAX_OVERRIDES,
    Experiment,
    ExperimentError,
    load_experiment,
    named_experiments,
)

__all__ = ["ExperimentJobs", "experiments_router", "JobResponse", "start_low_priority", "check_api_bounds",
           "MAX_API_DURATION_S", "MAX_API_RATE_HZ"]

MAX_API_DURATION_S = 600.0
"""The most simulated time one run of an experiment started from the console may take, s
(the longest shipped, pick-and-place, runs 270 s after a 120 s warm-up)."""
MAX_API_RATE_HZ = 1000.0
"""The highest control rate an experiment started from the console may ask for, Hz (the
thesis runs at 100 to 300 Hz; the simulated plant integrates at 1 kHz)."""

JobState = Literal["running", "done", "failed", "cancelled"]
_PROGRESS_RE = re.compile(r"^\s*(.*?):\s*(\d+)%\|")  # tqdm: "     ct-mpc:  45%|####  | 450/1000 ..."
_OUTPUT_LIMIT = 20_000  # characters of the child's output kept (its table is far shorter)


@dataclass
class _Job:
    id: int
    name: str
    overrides: list[str]
    out_dir: Path
    proc: subprocess.Popen
    started_s: float = field(default_factory=time.time)
    ended_s: float | None = None
    state: JobState = "running"
    label: str = ""
    percent: int = 0
    stdout: str = ""
    stderr: str = ""


class JobResponse(BaseModel):
    id: int
    name: str = Field(description="the experiment (a shipped name)")
    overrides: list[str] = Field(description="the --set KEY=VALUE overrides it runs with")
    state: JobState
    progress_label: str = Field(description="the run the child is on (its progress bar's label)")
    progress_percent: int = Field(description="how far that run is, %")
    started_at: float = Field(description="wall time it started, s since the epoch")
    elapsed_s: float
    returncode: int | None
    table: str | None = Field(description="the experiment's table (ours beside the thesis's), when done")
    error: str | None = Field(description="what the experiment printed on failure")
    out_dir: str = Field(description="its own folder, where its metrics.json, plots and recordings go "
                         "(<recordings>/experiments/<name>/<start time>-job<id>)")
    metrics: dict | None = Field(description="its metrics.json, when done")


class ExperimentRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"set": ["duration_s=8"]}, {}]})
    set: list[Annotated[str, Field(max_length=MAX_OVERRIDE_CHARS)]] = Field(
        default_factory=list, max_length=MAX_OVERRIDES,
        description=f"overrides by dotted path, as `softarm experiment --set`, e.g. [\"duration_s=8\"] (at most "
        f"{MAX_OVERRIDES}, of at most {MAX_OVERRIDE_CHARS} characters; at most {MAX_API_DURATION_S:g} s and "
        f"{MAX_API_RATE_HZ:g} Hz)",
    )


def check_api_bounds(experiment: Experiment) -> None:
    """Raise ValueError naming the key when ``experiment`` runs longer than
    :data:`MAX_API_DURATION_S` (one of its runs), faster than :data:`MAX_API_RATE_HZ`, or reads
    a theta file the request names: the bounds of a run started from the console
    (``softarm experiment`` has none)."""
    durations = {"duration_s": experiment.duration_s, "adaptation.warmup_s": experiment.adaptation.warmup_s,
                 "tuning.duration_s": experiment.tuning.duration_s}
    for key, value in durations.items():
        if value is not None and value > MAX_API_DURATION_S:
            raise ValueError(f"{key} = {value:g} s: an experiment started from the console runs at most "
                             f"{MAX_API_DURATION_S:g} s (use `softarm experiment` for longer runs)")
    rates = {"rate_hz": experiment.rate_hz}
    rates |= {f"controllers.{i}.rate_hz": c.rate_hz for i, c in enumerate(experiment.controllers)}
    for key, value in rates.items():
        if value is not None and value > MAX_API_RATE_HZ:
            raise ValueError(f"{key} = {value:g} Hz: an experiment started from the console runs at most "
                             f"{MAX_API_RATE_HZ:g} Hz (use `softarm experiment` for faster rates)")
    if experiment.adaptation.theta_file is not None:  # a path of the server's choosing, not a client's
        raise ValueError("adaptation.theta_file: an experiment started from the console reads no file named by the "
                         "request (use `softarm experiment --set adaptation.theta_file=...`)")
    step_s = experiment.model_accuracy.step_s
    if step_s < 1.0 / MAX_API_RATE_HZ:
        raise ValueError(f"model_accuracy.step_s = {step_s:g} s: an experiment started from the console steps "
                         f"at least {1.0 / MAX_API_RATE_HZ:g} s ({MAX_API_RATE_HZ:g} Hz)")


class ExperimentJobs:
    """The experiment processes of one server: start, follow, cancel, at most one at a time.

    Args:
        recordings_dir: each job's outputs go to a folder of its own in ``recordings_dir/experiments/<name>``.
        command: the program that runs an experiment (default: this Python's ``console.cli``).
    """

    def __init__(self, recordings_dir: Path, command: list[str] | None = None) -> None:
        self._recordings_dir = Path(recordings_dir)
        self._command = command or [sys.executable, "-m", "console.cli", "experiment"]
        self._lock = threading.Lock()
        self._jobs: dict[int, _Job] = {}
        self._next_id = 1

    def start(self, name: str, overrides: list[str]) -> _Job:
        """Start experiment ``name`` with ``overrides``.

        Raises:
            LookupError: not a shipped experiment.
            ValueError: an override the experiment refuses, or one beyond the console's bounds
                (:func:`check_api_bounds`); checked here, before any process.
            RuntimeError: an experiment is running already.
        """
        known = named_experiments()
        if name not in known:
            raise LookupError(f"no experiment {name!r}; shipped: {', '.join(known)}")
        try:
            experiment = load_experiment(name, overrides)  # a bad override is answered now, not by a dead child
        except ExperimentError as err:
            raise ValueError(str(err)) from None
        check_api_bounds(experiment)
        with self._lock:
            running = [j for j in self._jobs.values() if j.state == "running"]
            if running:
                raise RuntimeError(
                    f"experiment {running[0].name!r} (job {running[0].id}) is running; wait for it or cancel it"
                )
            job_id = self._next_id
            self._next_id += 1
            out = self._job_folder(name, job_id)
            args = [*self._command, name, "--out", str(out)]
            for override in overrides:
                args += ["--set", override]
            proc = start_low_priority(args)
            job = self._jobs[job_id] = _Job(job_id, name, list(overrides), out, proc)
        threading.Thread(target=self._follow_stderr, args=(job,), daemon=True, name=f"experiment-{job_id}").start()
        threading.Thread(target=self._follow_stdout, args=(job,), daemon=True).start()
        return job

    def _job_folder(self, name: str, job_id: int) -> Path:
        """A new folder of its own for job ``job_id`` of experiment ``name``, created here:
        ``<recordings>/experiments/<name>/<start time>-job<id>`` (a suffix if that exists,
        e.g. from an earlier server whose job ids started at 1 too)."""
        parent = self._recordings_dir / "experiments" / name
        parent.mkdir(parents=True, exist_ok=True)
        stem = f"{time.strftime('%Y%m%d-%H%M%S')}-job{job_id}"
        for attempt in range(1000):
            out = parent / (stem if attempt == 0 else f"{stem}-{attempt}")
            try:
                out.mkdir()
                return out
            except FileExistsError:
                continue
        raise RuntimeError(f"no free job folder under {parent}")

    def _follow_stdout(self, job: _Job) -> None:
        assert job.proc.stdout is not None
        for line in job.proc.stdout:
            job.stdout = (job.stdout + line)[-_OUTPUT_LIMIT:]

    def _follow_stderr(self, job: _Job) -> None:
        """Read the child's tqdm bars (carriage-return separated) until it exits."""
        assert job.proc.stderr is not None
        buffer = ""
        while True:
            chunk = job.proc.stderr.read(256)
            if not chunk:
                break
            buffer += chunk
            *parts, buffer = re.split(r"[\r\n]", buffer)
            for part in parts:
                match = _PROGRESS_RE.match(part)
                if match:
                    job.label, job.percent = match[1].strip(), int(match[2])
                elif part.strip():
                    job.stderr = (job.stderr + part + "\n")[-_OUTPUT_LIMIT:]
        code = job.proc.wait()
        with self._lock:
            job.ended_s = time.time()
            if job.state == "running":
                job.state = "done" if code == 0 else "failed"

    def get(self, job_id: int) -> _Job:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise KeyError(job_id)
        return job

    def jobs(self) -> list[_Job]:
        with self._lock:
            return sorted(self._jobs.values(), key=lambda j: j.id)

    def cancel(self, job_id: int) -> _Job:
        """Stop a running job (SIGTERM, then SIGKILL after 5 s); a finished one is left as it is."""
        job = self.get(job_id)
        with self._lock:
            if job.state != "running":
                return job
            job.state = "cancelled"
        job.proc.terminate()
        try:
            job.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            job.proc.kill()
        return job

    def close(self) -> None:
        """Stop every running experiment (the server is shutting down)."""
        for job in self.jobs():
            if job.state == "running":
                self.cancel(job.id)


def start_low_priority(args: list[str]) -> subprocess.Popen:
    """Start ``args`` as a background child of the console: ``nice`` 10, one BLAS thread,
    unbuffered Python output, stdout and stderr piped (text), SIGINT at its default
    (a console started with SIGINT ignored would otherwise pass that on: the child then
    could not be interrupted). Shared with :mod:`console.api_tuning`."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        preexec_fn=_lower_priority if os.name == "posix" else None,
    )


def _lower_priority() -> None:
    os.nice(10)
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _response(job: _Job) -> JobResponse:
    done = job.state == "done"
    metrics = None
    if done:
        try:
            metrics = json.loads((job.out_dir / "metrics.json").read_text())
        except (OSError, ValueError):
            metrics = None
    table = job.stdout.split("\nwrote ")[0].strip() if done else None
    return JobResponse(
        id=job.id, name=job.name, overrides=job.overrides, state=job.state,
        progress_label=job.label, progress_percent=100 if done else job.percent,
        started_at=job.started_s, elapsed_s=(job.ended_s or time.time()) - job.started_s,
        returncode=job.proc.returncode, table=table,
        error=(job.stderr.strip() or job.stdout.strip() or None) if job.state == "failed" else None,
        out_dir=str(job.out_dir), metrics=metrics,
    )


_NO_JOB = {404: {"model": ErrorResponse, "description": "no such job"}}


def experiments_router(jobs: ExperimentJobs) -> APIRouter:
    """``/api/experiments``: list the shipped experiments, start one, follow and cancel jobs."""
    router = APIRouter(tags=["experiments"])

    @router.get("/api/experiments", response_model=list[str])
    def experiments() -> list[str]:
        """The shipped experiments (`softarm experiment --list`)."""
        return list(named_experiments())

    @router.post("/api/experiments/{name}", response_model=JobResponse, status_code=202,
                 responses={404: {"model": ErrorResponse, "description": "no such experiment"},
                            409: {"model": ErrorResponse, "description": "one is running"},
                            422: {"model": ErrorResponse, "description": "a bad override, or one beyond the "
                                  "console's bounds (duration, rate); nothing started"}})
    def start(name: str, body: ExperimentRequest | None = None) -> JobResponse:
        """Start a shipped experiment in its own low-priority process, writing into a folder of
        its own (``out_dir``); follow it at GET /api/experiments/jobs/{id}. 409 while another
        runs; a bad override, or a run longer than 600 s or faster than 1000 Hz: 422."""
        try:
            job = jobs.start(name, body.set if body is not None else [])
        except LookupError as err:
            raise HTTPException(404, str(err)) from None
        except RuntimeError as err:
            raise HTTPException(409, str(err)) from None
        return _response(job)

    @router.get("/api/experiments/jobs", response_model=list[JobResponse])
    def list_jobs() -> list[JobResponse]:
        """Every experiment started since the server started, oldest first."""
        return [_response(job) for job in jobs.jobs()]

    @router.get("/api/experiments/jobs/{job_id}", response_model=JobResponse, responses=_NO_JOB)
    def job(job_id: int) -> JobResponse:
        """A job's state, progress and, when done, its table and metrics."""
        try:
            return _response(jobs.get(job_id))
        except KeyError:
            raise HTTPException(404, f"no experiment job {job_id}") from None

    @router.delete("/api/experiments/jobs/{job_id}", response_model=JobResponse, responses=_NO_JOB)
    def cancel(job_id: int) -> JobResponse:
        """Cancel a running job (its process is stopped); a finished one is left as it is."""
        try:
            return _response(jobs.cancel(job_id))
        except KeyError:
            raise HTTPException(404, f"no experiment job {job_id}") from None

    return router
