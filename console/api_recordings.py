"""The recordings API: list, inspect, download, delete and open the live recordings in rerun.

:func:`recordings_router` returns a FastAPI ``APIRouter`` that :func:`console.app.create_app`
includes. It serves the ``.rrd`` files directly in the runtime's recordings folder
(``recordings/`` by default; experiments' recordings in its subfolders are for
``softarm recordings list|show``), by plain file name only: a name is checked by
:func:`console.safe_names.safe_path` (letters, digits, ``._-``, no ``..``, no path,
no leading dot) and the resolved file must lie inside the folder, so ``../x``,
``/etc/passwd``, ``%2e%2e%2f`` and a symbolic link planted in the folder that leads
out of it are all refused (422 with the reason; a name that is fine but absent: 404).

The file being written now (the current run, :mod:`console.recorder`) is listed with
``current: true``; it can be downloaded and opened (what was flushed so far), not
deleted (409). ``GET /api/recordings/current`` gives the current run's live metrics,
the numbers ``GET /api/recordings/{name}`` recomputes from the file.

``POST /api/recordings/{name}/open`` starts rerun's web viewer for that file as a
subprocess on 127.0.0.1 only (:class:`RerunWebViewer`: two free loopback ports, one
for the page, one for rerun's gRPC data server) and answers the URL to open. There
is one viewer at a time: the next open replaces it, and it is stopped with the
server (and, on Linux, dies with the server's process even when that is killed).

Two recordings side by side (``softarm recordings compare`` for the operator page):
``GET /api/recordings/compare?a=NAME&b=NAME`` answers their metrics row by row
(:func:`console.recording.compare_recordings`), and ``POST /api/recordings/compare/open``
writes both into one comparison file on a shared timeline
(:func:`console.recording.write_comparison`; in a temporary folder of the server's, never
in the recordings folder) and opens it in the web viewer as ``open`` does.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import ctypes
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from console.api_common import ErrorResponse
from console.ports import free_port
from console.recorder import RECORDING_NAME
from console.recording import (
    RecordingError, compare_recordings, recording_metrics, recording_summary, write_comparison,
)
from console.safe_names import UnsafeNameError, safe_path

__all__ = ["recordings_router", "RerunWebViewer", "RerunViewerError"]

logger = logging.getLogger(__name__)

_VIEWER_START_TIMEOUT_S = 30.0


class RecordingInfo(BaseModel):
    name: str = Field(description="file name in the recordings folder (use it in the other endpoints)")
    size_bytes: int
    modified_at: float = Field(description="modification time, s since the epoch")
    duration_s: float | None = Field(description="sim time covered, s (null when the file cannot be read)")
    samples: int | None = Field(description="rows of plant/q_deg")
    plant: str | None
    controller: str | None
    label: str | None = Field(description='"live" for console runs, the run label for experiments')
    current: bool = Field(description="whether this is the file being written now (cannot be deleted)")
    error: str | None = Field(None, description="why the file could not be read, if it could not")


class RecordingList(BaseModel):
    directory: str = Field(description="the recordings folder")
    recording: bool = Field(description="whether the console records its runs now")
    current: str | None = Field(description="name of the file being written now")
    recordings: list[RecordingInfo] = Field(description="newest first")


class RecordingDetail(BaseModel):
    name: str
    current: bool
    size_bytes: int
    meta: dict[str, Any] = Field(description="the meta/run document (plant, controller, joints, start time, ...)")
    duration_s: float
    samples: int
    entities: dict[str, Any] = Field(description="every time series: columns, samples, series names")
    goal_kind: str | None = Field(description='"steps", "sine" or "none" (the goal never moves)')
    links: dict[str, dict[str, float | None]] = Field(description="step metrics per moving link (from 1)")
    joints: dict[str, float | None] = Field(description="RMS tracking error per joint, deg")
    metrics_error: str | None = Field(None, description="why metrics could not be computed, if not")


class LiveMetrics(BaseModel):
    name: str | None
    duration_s: float
    samples: int
    complete: bool = Field(description="false when the run outgrew the rows kept for live metrics")
    goal_kind: str
    links: dict[str, dict[str, float | None]]
    joints: dict[str, float | None]


class CurrentRecording(BaseModel):
    recording: bool = Field(description="whether the console records (false after a write error too)")
    directory: str
    name: str | None = Field(description="the file being written (null between runs or when not recording)")
    plant: str | None
    controller: str | None
    rows_appended: int
    rows_written: int
    rows_dropped: int
    write_errors: int
    last_error: str | None
    metrics: LiveMetrics | None = Field(
        description="the current run's metrics as of the last flush (<= 0.25 s ago): what the file gives"
    )
    record_rate: str | None = Field(None, description='what a row is: "control" (per control tick) or "physics" '
                                                      "(per physics step); null between runs")
    retention: str | None = Field(None, description="what the retention policy keeps, in words (null: everything)")
    removed_files: int = Field(0, description="recordings the retention policy removed since the console started")
    removed_bytes: int = Field(0, description="their size in all, bytes")
    last_removed: list[str] = Field([], description="the recordings it removed last")


class OpenResponse(BaseModel):
    name: str
    url: str = Field(description="rerun's web viewer with this recording, on 127.0.0.1")
    viewer_port: int
    grpc_port: int


class DeleteResponse(BaseModel):
    name: str
    deleted: bool


_LABEL = Field(None, min_length=1, max_length=24, pattern=r"^[A-Za-z0-9 ._+-]+$",
               description="what to call it in the viewer's titles (letters, digits, space, ._+-)")


class CompareRow(BaseModel):
    metric: str
    a: float | int | str | None
    b: float | int | str | None


class CompareResponse(BaseModel):
    a: str = Field(description="the first recording's name")
    b: str = Field(description="the second recording's name")
    rows: list[CompareRow] = Field(description="plant, controller, weights at the start, the step metrics of each "
                                               "moving link, every joint's RMS tracking error, step times, deadline "
                                               "misses and event counts; null where a recording has no such number")
    metrics_errors: dict[str, str | None] = Field(description="why a recording's metrics could not be computed")


class CompareOpenRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    a: str = Field(description="the first recording's name")
    b: str = Field(description="the second recording's name")
    label_a: str | None = _LABEL
    label_b: str | None = _LABEL


_REFUSED = {422: {"model": ErrorResponse, "description": "not a plain recording name, or a link out of the folder"}}
_MISSING = {404: {"model": ErrorResponse, "description": "no recording of that name"}}
_BUSY = {409: {"model": ErrorResponse, "description": "the recording being written now cannot be deleted"}}
_NO_VIEWER = {503: {"model": ErrorResponse, "description": "rerun's web viewer did not start"}}


class RerunViewerError(RuntimeError):
    """rerun's web viewer could not be started."""


def _die_with_parent() -> None:  # pragma: no cover - runs in the child
    """In the child, before exec: get SIGTERM when the console's process dies (Linux)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _rerun_command() -> list[str]:
    """The rerun CLI of this environment: the ``rerun`` binary of the ``rerun_cli`` package itself
    (the ``rerun`` script beside the interpreter is a Python wrapper that runs it as a child, which
    a stop of the wrapper would leave running), else ``python -m rerun``."""
    try:
        from importlib.resources import files

        binary = Path(str(files("rerun_cli") / "rerun"))
    except (ImportError, ModuleNotFoundError, TypeError):
        binary = None
    if binary is not None and binary.is_file() and os.access(binary, os.X_OK):
        return [str(binary)]
    return [sys.executable, "-m", "rerun"]


class RerunWebViewer:
    """One rerun web viewer subprocess serving one recording, bound to 127.0.0.1.

    :meth:`open` stops the running one (if any), starts ``rerun FILE --serve-web`` on two
    free loopback ports, waits until its page answers and returns the URL. :meth:`close`
    stops it (also at interpreter exit)."""

    def __init__(self, *, start_timeout_s: float = _VIEWER_START_TIMEOUT_S) -> None:
        self._lock = threading.Lock()
        self._proc: subprocess.Popen | None = None
        self._path: Path | None = None
        self._url: str | None = None
        self._ports: tuple[int, int] | None = None
        self._start_timeout_s = start_timeout_s
        # The child is forked by this one long-lived thread: Linux's "die with the parent" signal
        # (PR_SET_PDEATHSIG) fires when the *thread* that forked it ends, and a request handler's
        # worker thread ends when idle.
        self._spawner = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="rerun-viewer")
        atexit.register(self.close)

    @property
    def path(self) -> Path | None:
        """The file the viewer serves (None when none runs)."""
        return self._path

    @property
    def pid(self) -> int | None:
        """The viewer's process id while it runs."""
        proc = self._proc
        return proc.pid if proc is not None and proc.poll() is None else None

    def open(self, path: Path) -> tuple[str, int, int]:
        """Serve ``path``; returns (url, viewer port, gRPC port).

        Raises:
            RerunViewerError: rerun did not start or did not answer in time.
        """
        with self._lock:
            self._stop_locked()
            web_port, grpc_port = free_port(), free_port()
            while grpc_port == web_port:
                grpc_port = free_port()
            cmd = [*_rerun_command(), str(path), "--serve-web", "--bind", "127.0.0.1",
                   "--web-viewer-port", str(web_port), "--port", str(grpc_port), "--hide-welcome-screen"]
            # its own process group (stopped as a whole), dying with the console's process on Linux
            kwargs: dict[str, Any] = {"start_new_session": True}
            if sys.platform.startswith("linux"):
                kwargs["preexec_fn"] = _die_with_parent
            try:
                proc = self._spawner.submit(
                    subprocess.Popen, cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE, **kwargs,
                ).result()
            except OSError as err:
                raise RerunViewerError(f"cannot start rerun ({' '.join(cmd[:2])}): {err}") from None
            page = f"http://127.0.0.1:{web_port}/"
            deadline = time.monotonic() + self._start_timeout_s
            while True:
                if proc.poll() is not None:
                    err_text = (proc.stderr.read() or b"").decode(errors="replace")[-2000:] if proc.stderr else ""
                    raise RerunViewerError(f"rerun exited with status {proc.returncode}: {err_text.strip()}")
                try:
                    with urllib.request.urlopen(page, timeout=1.0) as response:
                        if response.status == 200:
                            break
                except OSError:
                    pass
                if time.monotonic() > deadline:
                    self._kill(proc)
                    raise RerunViewerError(f"rerun's web viewer did not answer on {page} within "
                                           f"{self._start_timeout_s:g} s")
                time.sleep(0.1)
            if proc.stderr is not None:  # keep its pipe drained (it logs a line or two per connection)
                threading.Thread(target=_drain, args=(proc.stderr,), name="rerun-viewer-log", daemon=True).start()
            data = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
            self._proc, self._path, self._ports = proc, path, (web_port, grpc_port)
            self._url = f"{page}?url={data}"
            logger.info("rerun web viewer for %s at %s (pid %d)", path, self._url, proc.pid)
            return self._url, web_port, grpc_port

    def close(self) -> None:
        """Stop the viewer (idempotent)."""
        with self._lock:
            self._stop_locked()

    def _stop_locked(self) -> None:
        proc, self._proc = self._proc, None
        self._url = self._path = self._ports = None
        if proc is not None:
            self._kill(proc)

    @staticmethod
    def _kill(proc: subprocess.Popen) -> None:
        """Stop the viewer's whole process group: SIGTERM, then SIGKILL after 5 s."""
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                proc.wait(timeout=5.0)
                return
            except subprocess.TimeoutExpired:
                continue


def _drain(stream) -> None:
    try:
        for _line in iter(stream.readline, b""):
            pass
    except (OSError, ValueError):
        pass


# -- the router ------------------------------------------------------------------


class _SummaryCache:
    """Summaries of finished files by (name, size, mtime): the list is polled every few seconds
    and a recording does not change once finished."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: dict[str, tuple[tuple[int, int], dict | None, str | None]] = {}

    def get(self, path: Path, stat: os.stat_result) -> tuple[dict | None, str | None]:
        key = (stat.st_size, stat.st_mtime_ns)
        with self._lock:
            hit = self._items.get(path.name)
        if hit is not None and hit[0] == key:
            return hit[1], hit[2]
        try:
            summary, error = recording_summary(path), None
        except RecordingError as err:
            summary, error = None, str(err)
        with self._lock:
            self._items[path.name] = (key, summary, error)
        return summary, error

    def keep_only(self, names: set[str]) -> None:
        """Forget the files that are gone."""
        with self._lock:
            for name in [n for n in self._items if n not in names]:
                del self._items[name]


def recordings_router(runtime: Any, viewer: RerunWebViewer | None = None) -> APIRouter:
    """The recordings endpoints for ``runtime`` (its ``recordings_dir`` and ``recorder``).

    ``viewer``: the rerun web viewer manager (default: a new one; the app keeps it in
    ``app.state.rerun_viewer`` so that the server stops it on shutdown)."""
    router = APIRouter(prefix="/api/recordings", tags=["recordings"])
    cache = _SummaryCache()
    web_viewer = viewer or RerunWebViewer()
    router.rerun_viewer = web_viewer  # type: ignore[attr-defined]
    scratch: list[Path] = []

    def compare_dir() -> Path:
        """The server's own folder for comparison files (made once, removed at exit)."""
        if not scratch:
            scratch.append(Path(tempfile.mkdtemp(prefix="softarm-compare-")))
            atexit.register(shutil.rmtree, scratch[0], ignore_errors=True)
        return scratch[0]

    def folder() -> Path:
        return Path(runtime.recordings_dir)

    def current_name() -> str | None:
        recorder = runtime.recorder
        return recorder.current_name() if recorder is not None else None

    def is_current(name: str) -> bool:
        recorder = runtime.recorder
        return recorder is not None and recorder.is_current(name)

    def resolve(name: str) -> Path:
        """The file ``name`` in the folder, or 422 (not a plain name / a link out) or 404."""
        try:
            path = safe_path(folder(), name, suffix=".rrd", what="recording")
        except UnsafeNameError as err:
            raise HTTPException(422, str(err)) from None
        if not path.is_file():
            raise HTTPException(404, f"no recording {path.name!r} in {folder()}")
        return path

    def info(path: Path, current: str | None) -> RecordingInfo:
        stat = path.stat()
        is_cur = path.name == current
        summary, error = (None, None) if is_cur else cache.get(path, stat)
        meta = summary["meta"] if summary else {}
        numbers = summary  # a finished file's summary; the current one's live numbers (it is being written)
        if is_cur and runtime.recorder is not None:
            numbers = runtime.recorder.live_metrics()
            status = runtime.recorder.status()
            meta = {"plant": status.plant, "controller": status.controller, "label": "live"}
        return RecordingInfo(
            name=path.name,
            size_bytes=stat.st_size,
            modified_at=stat.st_mtime,
            duration_s=numbers["duration_s"] if numbers else None,
            samples=numbers["samples"] if numbers else None,
            plant=meta.get("plant"),
            controller=meta.get("controller"),
            label=meta.get("label"),
            current=is_cur,
            error=error,
        )

    @router.get("", response_model=RecordingList)
    def list_all() -> RecordingList:
        """The recordings in the folder, newest first, with size, duration, plant and controller."""
        directory = folder()
        current = current_name()
        rows: list[tuple[float, RecordingInfo]] = []
        if directory.is_dir():
            root = directory.resolve()
            for path in directory.glob("*.rrd"):
                if not RECORDING_NAME.fullmatch(path.name) or not path.is_file():
                    continue
                if root not in path.resolve().parents:
                    continue  # a link out of the folder: not ours to show
                try:
                    row = info(path, current)
                except FileNotFoundError:  # deleted meanwhile
                    continue
                rows.append((row.modified_at, row))
        rows.sort(key=lambda item: (-item[0], item[1].name))
        cache.keep_only({row.name for _m, row in rows})
        recorder = runtime.recorder
        return RecordingList(
            directory=str(directory),
            recording=recorder is not None and recorder.status().enabled,
            current=current,
            recordings=[row for _m, row in rows],
        )

    @router.get("/current", response_model=CurrentRecording)
    def current() -> CurrentRecording:
        """The run being recorded now and its live metrics (as of the last flush)."""
        recorder = runtime.recorder
        if recorder is None:
            return CurrentRecording(recording=False, directory=str(folder()), name=None, plant=None, controller=None,
                                    rows_appended=0, rows_written=0, rows_dropped=0, write_errors=0,
                                    last_error=None, metrics=None)
        status = recorder.status()
        metrics = recorder.live_metrics()
        return CurrentRecording(
            recording=status.enabled, directory=str(status.directory), name=status.current, plant=status.plant,
            controller=status.controller, rows_appended=status.rows_appended, rows_written=status.rows_written,
            rows_dropped=status.rows_dropped, write_errors=status.write_errors, last_error=status.last_error,
            metrics=LiveMetrics(**metrics) if metrics is not None else None,
            record_rate=status.record_rate, retention=status.retention, removed_files=status.removed_files,
            removed_bytes=status.removed_bytes, last_removed=list(status.last_removed),
        )

    def pair(a: str, b: str) -> tuple[Path, Path]:
        pa, pb = resolve(a), resolve(b)
        if pa.name == pb.name:
            raise HTTPException(422, "compare two different recordings (a and b name the same file)")
        return pa, pb

    @router.get("/compare", response_model=CompareResponse, responses={**_REFUSED, **_MISSING})
    def compare(a: str = Query(description="the first recording's name"),
                b: str = Query(description="the second recording's name")) -> CompareResponse:
        """Two recordings' metrics side by side (``softarm recordings compare A B``); the one being
        written is read as flushed so far."""
        pa, pb = pair(a, b)
        try:
            doc = compare_recordings(pa, pb)
        except RecordingError as err:
            raise HTTPException(422, str(err)) from None
        return CompareResponse(a=pa.name, b=pb.name, rows=[CompareRow(**r) for r in doc["rows"]],
                               metrics_errors={"a": doc["a"]["metrics_error"], "b": doc["b"]["metrics_error"]})

    @router.post("/compare/open", response_model=OpenResponse, responses={**_REFUSED, **_MISSING, **_NO_VIEWER})
    def compare_open(body: CompareOpenRequest) -> OpenResponse:
        """Write both recordings into one comparison file (their starts at t = 0 on a shared timeline,
        laid out to compare) and open it in rerun's web viewer; it replaces the viewer of a previous
        open."""
        pa, pb = pair(body.a, body.b)
        labels = (body.label_a or "A", body.label_b or "B")
        out = compare_dir() / f"compare-{pa.stem}--{pb.stem}.rrd"
        try:
            write_comparison(pa, pb, out, labels=labels)
        except RecordingError as err:
            raise HTTPException(422, str(err)) from None
        try:
            url, web_port, grpc_port = web_viewer.open(out)
        except RerunViewerError as err:
            raise HTTPException(503, str(err)) from None
        return OpenResponse(name=out.name, url=url, viewer_port=web_port, grpc_port=grpc_port)

    @router.get("/{name}", response_model=RecordingDetail, responses={**_REFUSED, **_MISSING})
    def detail(name: str) -> RecordingDetail:
        """A recording's summary (meta/run, duration, samples, entities) and the metrics
        recomputed from it (as ``softarm recordings show``)."""
        path = resolve(name)
        error = None
        try:
            doc = recording_metrics(path)
        except RecordingError as err:
            error = str(err)
            try:
                doc = {**recording_summary(path), "goal_kind": None, "links": {}, "joints": {}}
            except RecordingError as err2:
                raise HTTPException(422, str(err2)) from None
        return RecordingDetail(
            name=path.name, current=is_current(path.name), size_bytes=doc["size_bytes"], meta=doc["meta"],
            duration_s=doc["duration_s"], samples=doc["samples"], entities=doc["entities"],
            goal_kind=doc["goal_kind"], links=doc["links"], joints=doc.get("joints", {}), metrics_error=error,
        )

    @router.get("/{name}/download", response_class=FileResponse, responses={**_REFUSED, **_MISSING})
    def download(name: str) -> FileResponse:
        """The .rrd file itself (open it with ``rerun FILE``); the current one as flushed so far."""
        path = resolve(name)
        return FileResponse(path, media_type="application/octet-stream", filename=path.name)

    @router.delete("/{name}", response_model=DeleteResponse, responses={**_REFUSED, **_MISSING, **_BUSY})
    def delete(name: str) -> DeleteResponse:
        """Delete a recording; the one being written gets 409."""
        path = resolve(name)
        if is_current(path.name):
            raise HTTPException(409, f"{path.name} is being written now (the current run); it can be deleted "
                                     "once the run ends (switch the plant or the controller, or stop the console)")
        path.unlink()
        logger.info("recording %s deleted", path)
        return DeleteResponse(name=path.name, deleted=True)

    @router.post("/{name}/open", response_model=OpenResponse,
                 responses={**_REFUSED, **_MISSING, **_NO_VIEWER})
    def open_in_rerun(name: str) -> OpenResponse:
        """Start rerun's web viewer (on 127.0.0.1) for this recording and answer its URL; it
        replaces the viewer of a previous open."""
        path = resolve(name)
        try:
            url, web_port, grpc_port = web_viewer.open(path.resolve())
        except RerunViewerError as err:
            raise HTTPException(503, str(err)) from None
        return OpenResponse(name=path.name, url=url, viewer_port=web_port, grpc_port=grpc_port)

    return router
