"""Live rerun recordings of the console: every run is written to ``recordings/`` as it happens.

A *run* is one plant under one control mode, from the moment it starts until the
plant, the mode or the plant's clock changes (a plant switch, a controller switch,
a plant reset: each starts a new run in a new file, and the old one is finished
cleanly). Each run goes to ``<dir>/<YYYYmmdd-HHMMSS>-<plant>-<controller>.rrd``
(local time of its start; ``-2``, ``-3``, ... when that name is taken), in the
entity layout of :mod:`console.recording_layout` (the one list of paths; the operator's
guide's "Recordings" table says what each holds), so ``softarm recordings list|show|compare``,
:func:`~console.recording.recording_summary` and
:func:`~console.recording.recording_metrics` read live recordings as they read the
experiments'. Each file starts with its blueprint (:mod:`console.recording_blueprint`) and
the arm's meshes, once and compactly (:mod:`console.recording_scene`); a row is written per
control tick, or per physics step the loop reads (``rate="physics"``); the retention policy
(:mod:`console.retention`) removes old recordings from the writer thread.

Threads. The runtime's loop thread calls :class:`LoopFeed` once per row; the feed
detects what changed (by identity: new gains, goal, law, payload, e-stop, fault
counts) and hands the row to :meth:`RunRecorder.append`, which copies it into a
preallocated numpy block under a lock held for the copy only (a few microseconds;
no allocation but when a block is full, no I/O, no rerun call). A background
writer thread swaps the block out every ``flush_period_s`` (0.25 s) and writes it
with ``send_columns`` (one call per entity), then flushes the stream to disk, so a
process killed with SIGKILL loses at most the last quarter second: rerun's
``.rrd`` is a sequence of self-contained messages, and
:mod:`console.recording` reads a file cut off inside its last message up to the
message before.

Failures never reach the control loop: an error while writing (a full disk, a
folder that cannot be created, a rerun error) is logged once, counted in
:meth:`RunRecorder.status`, and recording stops (rows are then dropped and
counted); the loop goes on. Recording also stops before the disk is full (less
than ``min_free_bytes`` left).

Live metrics: the writer keeps the very arrays it wrote of plant/q_deg and
goal/q_deg (and their integer-ns times) for the current run, and
:meth:`RunRecorder.live_metrics` computes :func:`console.recording.series_metrics`
on them: the numbers :func:`~console.recording.recording_metrics` recomputes from
the file, as of the last flush.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime as _dt
import json
import logging
import math
import re
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from console.loop.events import deg_list, weights_text
from console.recording_layout import (
    COMMAND,
    DEADLINE_MISSES,
    GOAL,
    INERTIA,
    META_RUN,
    OMEGA,
    P_MINUS,
    P_PLUS,
    PAYLOAD,
    Q_REF,
    QD,
    SERIES_BY_ENTITY,
    STEP_TIME,
    THETA,
    TICK_LATENCY,
    TIMELINE,
    Q,
    RecordingContents,
    Series,
    event_entity,
    ghost_transform_entity,
    transform_entity,
)
from console.retention import RetentionPolicy, apply_retention

__all__ = [
    "DEFAULT_RECORDINGS_DIR",
    "RECORDING_NAME",
    "RunSpec",
    "RecorderStatus",
    "RunRecorder",
    "LoopFeed",
    "RECORD_RATES",
    "recording_file_name",
]

logger = logging.getLogger(__name__)

DEFAULT_RECORDINGS_DIR = Path("recordings")
"""Where live recordings land by default (relative to the working directory)."""
RECORDING_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,79}\.rrd")  # console.safe_names: 80 at most
"""What a recording's file name looks like (the API accepts nothing else)."""

FLUSH_PERIOD_S = 0.25
"""How often the writer writes the rows gathered since its last pass and flushes them to disk."""
BLOCK_ROWS = 512
"""Rows per preallocated block (1.7 s at 300 Hz: a writer pass takes about 75)."""
MAX_PENDING_ROWS = 600_000
"""Rows kept for a writer that does not keep up (about half an hour at 300 Hz); beyond, rows are dropped."""
MAX_LIVE_ROWS = 4_000_000
"""Rows of q and goal kept for the live metrics (3.7 h at 300 Hz); a longer run's live metrics stop there."""
TRANSFORM_RATE_HZ = 30.0
"""Joint transforms for the 3D view, at most this often (sim time)."""
MIN_FREE_BYTES = 64 * 1024 * 1024
"""Recording stops when the disk has less room than this."""
RETENTION_PERIOD_S = 60.0
"""How often (wall time) the writer applies the retention policy during a run (and at each new file)."""
RECORD_RATES = ("control", "physics")
"""What a row is: one per control tick (and, without ticks, at the control rate), or one per physics
step the loop reads (its ticks' rows among them)."""
_MAX_EVENTS_PER_RUN_PASS = 10_000  # a flood of events (a fault at every tick) is cut here and counted


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-") or "x"


def recording_file_name(started_wall_s: float, plant: str, controller: str) -> str:
    """``<YYYYmmdd-HHMMSS>-<plant>-<controller>.rrd`` for a run started at ``started_wall_s`` (local time)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(started_wall_s))
    return f"{stamp}-{_slug(plant)}-{_slug(controller)}.rrd"


@dataclass(frozen=True)
class RunSpec:
    """What a run is: the plant, the mode and the columns its rows have.

    Attributes:
        plant, controller: names (the controller is the mode: "open-loop", "ct-mpc", ...).
        joint_names, input_names: the plant's joints and inputs (the series' names).
        pressures: whether rows carry chamber pressures (the pneumatic plants).
        adapted_links: the adapted joints of an adaptive mode (q_ref, Omega columns).
        theta_names: one name per adapted parameter (theta columns).
        estimator: whether rows carry an inertia estimate.
        urdf_path: the arm's URDF for the 3D view (None: no 3D view).
        control_rate_hz: rows per second of sim time (the control rate).
        law: the adaptive law at the start (None unless adaptive).
        started_wall_s: wall-clock time (``time.time()``) of the start, for the file name.
        previous: "plant/controller" of the run before, for the run's first event.
        extra: more fields for meta/run (e.g. the seed).
        weights: the MPC weights at the start (a pydantic model; meta/run's ``weights_at_start``,
            what ``softarm recordings compare`` shows), or None.
        record_rate: what a row is (:data:`RECORD_RATES`).
    """

    plant: str
    controller: str
    joint_names: tuple[str, ...]
    input_names: tuple[str, ...]
    pressures: bool
    adapted_links: tuple[str, ...] = ()
    theta_names: tuple[str, ...] = ()
    estimator: bool = False
    urdf_path: Path | None = None
    control_rate_hz: float | None = None
    law: str | None = None
    started_wall_s: float = 0.0
    previous: str | None = None
    extra: dict = field(default_factory=dict)
    weights: Any = None
    record_rate: str = "control"

    def meta(self, name: str) -> dict:
        """The meta/run document of this run (what ``softarm recordings show`` prints)."""
        started = _dt.datetime.fromtimestamp(self.started_wall_s).astimezone().isoformat(timespec="seconds")
        doc = {
            "kind": "live",
            "recording": name,
            "plant": self.plant,
            "controller": self.controller,
            "label": "live",
            "started_at": started,
            "joint_names": list(self.joint_names),
            "input_names": list(self.input_names),
            "control_rate_hz": self.control_rate_hz,
            "record_rate": self.record_rate,
            "previous_run": self.previous,
        }
        if self.weights is not None:
            try:
                doc["weights_at_start"] = self.weights.model_dump(mode="json")
            except Exception:  # noqa: BLE001 - not a pydantic model: left out
                pass
        if self.adapted_links:
            doc.update(law=self.law, adapted_links=list(self.adapted_links), theta_names=list(self.theta_names))
        doc.update(self.extra)
        return doc


class _Layout:
    """Where each quantity sits in a row of a block (one float64 row per sample)."""

    def __init__(self, spec: RunSpec) -> None:
        n, nu = len(spec.joint_names), len(spec.input_names)
        n_p = n if spec.pressures else 0
        n_a, n_t, n_i = len(spec.adapted_links), len(spec.theta_names), int(spec.estimator)
        offset = 0

        def take(width: int) -> slice:
            nonlocal offset
            s = slice(offset, offset + width)
            offset += width
            return s

        self.t = take(1)
        self.q, self.qd, self.pp, self.pm, self.goal = take(n), take(n), take(n_p), take(n_p), take(n)
        self.u, self.step, self.latency, self.payload = take(nu), take(1), take(1), take(1)
        self.q_ref, self.omega, self.theta, self.inertia = take(n_a), take(n_a), take(n_t), take(n_i)
        self.width = offset
        self.n, self.n_a, self.n_t, self.n_i = n, n_a, n_t, n_i
        # (series, slice of the row): the layout of console.recording_layout; a series in degrees
        # is held in rad in the row
        entities: list[tuple[Series, slice]] = [
            (Q, self.q), (QD, self.qd), (P_PLUS, self.pp), (P_MINUS, self.pm), (PAYLOAD, self.payload),
            (GOAL, self.goal), (COMMAND, self.u), (STEP_TIME, self.step), (TICK_LATENCY, self.latency),
            (Q_REF, self.q_ref), (OMEGA, self.omega), (THETA, self.theta), (INERTIA, self.inertia),
        ]
        self.entities = [(series, s) for series, s in entities if s.stop > s.start]
        period_s = 1.0 / spec.control_rate_hz if spec.control_rate_hz else None
        # DEADLINE_MISSES: counted by the writer from the latencies and the control period
        written = {series.entity for series, _s in self.entities} | ({DEADLINE_MISSES.entity} if period_s else set())
        self.contents = RecordingContents(
            joint_names=tuple(spec.joint_names), input_names=tuple(spec.input_names), series=frozenset(written),
            adapted_links=tuple(spec.adapted_links), theta_names=tuple(spec.theta_names),
            control_period_s=period_s, title=f"{spec.plant}, {spec.controller}",
        )


class _Segment:
    """One run's rows and events on their way to its file (loop side under the recorder's lock,
    writer side in the writer thread only)."""

    def __init__(self, seq: int, spec: RunSpec, block_rows: int) -> None:
        self.seq = seq
        self.spec = spec
        self.layout = _Layout(spec)
        self.block = np.empty((block_rows, self.layout.width))
        self.n = 0
        self.full: list[tuple[np.ndarray, int]] = []
        self.pending_rows = 0
        self.events: list[tuple[float | None, str, Any, str]] = []
        self.last_t_s: float | None = None
        self.ended = False
        # writer side
        self.rec: Any = None
        self.path: Path | None = None
        self.rows_written = 0
        self.next_transform_t_s = -math.inf
        self.scene: Any = None  # console.recording_scene.RobotScene: the arm and its goal ghost
        self.ghost_goal: np.ndarray | None = None  # the goal the ghost was posed at last
        self.deadline_misses = 0
        self.held_events: list[tuple[float | None, str, Any, str]] = []


@dataclass(frozen=True)
class RecorderStatus:
    """How recording goes.

    Attributes:
        enabled: whether the recorder records (False after an error, or when made disabled).
        directory: where the files go.
        current: the file being written (its name), None between runs or before the first flush.
        current_path: its path.
        plant, controller: the current run's.
        rows_appended: rows the loop handed over (all runs).
        rows_written: rows written to files (all runs).
        rows_dropped: rows the recorder could not keep (recording stopped, or the writer fell behind).
        events_dropped: events cut from a flood.
        write_errors: errors while writing (the first one stops recording).
        last_error: what went wrong last, or None.
        files: the files this recorder wrote, oldest first.
        retention: the retention policy in words (:class:`console.retention.RetentionPolicy`),
            None when every recording is kept.
        removed_files, removed_bytes: recordings the retention policy removed, and their bytes.
        last_removed: the names of the recordings it removed last (its latest pass that removed any).
        record_rate: what a row is (:data:`RECORD_RATES`) in the current run, None between runs.
    """

    enabled: bool
    directory: Path
    current: str | None
    current_path: Path | None
    plant: str | None
    controller: str | None
    rows_appended: int
    rows_written: int
    rows_dropped: int
    events_dropped: int
    write_errors: int
    last_error: str | None
    files: tuple[str, ...]
    retention: str | None = None
    removed_files: int = 0
    removed_bytes: int = 0
    last_removed: tuple[str, ...] = ()
    record_rate: str | None = None


def _as_td64(t_ns: np.ndarray) -> np.ndarray:
    return np.asarray(t_ns, dtype=np.int64).view("timedelta64[ns]")


class RunRecorder:
    """Writes runs to rerun files from a background thread; the loop only appends rows.

    Args:
        directory: where the files go (created when the first run is written).
        flush_period_s: how often the writer writes and flushes (what a SIGKILL may lose).
        block_rows: rows per preallocated block.
        transform_rate_hz: joint transforms for the 3D view, at most this often.
        log_urdf: log the arm's URDF (its meshes, compactly, and the goal ghost:
            :mod:`console.recording_scene`) at the start of each file.
        min_free_bytes: stop recording when the disk has less room than this.
        retention: what to keep of the live recordings in ``directory``
            (:class:`console.retention.RetentionPolicy`; None: everything). Applied by the writer
            when a new file starts and every ``retention_period_s`` after; the files being written
            are never removed; each removal is logged, counted in :meth:`status` and noted in
            the current recording (``events/retention``).
        retention_period_s: how often the policy is applied during a run (wall time).
        wall_clock: the wall clock retention judges ages by (tests inject theirs).

    Call :meth:`start` (the writer thread) and :meth:`close` (ends the run, writes what is
    left, finishes the file). :meth:`append` and :meth:`event` may be called before
    :meth:`start`: rows wait in memory.
    """

    def __init__(
        self,
        directory: Path | str = DEFAULT_RECORDINGS_DIR,
        *,
        flush_period_s: float = FLUSH_PERIOD_S,
        block_rows: int = BLOCK_ROWS,
        transform_rate_hz: float = TRANSFORM_RATE_HZ,
        log_urdf: bool = True,
        min_free_bytes: int = MIN_FREE_BYTES,
        retention: RetentionPolicy | None = None,
        retention_period_s: float = RETENTION_PERIOD_S,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if not (flush_period_s > 0.0 and math.isfinite(flush_period_s)):
            raise ValueError(f"flush_period_s must be a positive number of seconds, got {flush_period_s}")
        if block_rows < 1:
            raise ValueError(f"block_rows must be >= 1, got {block_rows}")
        self._directory = Path(directory)
        self._flush_period_s = float(flush_period_s)
        self._block_rows = int(block_rows)
        self._transform_period_s = 1.0 / transform_rate_hz if transform_rate_hz > 0 else math.inf
        self._log_urdf = bool(log_urdf)
        self._min_free_bytes = int(min_free_bytes)
        self._retention = retention
        self._retention_period_s = float(retention_period_s)
        self._wall_clock = wall_clock
        self._next_retention_s = -math.inf

        self._lock = threading.Lock()  # the loop side: current segment, ended segments, counters
        self._segment: _Segment | None = None
        self._ended: list[_Segment] = []
        self._seq = 0
        self._enabled = True
        self._rows_appended = 0
        self._rows_dropped = 0
        self._events_dropped = 0

        self._status_lock = threading.Lock()  # the writer side: what was written
        self._rows_written = 0
        self._write_errors = 0
        self._last_error: str | None = None
        self._files: list[str] = []
        self._current: _Segment | None = None  # the segment whose file is open
        self._live: dict[int, tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], int]] = {}
        self._finished_metrics: collections.OrderedDict[str, dict] = collections.OrderedDict()
        self._metrics_cache: tuple[tuple[int, int], dict] | None = None
        self._removed_files = 0
        self._removed_bytes = 0
        self._open_files: set[str] = set()  # the files whose streams are open (never removed)
        self._last_removed: tuple[str, ...] = ()

        self._write_lock = threading.Lock()  # one writer pass at a time (the thread, or flush())
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle

    @property
    def directory(self) -> Path:
        """Where the files go."""
        return self._directory

    @property
    def flush_period_s(self) -> float:
        """How often the writer writes and flushes, s."""
        return self._flush_period_s

    def start(self) -> None:
        """Start the writer thread (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._writer, name="softarm-recorder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 10.0) -> None:
        """End the current run, write everything left and finish the files (idempotent)."""
        self.end_run()
        self._stop.set()
        self._wake.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=timeout_s)
            if thread.is_alive():
                logger.warning("the recorder did not finish writing within %.1f s", timeout_s)
                return
        self.flush()  # without a thread (never started): write here

    def flush(self) -> None:
        """Write and flush everything appended so far, now, in the caller's thread (waits for a
        writer pass in progress). The loop is not held up: it keeps appending meanwhile."""
        self._write_pass()

    # ------------------------------------------------------------------ the loop side

    def start_run(self, spec: RunSpec) -> None:
        """End the current run (its file is finished by the writer) and start ``spec``'s.

        Cheap (allocates one block; no I/O): the loop thread may call it."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        segment = _Segment(seq, spec, self._block_rows)  # allocation outside the lock
        with self._lock:
            old, self._segment = self._segment, segment
            if old is not None:
                self._end_locked(old)
        if old is not None:
            self._wake.set()  # finish the old file soon

    def end_run(self) -> None:
        """End the current run (no new rows until :meth:`start_run`)."""
        with self._lock:
            old, self._segment = self._segment, None
            if old is not None:
                self._end_locked(old)

    def _end_locked(self, segment: _Segment) -> None:
        if segment.n:
            segment.full.append((segment.block, segment.n))
        segment.block, segment.n = np.empty((0, segment.layout.width)), 0
        segment.ended = True
        self._ended.append(segment)

    def append(
        self,
        t_s: float,
        q_rad: np.ndarray,
        qd_rad_s: np.ndarray,
        p_plus_kpa: np.ndarray,
        p_minus_kpa: np.ndarray,
        q_goal_rad: np.ndarray,
        u: np.ndarray,
        step_time_us: float,
        latency_us: float,
        payload_kg: float,
        q_ref_rad: np.ndarray | None = None,
        omega_rad_s2: np.ndarray | None = None,
        theta: np.ndarray | None = None,
        inertia_kg_m2: float | None = None,
    ) -> bool:
        """Copy one row into the current run's block; False when it was dropped (no run,
        recording stopped, or the writer is too far behind). Never blocks on I/O.

        Columns the run does not have (pressures on Baxter, adaptive ones outside an
        adaptive mode) are ignored; adaptive values missing in an adaptive run (a tick that
        faulted) are NaN."""
        with self._lock:
            seg = self._segment
            if seg is None or not self._enabled or seg.pending_rows >= MAX_PENDING_ROWS:
                self._rows_dropped += 1
                return False
            lay = seg.layout
            row = seg.block[seg.n]
            row[0] = t_s
            row[lay.q] = q_rad
            row[lay.qd] = qd_rad_s
            if lay.pp.stop > lay.pp.start:
                row[lay.pp] = p_plus_kpa
                row[lay.pm] = p_minus_kpa
            row[lay.goal] = q_goal_rad
            row[lay.u] = u
            row[lay.step] = step_time_us
            row[lay.latency] = latency_us
            row[lay.payload] = payload_kg
            if lay.n_a:
                if q_ref_rad is not None and len(q_ref_rad) == lay.n_a and len(omega_rad_s2) == lay.n_a:
                    row[lay.q_ref] = q_ref_rad
                    row[lay.omega] = omega_rad_s2
                else:
                    row[lay.q_ref] = np.nan
                    row[lay.omega] = np.nan
            if lay.n_t:
                row[lay.theta] = theta if theta is not None and len(theta) == lay.n_t else np.nan
            if lay.n_i:
                row[lay.inertia] = np.nan if inertia_kg_m2 is None else inertia_kg_m2
            seg.n += 1
            seg.pending_rows += 1
            seg.last_t_s = t_s
            self._rows_appended += 1
            if seg.n == len(seg.block):  # full: hand it over, start another (rare: ~every 1.7 s)
                seg.full.append((seg.block, seg.n))
                seg.block, seg.n = np.empty((self._block_rows, lay.width)), 0
        return True

    def event(self, kind: str, text: str | Callable[[], str], *, t_s: float | None = None, level: str = "INFO") -> None:
        """Log an event of ``kind`` (events/<kind>) in the current run at sim time ``t_s``
        (default: the run's latest row). ``text`` may be a function, called in the writer
        thread (so the loop thread does not format). Dropped between runs."""
        with self._lock:
            seg = self._segment
            if seg is None or not self._enabled:
                return
            if len(seg.events) >= _MAX_EVENTS_PER_RUN_PASS:
                self._events_dropped += 1
                return
            seg.events.append((t_s if t_s is not None else seg.last_t_s, kind, text, level))

    # ------------------------------------------------------------------ queries

    def current_name(self) -> str | None:
        """The name of the file being written now (None before the current run's first write)."""
        with self._status_lock:
            seg = self._current
            return None if seg is None or seg.path is None or seg.ended else seg.path.name

    def is_current(self, name: str) -> bool:
        """Whether ``name`` is the file being written (or about to be finished)."""
        with self._status_lock:
            seg = self._current
            return seg is not None and seg.path is not None and seg.path.name == name

    def status(self) -> RecorderStatus:
        """Counters and the current file."""
        with self._lock:
            enabled, appended = self._enabled, self._rows_appended
            dropped, events_dropped = self._rows_dropped, self._events_dropped
            live_seg = self._segment
        with self._status_lock:
            seg = self._current
            open_seg = seg if seg is not None and not seg.ended else None
            spec = live_seg.spec if live_seg is not None else None
            return RecorderStatus(
                enabled=enabled,
                directory=self._directory,
                current=open_seg.path.name if open_seg is not None and open_seg.path is not None else None,
                current_path=open_seg.path if open_seg is not None else None,
                plant=spec.plant if spec else None,
                controller=spec.controller if spec else None,
                rows_appended=appended,
                rows_written=self._rows_written,
                rows_dropped=dropped,
                events_dropped=events_dropped,
                write_errors=self._write_errors,
                last_error=self._last_error,
                files=tuple(self._files),
                retention=self._retention.describe() if self._retention is not None else None,
                removed_files=self._removed_files,
                removed_bytes=self._removed_bytes,
                last_removed=self._last_removed,
                record_rate=spec.record_rate if spec else None,
            )

    def live_metrics(self) -> dict | None:
        """The current run's metrics as of the last write: ``{"name", "duration_s", "samples",
        "goal_kind", "links", "joints"}`` (:func:`console.recording.series_metrics` on the
        arrays written), or None when no run is being written."""
        with self._status_lock:
            seg = self._current
            if seg is None or seg.path is None or seg.ended:
                return None
            return self._metrics_of(seg)

    def finished_metrics(self, name: str) -> dict | None:
        """The live metrics of a run this recorder finished (by file name), as they were at its end."""
        with self._status_lock:
            doc = self._finished_metrics.get(name)
            return None if doc is None else json.loads(json.dumps(doc))

    def _metrics_of(self, seg: _Segment) -> dict:
        """(status lock held) the metrics of ``seg``'s written rows, cached per row count."""
        from console.recording import series_metrics

        t_parts, q_parts, g_parts, rows = self._live.get(seg.seq, ([], [], [], 0))
        key = (seg.seq, rows)
        if self._metrics_cache is not None and self._metrics_cache[0] == key:
            return json.loads(json.dumps(self._metrics_cache[1]))
        if rows:
            t_ns = np.concatenate(t_parts)
            doc = series_metrics(t_ns, np.concatenate(q_parts), np.concatenate(g_parts), seg.spec.joint_names)
            duration = float((t_ns.max() - t_ns.min()) * 1e-9)
        else:
            doc, duration = {"goal_kind": "none", "links": {}, "joints": {}}, 0.0
        doc = {"name": seg.path.name if seg.path else None, "duration_s": duration, "samples": rows,
               "complete": rows < MAX_LIVE_ROWS, **doc}
        self._metrics_cache = (key, doc)
        return json.loads(json.dumps(doc))

    # ------------------------------------------------------------------ the writer

    def _writer(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self._flush_period_s)
            self._wake.clear()
            self._write_pass()
        self._write_pass()

    def _write_pass(self) -> None:
        """Take what the loop appended (under the lock: pointer swaps only) and write it."""
        with self._write_lock:
            seg = self._segment
            spare = np.empty((self._block_rows, seg.layout.width)) if seg is not None else None
            with self._lock:
                ended, self._ended = self._ended, []
                # (segment, its rows, its events, whether it had ended when taken: then this is its last pass)
                work: list[tuple[_Segment, list[tuple[np.ndarray, int]], list, bool]] = []
                for s in ended:
                    work.append((s, s.full, s.events, True))
                    s.full, s.events, s.pending_rows = [], [], 0
                seg = self._segment
                if seg is not None:
                    blocks = seg.full
                    if seg.n:
                        if spare is None or spare.shape[1] != seg.layout.width:
                            spare = np.empty((self._block_rows, seg.layout.width))
                        blocks = blocks + [(seg.block, seg.n)]
                        seg.block, seg.n = spare, 0
                    work.append((seg, blocks, seg.events, False))
                    seg.full, seg.events, seg.pending_rows = [], [], 0
                enabled = self._enabled
            for s, blocks, events, last in work:
                if not enabled:
                    self._drop(s, blocks, last)
                    continue
                try:
                    self._write_segment(s, blocks, events, last)
                except Exception as err:  # noqa: BLE001 - the loop goes on; recording stops
                    self._fail(s, err)
                    enabled = False
                    self._drop(s, blocks, last)
            if enabled:
                try:
                    self._apply_retention()
                except Exception:  # noqa: BLE001 - retention is housekeeping: logged, tried again later
                    logger.exception("retention of %s failed", self._directory)

    def _drop(self, seg: _Segment, blocks: list[tuple[np.ndarray, int]], last: bool) -> None:
        with self._lock:
            self._rows_dropped += sum(n for _b, n in blocks)
        if last:
            self._close_stream(seg)

    def _fail(self, seg: _Segment, err: BaseException) -> None:
        message = f"{type(err).__name__}: {err}"
        where = seg.path or self._directory
        logger.error("recording %s stopped: %s (the control loop goes on)", where, message, exc_info=err)
        with self._lock:
            self._enabled = False
        with self._status_lock:
            self._write_errors += 1
            self._last_error = f"{where}: {message}"
        self._close_stream(seg)

    def _check_disk(self) -> None:
        try:
            free = shutil.disk_usage(self._directory).free
        except OSError:
            return
        if free < self._min_free_bytes:
            raise OSError(f"disk almost full ({free / 1e6:.0f} MB left, {self._min_free_bytes / 1e6:.0f} MB "
                          "needed); recording stopped")

    def _write_segment(self, seg: _Segment, blocks: list[tuple[np.ndarray, int]], events: list, last: bool) -> None:
        """Write ``seg``'s rows and events; ``last``: the run had ended when they were taken,
        so nothing follows and the file is finished (a run that ends meanwhile gets one more pass)."""
        rows = [b[:n] for b, n in blocks if n]
        events = seg.held_events + list(events)
        seg.held_events = []
        if seg.rec is None:
            if not rows:
                if last:
                    return  # a run without a single row: no file
                seg.held_events = events  # wait for the run's first row
                return
            self._open(seg, rows[0][0, 0])
        self._check_disk()
        if rows:
            self._send_rows(seg, np.concatenate(rows) if len(rows) > 1 else rows[0])
        if events:
            self._send_events(seg, events)
        seg.rec.flush(timeout_sec=10.0)
        if last:
            self._close_stream(seg)

    def _open(self, seg: _Segment, first_t_s: float) -> None:
        import rerun as rr

        from console.recording_blueprint import recording_blueprint

        spec = seg.spec
        self._directory.mkdir(parents=True, exist_ok=True)
        self._check_disk()
        name = recording_file_name(spec.started_wall_s or time.time(), spec.plant, spec.controller)
        path = self._directory / name
        k = 1
        while path.exists():
            k += 1
            path = self._directory / f"{name[: -len('.rrd')]}-{k}.rrd"
        rec = rr.RecordingStream("softarm", recording_id=f"live-{path.stem}")
        rec.save(str(path))
        seg.rec, seg.path = rec, path
        with self._status_lock:
            self._current = seg
            self._files.append(path.name)
            self._open_files.add(path.name)
            self._live[seg.seq] = ([], [], [], 0)
        rec.log(META_RUN, rr.TextDocument(json.dumps(spec.meta(path.name), indent=2), media_type="text/markdown"),
                static=True)
        contents = seg.layout.contents
        for series in sorted(contents.series):
            rec.log(series, rr.SeriesLines(names=SERIES_BY_ENTITY[series].names(contents)), static=True)
        if self._log_urdf and spec.urdf_path is not None:
            self._log_robot(seg, Path(spec.urdf_path))
        if seg.scene is not None:
            contents = dataclasses.replace(contents, robot=seg.scene.robot_entity, ghost=seg.scene.has_ghost,
                                           eye=seg.scene.eye)
        rec.send_blueprint(recording_blueprint(contents), make_active=True, make_default=True)
        self._next_retention_s = -math.inf  # a new file: apply the retention policy now
        logger.info("recording %s", path)

    def _log_robot(self, seg: _Segment, urdf_path: Path) -> None:
        """The arm's URDF, compactly, with its goal ghost (:mod:`console.recording_scene`), and
        which of its joints the rows move. A URDF that cannot be loaded is logged and left out
        (the series stay)."""
        from console.recording_scene import robot_scene

        try:
            scene = robot_scene(urdf_path, seg.spec.joint_names)
            scene.log(seg.rec)
        except Exception as err:  # noqa: BLE001 - a 3D view is a nicety, the data are not
            logger.warning("recording %s without the 3D arm: %s cannot be loaded (%s)", seg.path, urdf_path, err)
            return
        seg.scene = scene

    def _send_rows(self, seg: _Segment, data: np.ndarray) -> None:
        import rerun as rr

        lay = seg.layout
        t_ns = np.round(data[:, 0] * 1e9).astype(np.int64)
        times = [rr.TimeColumn(TIMELINE, duration=_as_td64(t_ns))]
        sent: dict[str, np.ndarray] = {}
        for series, s in lay.entities:
            values = data[:, s]
            values = np.rad2deg(values) if series.degrees else values
            values = np.ascontiguousarray(values, dtype=np.float64)
            sent[series.entity] = values
            seg.rec.send_columns(series.entity, indexes=times, columns=rr.Scalars.columns(scalars=values))
        period_s = lay.contents.control_period_s
        if period_s:  # a deadline miss as console.deadline counts it: written more than a period late
            missed = np.nan_to_num(data[:, lay.latency][:, 0], nan=0.0) > period_s * 1e6
            misses = seg.deadline_misses + np.cumsum(missed)
            seg.deadline_misses = int(misses[-1])
            seg.rec.send_columns(DEADLINE_MISSES.entity, indexes=times,
                                 columns=rr.Scalars.columns(scalars=misses.astype(np.float64)))
        if seg.scene is not None:
            self._send_transforms(seg, data, t_ns)
        with self._status_lock:
            self._rows_written += len(t_ns)
            seg.rows_written += len(t_ns)
            t_parts, q_parts, g_parts, rows = self._live.get(seg.seq, ([], [], [], 0))
            if rows < MAX_LIVE_ROWS:
                t_parts.append(t_ns)
                q_parts.append(sent[Q.entity])
                g_parts.append(sent[GOAL.entity])
                self._live[seg.seq] = (t_parts, q_parts, g_parts, rows + len(t_ns))

    def _send_transforms(self, seg: _Segment, data: np.ndarray, t_ns: np.ndarray) -> None:
        """The arm's joints at q and the ghost's at q_goal, at most ``transform_rate_hz`` (sim
        time); the ghost only when its goal moved since it was posed last."""
        import rerun as rr

        lay = seg.layout
        pick = []
        for i, t_i in enumerate(data[:, 0]):
            if t_i >= seg.next_transform_t_s:
                pick.append(i)
                seg.next_transform_t_s = t_i + self._transform_period_s - 1e-9
        if not pick:
            return
        rows = data[pick]
        tf_times = [rr.TimeColumn(TIMELINE, duration=_as_td64(t_ns[pick]))]
        for j, joint in seg.scene.arm_joints:
            columns = joint.compute_transform_columns(rows[:, lay.q][:, j].tolist(), clamp=False)
            seg.rec.send_columns(transform_entity(joint.name), indexes=tf_times, columns=columns)
        goals = rows[:, lay.goal]
        moved = []
        last = seg.ghost_goal
        for k, goal in enumerate(goals):
            if np.all(np.isfinite(goal)) and (last is None or not np.array_equal(goal, last)):
                moved.append(k)
                last = goal
        seg.ghost_goal = last
        if moved:
            ghost_times = [rr.TimeColumn(TIMELINE, duration=_as_td64(t_ns[[pick[k] for k in moved]]))]
            for j, joint in seg.scene.ghost_joints:
                columns = joint.compute_transform_columns(goals[moved, j].tolist(), clamp=False)
                seg.rec.send_columns(ghost_transform_entity(joint.name), indexes=ghost_times, columns=columns)

    def _send_events(self, seg: _Segment, events: list) -> None:
        import rerun as rr

        by_kind: dict[str, tuple[list[int], list[str], list[str]]] = {}
        for t_s, kind, text, level in events:
            if callable(text):
                try:
                    text = text()
                except Exception as err:  # noqa: BLE001
                    text = f"(event text failed: {type(err).__name__}: {err})"
            t_ns = int(round((t_s if t_s is not None else 0.0) * 1e9))
            bucket = by_kind.setdefault(_slug(kind), ([], [], []))
            bucket[0].append(t_ns)
            bucket[1].append(str(text))
            bucket[2].append(level)
        for kind, (t_ns, texts, levels) in by_kind.items():
            seg.rec.send_columns(
                event_entity(kind),
                indexes=[rr.TimeColumn(TIMELINE, duration=_as_td64(np.array(t_ns, dtype=np.int64)))],
                columns=rr.TextLog.columns(text=texts, level=levels),
            )

    def _apply_retention(self) -> None:
        """(writer) Apply the retention policy when it is due: never to a file still being written."""
        policy = self._retention
        now_s = self._wall_clock()
        if policy is None or now_s < self._next_retention_s:
            return
        self._next_retention_s = now_s + self._retention_period_s
        with self._status_lock:
            current = self._current
        if current is None or current.path is None:
            return
        with self._status_lock:
            protected = set(self._open_files)
        removed = apply_retention(self._directory, policy, now_s, protected, busy_s=self._retention_period_s)
        if not removed:
            return
        names = tuple(f.name for f in removed)
        total = sum(f.size_bytes for f in removed)
        with self._status_lock:
            self._removed_files += len(removed)
            self._removed_bytes += total
            self._last_removed = names
        self.event("retention", f"retention: removed {len(removed)} recording(s), {total / 1e6:.1f} MB, to keep "
                                f"{policy.describe()}: {', '.join(names)}", level="WARN")

    def _close_stream(self, seg: _Segment) -> None:
        """Finish ``seg``'s file (flush, footer) and remember its live metrics."""
        rec, seg.rec = seg.rec, None
        if rec is None:
            return
        try:
            rec.flush(timeout_sec=10.0)
            rec.disconnect()
        except Exception as err:  # noqa: BLE001
            logger.warning("finishing %s: %s", seg.path, err)
        with self._status_lock:
            if seg.path is not None:
                self._finished_metrics[seg.path.name] = self._metrics_of(seg)
                while len(self._finished_metrics) > 32:
                    self._finished_metrics.popitem(last=False)
            self._live.pop(seg.seq, None)
            if self._current is seg:
                self._current = None
            if seg.path is not None:
                self._open_files.discard(seg.path.name)
        logger.info("recording %s finished (%d rows)", seg.path, seg.rows_written)


# ---------------------------------------------------------------------- the loop's side


class LoopFeed:
    """What the runtime's loop thread calls each control tick (and between ticks when
    :meth:`due` says a row is due): it starts a new run when the loop or its mode changed,
    logs the changes it sees since the last row as events, and appends the row. Never raises:
    an error is logged once and counted, and after ten the feed stops.

    Args:
        recorder: the recorder rows go to.
        extra_meta: more fields for each run's meta/run (e.g. the seed).
        rate: what a row is (:data:`RECORD_RATES`): ``"control"``, one per control tick and,
            without ticks (open loop, e-stop), one per control period; ``"physics"``, one per
            physics step the loop reads (1 kHz on the simulators), the ticks' rows among them, so
            the file shows the arm between ticks too (about three times the size).
    """

    def __init__(self, recorder: RunRecorder, *, extra_meta: dict | None = None, rate: str = "control") -> None:
        if rate not in RECORD_RATES:
            raise ValueError(f"rate must be one of {', '.join(RECORD_RATES)}, got {rate!r}")
        self.recorder = recorder
        self._extra = dict(extra_meta or {})
        self._rate = rate
        self._loop: Any = None
        self._mode: str | None = None
        self._period_s = 0.0
        self._next_sample_t_s = -math.inf
        self._last_t_s = -math.inf
        self._seen = 0  # the loop's last event logged
        self._errors = 0
        self._previous: str | None = None

    @property
    def errors(self) -> int:
        """Errors the feed caught (it stops after ten)."""
        return self._errors

    @property
    def rate(self) -> str:
        """What a row is (:data:`RECORD_RATES`)."""
        return self._rate

    def start(self) -> None:
        """Start the recorder's writer; the next row starts a new run (also after a :meth:`close`)."""
        self._loop = self._mode = None
        self._next_sample_t_s = -math.inf
        self._last_t_s = -math.inf
        self.recorder.start()

    def close(self) -> None:
        """End the run and finish its file (the loop thread has stopped)."""
        self.recorder.close()

    def due(self, t_s: float, ticking: bool = False) -> bool:
        """Whether a row is due for the measurement at sim time ``t_s`` that is no control tick's
        (the tick's own row comes with it). ``ticking``: the loop runs control ticks (then rows
        between them are due at the physics rate only); without ticks (open loop, e-stop, a
        paused mode switch) one is due each control period."""
        if self._rate == "physics":
            return True
        return not ticking and t_s >= self._next_sample_t_s - 1e-9

    def row(
        self,
        loop: Any,
        m: Any,
        t_goal_s: float,
        u: np.ndarray,
        step_s: float | None,
        latency_s: float | None,
        payload_kg: float,
        estop: bool,
        estop_reason: str | None,
    ) -> None:
        """One row: measurement ``m``, the goal at ``t_goal_s``, the input written ``u``, the
        controller step and the read-to-write latency in seconds (None without a tick)."""
        if self._errors >= 10:
            return
        try:
            self._row(loop, m, t_goal_s, u, step_s, latency_s, payload_kg, estop, estop_reason)
        except Exception:  # noqa: BLE001 - the loop must never die for a recording
            self._errors += 1
            if self._errors == 1 or self._errors == 10:
                logger.exception("recording a row failed (%d); %s", self._errors,
                                 "recording stops" if self._errors == 10 else "going on")

    def _row(self, loop, m, t_goal_s, u, step_s, latency_s, payload_kg, estop, estop_reason) -> None:
        rec = self.recorder
        mode = loop.active_mode
        t_s = float(m.t_s)
        new_run = loop is not self._loop or mode != self._mode
        if not new_run and t_s <= self._last_t_s:
            # the same measurement again: a late control tick right after a sample row (e-stop just
            # cleared, no physics step between them); the recording's time must increase
            return
        self._last_t_s = t_s
        if new_run:
            self._new_run(loop, mode, t_s, payload_kg, estop)
        self._log_events(loop)
        telemetry, inertia = loop.telemetry_now()
        nan = math.nan
        # a tick's goal is the one its controller step tracked (computed once, in run_tick); between
        # ticks (physics rate) the controller still tracks it; without ticks, the goal script's
        q_goal = loop.last_q_goal if step_s is not None else None
        if q_goal is None and self._rate == "physics" and not estop and mode != "open-loop":
            q_goal = loop.last_q_goal
        rec.append(
            t_s, m.q_rad, m.qd_rad_s, m.p_plus_kpa, m.p_minus_kpa,
            q_goal if q_goal is not None else loop.q_goal(t_goal_s), u,
            nan if step_s is None else step_s * 1e6, nan if latency_s is None else latency_s * 1e6, payload_kg,
            None if telemetry is None else telemetry.q_ref_rad,
            None if telemetry is None else telemetry.omega_rad_s2,
            None if telemetry is None else telemetry.theta,
            inertia,
        )
        # the next sample row is due a period after this one's schedule (so that, on 1 ms physics
        # steps, samples keep the control rate on average), or a period from now when behind
        nxt = self._next_sample_t_s + self._period_s
        self._next_sample_t_s = nxt if nxt > t_s + 1e-9 else t_s + self._period_s

    def _new_run(self, loop, mode: str, t_s: float, payload_kg: float, estop: bool) -> None:
        from controllers.adaptive import AdaptiveMPC
        from controllers.inertia import EstimatingMPC
        from plant.interface import InputKind

        info = loop.info
        controller = loop.controller_now
        adapted: tuple[str, ...] = ()
        theta_names: tuple[str, ...] = ()
        law = None
        if isinstance(controller, AdaptiveMPC):
            adapted = tuple(info.joint_names[j] for j in controller.joints)
            theta_names = tuple(f"{adapted[i]}:{element}" for i, link in enumerate(controller.parameter_layout())
                                for element in link)
            law = controller.law
        spec = RunSpec(
            plant=info.name,
            controller=mode,
            joint_names=tuple(info.joint_names),
            input_names=tuple(info.input_names),
            pressures=info.input_kind == InputKind.PRESSURE,
            adapted_links=adapted,
            theta_names=theta_names,
            estimator=isinstance(controller, EstimatingMPC),
            urdf_path=getattr(info, "urdf_path", None),
            control_rate_hz=float(loop.spec.rate_hz),
            law=law,
            started_wall_s=time.time(),
            previous=self._previous,
            extra=self._extra,
            weights=loop.active_weights,
            record_rate=self._rate,
        )
        self.recorder.start_run(spec)
        self._previous = f"{info.name}/{mode}"
        self._loop, self._mode = loop, mode
        self._period_s = float(loop.spec.period_s)
        self._seen = loop.events.last_seq  # what happened before the run is in its start, below
        weights, goal = loop.active_weights, loop.goal
        previous = spec.previous
        self.recorder.event(
            "run",
            lambda: (f"run started: {spec.plant}, controller {spec.controller}"
                     + (f", law {law}" if law else "") + (f" (previous run: {previous})" if previous else "")
                     + f"; payload {payload_kg:g} kg" + ("; E-STOP ENGAGED" if estop else "")
                     + f"; weights {weights_text(weights)}; goal {_goal_text(goal)}"),
            t_s=t_s,
        )

    def _log_events(self, loop) -> None:
        """Log the events the loop published since the last row (:mod:`console.loop.events`);
        their text is formatted in the writer thread."""
        for event in loop.events.since(self._seen):
            self.recorder.event(event.kind, event.text, t_s=event.t_s, level=event.level)
            self._seen = event.seq


def _goal_text(goal: Any) -> str:
    if goal is None:
        return "none"
    if goal.script is None:
        return f"hold {deg_list(goal.hold_rad)} deg"
    return f"{goal.kind} script: {goal.text() or ''}"
