"""Rerun recordings of runs: writing an experiment's, reading any back, comparing two.

A run's arrays go to one ``.rrd`` file with ``send_columns`` (one call per
quantity, not one per sample), on the ``time`` timeline in seconds of
plant time, in the layout of :mod:`console.recording_layout` (the one list of entity
paths the live recorder, these readers and the blueprint share). Entities (angles in
degrees for people, as the plots):

    plant/q_deg, plant/qd_deg_s, plant/p_plus_kpa, plant/p_minus_kpa
    goal/q_deg, command/u, controller/step_time_us, controller/qp_time_us, controller/fallbacks
    adaptive/q_ref_deg, adaptive/omega_rad_s2, adaptive/theta (adaptive runs)
    estimator/inertia_kg_m2 (runs that estimate the Grub's inertia)
    meta/run (a text document describing the run, static)

Vector entities carry one series per joint, named by ``SeriesLines``. Every file carries its
blueprint (:func:`console.recording_blueprint.recording_blueprint`), so rerun opens it laid out.

Reading back: :func:`recording_summary`, :func:`recording_metrics` (``softarm recordings
list|show`` and the recordings API), and :func:`compare_recordings` /
:func:`write_comparison` (``softarm recordings compare``: two runs' metrics side by side, and
one file holding both on a shared timeline, laid out to compare).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from controllers.metrics import LINK_METRIC_NAMES, metric_heading, rms_error_deg, step_metrics

from console.recording_layout import (
    COMMAND, DEADLINE_MISSES, EVENTS, FALLBACKS, GOAL, INERTIA, META_RUN, OMEGA, P_MINUS, P_PLUS, Q, Q_REF, QD,
    QP_TIME, SERIES_BY_ENTITY, STEP_TIME, THETA, TIMELINE, RecordingContents,
)

__all__ = [
    "RunArrays", "write_run_recording", "read_series", "RecordingError", "recording_summary", "recording_metrics",
    "list_recordings", "recording_contents", "compare_recordings", "format_comparison", "write_comparison",
]


@dataclass
class RunArrays:
    """The time series of one closed-loop run, one row per control tick."""

    t_s: np.ndarray  # (N,)
    q_rad: np.ndarray  # (N, n)
    qd_rad_s: np.ndarray  # (N, n)
    p_plus_kpa: np.ndarray  # (N, n) or (N, 0)
    p_minus_kpa: np.ndarray
    u: np.ndarray  # (N, nu): the command written
    q_goal_rad: np.ndarray  # (N, n)
    step_time_s: np.ndarray  # (N,): controller time per tick (linearize + build + solve)
    qp_time_s: np.ndarray  # (N,): the QP solver's own time per tick
    fallbacks: np.ndarray  # (N,): problems that fell back to the previous plan
    q_ref_rad: np.ndarray | None = None  # (N, controlled links): adaptive reference model (Eq 4.9)
    omega_rad_s2: np.ndarray | None = None  # (N, controlled links): Omega (Eq 4.12)
    theta: np.ndarray | None = None  # (N, regressor size): the weights Omega is made of
    inertia_kg_m2: np.ndarray | None = None  # (N,): the estimated inertia in the MPC model


def _series(rec: rr.RecordingStream, path: str, t_s: np.ndarray, values: np.ndarray, names: list[str]) -> bool:
    """Log one series (static names, then the columns); False when it has no columns."""
    if values.size == 0:
        return False
    values = values.reshape(len(t_s), -1)
    rec.log(path, rr.SeriesLines(names=names[: values.shape[1]]), static=True)
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t_s)], columns=rr.Scalars.columns(scalars=values))
    return True


def write_run_recording(
    path: Path,
    run: RunArrays,
    joint_names: tuple[str, ...],
    input_names: tuple[str, ...],
    meta: dict,
    adapted_links: tuple[str, ...] = (),
    theta_names: tuple[str, ...] = (),
) -> Path:
    """Write ``run`` to ``path`` (.rrd) with its blueprint and return the path; ``adapted_links``
    and ``theta_names`` name the adaptive series' columns."""
    from console.recording_blueprint import recording_blueprint

    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id="softarm", recording_id=f"{meta.get('experiment', 'run')}-{path.stem}")
    rec.save(str(path))
    rec.log(META_RUN, rr.TextDocument(json.dumps(meta, indent=2), media_type="text/markdown"), static=True)
    contents = RecordingContents(joint_names=tuple(joint_names), input_names=tuple(input_names), series=frozenset(),
                                 adapted_links=tuple(adapted_links), theta_names=tuple(theta_names),
                                 title=f"{meta.get('plant', '')}, {meta.get('label', meta.get('controller', ''))}")
    t = run.t_s
    columns = [(Q, run.q_rad), (QD, run.qd_rad_s), (P_PLUS, run.p_plus_kpa), (P_MINUS, run.p_minus_kpa),
               (GOAL, run.q_goal_rad), (COMMAND, run.u), (STEP_TIME, run.step_time_s * 1e6),
               (QP_TIME, run.qp_time_s * 1e6), (FALLBACKS, run.fallbacks.astype(float))]
    if run.q_ref_rad is not None:
        columns += [(Q_REF, run.q_ref_rad), (OMEGA, run.omega_rad_s2), (THETA, run.theta)]
    if run.inertia_kg_m2 is not None:
        columns.append((INERTIA, run.inertia_kg_m2))
    written = set()
    for series, values in columns:
        values = np.asarray(values, dtype=float)
        if _series(rec, series.entity, t, np.rad2deg(values) if series.degrees else values,
                   series.names(contents)):
            written.add(series.entity)
    rec.send_blueprint(recording_blueprint(dataclasses.replace(contents, series=frozenset(written))),
                       make_active=True, make_default=True)
    rec.flush()
    rec.disconnect()
    return path


def read_series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """A vector series of a recording as (t_s (N,), values (N, k)), sorted by time (a file cut
    off at its end is read up to its last complete message)."""
    import pyarrow.compute as pc

    entity = "/" + entity.lstrip("/")
    times, values = [], []
    for chunk in _stream_chunks(Path(path)):
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        times.append(pc.cast(batch.column("time"), "int64").to_numpy() * 1e-9)
        values.append(np.array(batch.column("Scalars:scalars").to_pylist(), dtype=float))
    if not times:
        raise KeyError(f"{path}: no series {entity!r}")
    t, v = np.concatenate(times), np.concatenate(values)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


# -- reading recordings back (``softarm recordings list|show``) ---------------------


class RecordingError(ValueError):
    """A file that is not a readable softarm recording."""


# An .rrd file: a 12-byte stream header ("RRF2", version, options), then messages, each a
# 16-byte header (kind: u64, payload length: u64, little-endian) and its payload; kind 0
# ends the stream (a footer may follow). A file whose writer was killed ends early.
_RRD_MAGIC = b"RRF2"
_RRD_HEADER_BYTES = 12
_RRD_MESSAGE_HEADER_BYTES = 16


def complete_prefix_bytes(path: Path) -> int:
    """How many leading bytes of ``path`` hold complete rerun messages: the whole file for
    a finished recording, less for one whose writer was killed (or is still writing), and
    0 when the file does not start like a rerun recording."""
    import struct

    size = Path(path).stat().st_size
    with open(path, "rb") as f:
        if f.read(4) != _RRD_MAGIC:
            return 0
        offset = _RRD_HEADER_BYTES
        while offset + _RRD_MESSAGE_HEADER_BYTES <= size:
            f.seek(offset)
            kind, length = struct.unpack("<QQ", f.read(_RRD_MESSAGE_HEADER_BYTES))
            end = offset + _RRD_MESSAGE_HEADER_BYTES + length
            if end > size:
                break  # the last message was cut off
            offset = end
            if kind == 0:  # end of stream: what follows is the footer
                return size
        return min(offset, size)


def _stream_chunks(path: Path):
    """The chunks of ``path``, tolerating a cut-off tail: a recording whose writer died
    (SIGKILL, power loss) or that is being written now ends in a partial message, on which
    rerun's reader refuses the whole file; then the complete messages before it are read
    (from a temporary copy) and the partial one is left out."""
    import shutil
    import tempfile
    import warnings

    from rerun.chunk import RrdReader

    complete = complete_prefix_bytes(path)
    size = Path(path).stat().st_size
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")  # every unfinished file lacks it
        if complete >= size or complete <= _RRD_HEADER_BYTES:
            yield from RrdReader(str(path)).stream()  # finished (or garbage: rerun says why)
            return
        with tempfile.TemporaryDirectory(prefix="softarm-rrd-") as tmp:
            copy = Path(tmp) / Path(path).name
            with open(path, "rb") as src, open(copy, "wb") as dst:
                shutil.copyfileobj(_LimitedReader(src, complete), dst)
            yield from RrdReader(str(copy)).stream()


class _LimitedReader:
    """The first ``limit`` bytes of a binary file object (for ``shutil.copyfileobj``)."""

    def __init__(self, f, limit: int) -> None:
        self._f, self._left = f, limit

    def read(self, n: int = -1) -> bytes:
        if self._left <= 0:
            return b""
        n = self._left if n < 0 else min(n, self._left)
        data = self._f.read(n)
        self._left -= len(data)
        return data


@dataclass
class _Read:
    """What a pass over a recording's chunks found."""

    meta: dict
    series: dict[str, list[tuple[np.ndarray, np.ndarray]]]  # entity: [(t_ns, values (k, columns))]
    names: dict[str, list[str]]  # entity: its series' names
    events: dict[str, list[tuple[np.ndarray, list[str], list[str]]]]  # entity: [(t_ns, texts, levels)]


def _read_chunks(path: Path) -> _Read:
    """The meta/run document, every time series with its names and every text log of a
    recording, in one pass over its chunks; raises :class:`RecordingError` when ``path`` is not
    a rerun recording."""
    import pyarrow.compute as pc

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    read = _Read({}, {}, {}, {})
    try:
        for chunk in _stream_chunks(path):
            entity = chunk.entity_path.lstrip("/")
            batch = chunk.to_record_batch()
            cols = batch.schema.names
            if chunk.is_static:
                if entity == META_RUN and "TextDocument:text" in cols:
                    text = batch.column("TextDocument:text").to_pylist()[-1]
                    text = text[0] if isinstance(text, list) else text
                    try:
                        read.meta = json.loads(text)
                    except (TypeError, ValueError):
                        read.meta = {"text": text}
                elif "SeriesLines:names" in cols:
                    read.names[entity] = list(batch.column("SeriesLines:names").to_pylist()[-1] or [])
                continue
            if TIMELINE not in cols:
                continue
            t_ns = pc.cast(batch.column(TIMELINE), "int64").to_numpy()
            if "Scalars:scalars" in cols:
                values = np.array(batch.column("Scalars:scalars").to_pylist(), dtype=float)
                read.series.setdefault(entity, []).append((t_ns, values.reshape(len(t_ns), -1)))
            elif "TextLog:text" in cols and entity.startswith(EVENTS + "/"):
                texts = [t[0] if isinstance(t, list) else t for t in batch.column("TextLog:text").to_pylist()]
                levels = ([lv[0] if isinstance(lv, list) else lv for lv in batch.column("TextLog:level").to_pylist()]
                          if "TextLog:level" in cols else ["INFO"] * len(texts))
                read.events.setdefault(entity, []).append((t_ns, texts, levels))
    except Exception as err:  # rerun raises its own (Rust-side) errors on garbage
        raise RecordingError(f"{path}: not a rerun recording ({type(err).__name__}: {err})") from None
    if not read.series and not read.meta:
        raise RecordingError(f"{path}: not a softarm recording (no meta/run and no time series)")
    return read


def _joined(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    t = np.concatenate([p[0] for p in parts])
    v = np.concatenate([p[1] for p in parts])
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def _summary_of(path: Path, read: _Read) -> dict:
    meta, series, names = read.meta, read.series, read.names
    entities = {}
    t_min, t_max = None, None
    for entity in sorted(series):
        t_ns, values = _joined(series[entity])
        entities[entity] = {"columns": int(values.shape[1]), "samples": int(len(t_ns)),
                            "names": names.get(entity, [])}
        if len(t_ns):
            t_min = t_ns[0] if t_min is None else min(t_min, t_ns[0])
            t_max = t_ns[-1] if t_max is None else max(t_max, t_ns[-1])
    main = entities.get(Q.entity) or (max(entities.values(), key=lambda e: e["samples"]) if entities else None)
    return {
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "meta": meta,
        "duration_s": float((t_max - t_min) * 1e-9) if t_min is not None else 0.0,
        "samples": main["samples"] if main else 0,
        "entities": entities,
    }


def recording_summary(path: Path) -> dict:
    """What a recording holds: its meta/run document (parsed JSON), size,
    duration (s of the ``time`` timeline), number of samples (rows of
    plant/q_deg) and every time-series entity with its column count.
    Raises :class:`RecordingError` for a file that is not a recording."""
    path = Path(path)
    return _summary_of(path, _read_chunks(path))


def recording_metrics(path: Path) -> dict:
    """The step metrics recomputed from a recording, as the experiments compute
    them live: :func:`controllers.metrics.step_metrics` on plant/q_deg against
    goal/q_deg (in rad), for the links whose goal moves. A goal that changes at
    most samples (a sine) gets the RMS error only, as in the sine experiments.

    Returns ``{"links": {"<link>": {metric: value or None}}, "goal_kind": ...}``
    with the summary's fields beside them, and ``"joints"``: the RMS tracking error of
    every joint by name (:func:`series_metrics`). Raises :class:`RecordingError` when the
    file is not a recording or lacks plant/q_deg or goal/q_deg. A file cut off at its end
    (a killed writer) is read up to its last complete message."""
    path = Path(path)
    read = _read_chunks(path)
    return {**_summary_of(path, read), **_metrics_of(path, read)}


def _metrics_of(path: Path, read: _Read) -> dict:
    """:func:`series_metrics` of a recording read (plant/q_deg against goal/q_deg)."""
    series, names = read.series, read.names
    missing = [e for e in (Q.entity, GOAL.entity) if e not in series]
    if missing:
        raise RecordingError(f"{path}: no {' and no '.join(missing)} series; cannot compute step metrics")
    t_ns, q_deg = _joined(series[Q.entity])
    t_goal_ns, goal_deg = _joined(series[GOAL.entity])
    # a writer killed between the two series' last chunks leaves one of them longer: keep
    # the rows both have (the shorter timeline must be the start of the longer one)
    n = min(len(t_ns), len(t_goal_ns))
    if not np.array_equal(t_ns[:n], t_goal_ns[:n]) or q_deg.shape[1:] != goal_deg.shape[1:]:
        raise RecordingError(f"{path}: plant/q_deg and goal/q_deg are not sampled together")
    t_ns, q_deg, goal_deg = t_ns[:n], q_deg[:n], goal_deg[:n]
    return series_metrics(t_ns, q_deg, goal_deg, names.get(Q.entity, []))


def series_metrics(t_ns: np.ndarray, q_deg: np.ndarray, goal_deg: np.ndarray, joint_names=()) -> dict:
    """The metrics of :func:`recording_metrics` from the arrays themselves: sample times in
    integer ns (as the timeline keeps them), q and goal in degrees, shape (N, n). The live
    recorder (:mod:`console.recorder`) calls it on the very arrays it writes, so the live
    numbers and the file's are the same.

    Returns ``{"goal_kind", "links", "joints"}``: ``links`` as :func:`recording_metrics`
    documents, ``joints`` the RMS of goal - q of every joint by name (deg; a steady goal too)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    q_deg = np.asarray(q_deg, dtype=float).reshape(len(t_ns), -1)
    goal_deg = np.asarray(goal_deg, dtype=float).reshape(len(t_ns), -1)
    n = q_deg.shape[1]
    labels = [str(joint_names[j]) if j < len(joint_names) else str(j + 1) for j in range(n)]
    if len(t_ns) == 0:
        return {"goal_kind": "none", "links": {}, "joints": {}}
    t = t_ns * 1e-9  # the timeline keeps integer nanoseconds: times within 1 ns of the live ones
    q, goal = np.deg2rad(q_deg), np.deg2rad(goal_deg)
    finite = np.all(np.isfinite(q) & np.isfinite(goal), axis=0)
    joints = {labels[j]: (float(rms_error_deg(q[:, [j]], goal[:, [j]])[0]) if finite[j] else None)
              for j in range(n)}
    changes = np.diff(goal, axis=0) != 0
    moving = [j for j in range(goal.shape[1]) if changes[:, j].any()]
    n_changes = int(np.any(changes[:, moving], axis=1).sum()) if moving else 0
    goal_kind = "none" if not moving else ("sine" if n_changes > len(t) // 2 else "steps")
    links: dict[str, dict] = {}
    if goal_kind == "sine":
        rms = rms_error_deg(q[:, moving], goal[:, moving])
        links = {str(j + 1): {"rms_error_deg": float(r)} for j, r in zip(moving, rms)}
    elif goal_kind == "steps":
        numbers = [j + 1 for j in moving]
        per_link = step_metrics(t, q[:, moving], goal[:, moving], link_numbers=numbers)
        links = {str(link): per_link[link].as_dict() for link in numbers}
    return {"goal_kind": goal_kind, "links": links, "joints": joints}


def list_recordings(directory: Path) -> list[dict]:
    """Every ``.rrd`` under ``directory`` (recursively), newest first (by
    modification time): ``{"path": relative to directory, "size_bytes",
    "mtime", "duration_s", "plant", "controller", "label", "error"}``;
    a file that cannot be read has its ``error`` set and no duration.
    Raises ``FileNotFoundError`` when ``directory`` is not a folder."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such directory")
    files = sorted(directory.rglob("*.rrd"), key=lambda p: (p.stat().st_mtime, str(p)), reverse=True)
    rows = []
    for path in files:
        row = {"path": path.relative_to(directory).as_posix(), "size_bytes": path.stat().st_size,
               "mtime": path.stat().st_mtime, "duration_s": None, "plant": None, "controller": None,
               "label": None, "error": None}
        try:
            summary = recording_summary(path)
        except RecordingError as err:
            row["error"] = str(err)
        else:
            meta = summary["meta"]
            row["duration_s"] = summary["duration_s"]
            row.update({k: meta.get(k) for k in ("plant", "controller", "label")})
        rows.append(row)
    return rows


def format_size(n_bytes: int) -> str:
    """``n_bytes`` for people: kB below 1 MB, else MB (decimal units)."""
    return f"{n_bytes / 1e3:.1f} kB" if n_bytes < 1_000_000 else f"{n_bytes / 1e6:.1f} MB"


# -- comparing two recordings (``softarm recordings compare``) -----------------------


def recording_contents(path: Path) -> RecordingContents:
    """What a recording holds, as its blueprint needs it (:class:`RecordingContents`), read from
    the file: joints and inputs from its series' names (else from meta/run), the series it has."""
    return _contents_of(_read_chunks(Path(path)))


def _contents_of(read: _Read) -> RecordingContents:
    meta, names = read.meta, read.names
    period = 1.0 / meta["control_rate_hz"] if isinstance(meta.get("control_rate_hz"), (int, float)) else None
    return RecordingContents(
        joint_names=tuple(names.get(Q.entity) or meta.get("joint_names") or ()),
        input_names=tuple(names.get(COMMAND.entity) or meta.get("input_names") or ()),
        series=frozenset(e for e in read.series if e in SERIES_BY_ENTITY),
        adapted_links=tuple(names.get(Q_REF.entity) or ()),
        theta_names=tuple(names.get(THETA.entity) or ()),
        control_period_s=period,
        title=f"{meta.get('plant', '?')}, {meta.get('controller', '?')}",
    )


def _finite(read: _Read, series) -> np.ndarray:
    if series.entity not in read.series:
        return np.zeros(0)
    values = _joined(read.series[series.entity])[1][:, 0]
    return values[np.isfinite(values)]


def _timing_of(read: _Read) -> dict:
    """The controller's step times (median, p99, max, us), and the deadline misses (live runs) or
    QP fallbacks (experiments) of a recording read; None where it has no such series."""
    step = _finite(read, STEP_TIME)
    misses, fallbacks = _finite(read, DEADLINE_MISSES), _finite(read, FALLBACKS)
    pct = (lambda q: float(np.percentile(step, q))) if len(step) else (lambda q: None)
    return {
        "step_time_us": {"median": pct(50), "p99": pct(99), "max": float(step.max()) if len(step) else None},
        "deadline_misses": int(misses[-1]) if len(misses) else None,
        "fallbacks": int(fallbacks.sum()) if len(fallbacks) else None,
    }


def _side(path: Path, read: _Read) -> dict:
    """One recording's column of a comparison."""
    try:
        metrics, error = _metrics_of(path, read), None
    except RecordingError as err:
        metrics, error = {"goal_kind": None, "links": {}, "joints": {}}, str(err)
    summary = _summary_of(path, read)
    counts = {kind: sum(len(texts) for _t, texts, _l in read.events.get(f"{EVENTS}/{kind}", []))
              for kind in ("gains", "adaptive_gains", "goal", "payload", "estop", "fault")}
    return {"path": str(path), "meta": read.meta, "duration_s": summary["duration_s"], "samples": summary["samples"],
            **metrics, "timing": _timing_of(read), "events": counts, "metrics_error": error}


_LINK_METRICS = tuple((name, metric_heading(name, "[]")) for name in LINK_METRIC_NAMES)


def compare_recordings(a: Path, b: Path) -> dict:
    """Two recordings' metrics side by side: ``{"a": ..., "b": ..., "rows": [{"metric", "a", "b"}]}``,
    each side what :func:`recording_metrics` gives (the step metrics of the links whose goal moves,
    every joint's RMS tracking error) with the run's weights at its start, the controller's step
    times, deadline misses or fallbacks and how many events of each kind; the rows are what
    ``softarm recordings compare`` prints (None: the recording has no such number). Raises
    :class:`RecordingError` when either file is not a recording."""
    sides = [_side(Path(p), _read_chunks(Path(p))) for p in (a, b)]
    return {"a": sides[0], "b": sides[1], "rows": _comparison_rows(*sides)}


def _comparison_rows(a: dict, b: dict) -> list[dict]:
    rows: list[dict] = []

    def row(metric: str, get) -> None:
        values = []
        for side in (a, b):
            try:
                values.append(get(side))
            except (KeyError, TypeError, IndexError):
                values.append(None)
        if any(v is not None for v in values):
            rows.append({"metric": metric, "a": values[0], "b": values[1]})

    for key in ("plant", "controller", "label", "experiment", "record_rate"):
        row(key, lambda s, k=key: s["meta"][k])
    row("duration [s]", lambda s: s["duration_s"])
    row("samples", lambda s: s["samples"])
    row("goal", lambda s: s["goal_kind"])
    gains = sorted({*(a["meta"].get("weights_at_start") or {}), *(b["meta"].get("weights_at_start") or {})})
    for gain in gains:
        row(f"weight {gain} at start", lambda s, g=gain: _gain_text(s["meta"]["weights_at_start"][g]))
    if a["meta"].get("weight_factors") or b["meta"].get("weight_factors"):
        row("weight factors (tuning)", lambda s: json.dumps(s["meta"]["weight_factors"]))
    links = sorted({*a["links"], *b["links"]}, key=lambda k: (len(k), k))
    for link in links:
        for key, label in _LINK_METRICS:
            row(f"link {link} {label}", lambda s, k=key, li=link: s["links"][li][k])
    for joint in dict.fromkeys([*a["joints"], *b["joints"]]):
        row(f"RMS tracking error {joint} [deg]", lambda s, j=joint: s["joints"][j])
    for key in ("median", "p99", "max"):
        row(f"step time {key} [us]", lambda s, k=key: s["timing"]["step_time_us"][k])
    row("deadline misses", lambda s: s["timing"]["deadline_misses"])
    row("QP fallbacks", lambda s: s["timing"]["fallbacks"])
    for kind in ("gains", "adaptive_gains", "goal", "payload", "estop", "fault"):
        row(f"events: {kind}", lambda s, k=kind: s["events"][k] or None)
    return rows


def _gain_text(value) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(f"{v:.4g}" if isinstance(v, (int, float)) else str(v) for v in value) + "]"
    return f"{value:.4g}" if isinstance(value, (int, float)) else str(value)


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def format_comparison(doc: dict, labels: tuple[str, str] = ("A", "B"), markdown: bool = False) -> str:
    """The rows of :func:`compare_recordings` as a table: plain text (the terminal) or markdown
    (the comparison file's metrics document); the header names each side's file."""
    la, lb = labels
    header = [f"{la}: {Path(doc['a']['path']).name}", f"{lb}: {Path(doc['b']['path']).name}"]
    cells = [(r["metric"], _cell(r["a"]), _cell(r["b"])) for r in doc["rows"]]
    if markdown:
        lines = [f"| metric | {header[0]} | {header[1]} |", "|---|---|---|"]
        lines += [f"| {m} | {x} | {y} |" for m, x, y in cells]
        return "\n".join(lines)
    w0 = max(len("metric"), *(len(m) for m, _x, _y in cells)) if cells else len("metric")
    w1 = max(len(la), *(len(x) for _m, x, _y in cells)) if cells else len(la)
    lines = [f"{la} = {doc['a']['path']}", f"{lb} = {doc['b']['path']}", "",
             f"{'metric':<{w0}}  {la:>{w1}}  {lb}", "-" * (w0 + w1 + 4 + max(len(lb), 8))]
    lines += [f"{m:<{w0}}  {x:>{w1}}  {y}" for m, x, y in cells]
    return "\n".join(lines)


def write_comparison(a: Path, b: Path, out: Path, labels: tuple[str, str] = ("A", "B"), align: str = "start") -> Path:
    """One ``.rrd`` holding both recordings, for rerun: every series and event of ``a`` under
    ``A/`` and of ``b`` under ``B/`` (:data:`console.recording_layout.COMPARE_PREFIXES`), their
    meta/run documents, the metrics side by side (``compare/metrics``) and the comparison
    blueprint (:func:`console.recording_blueprint.comparison_blueprint`). ``align="start"`` puts
    both runs' first samples at t = 0 on the shared ``time`` timeline (``"none"``: their sim
    times as recorded). The 3D arms are left out (two arms share one URDF's frame names).
    Returns ``out``; raises :class:`RecordingError` when either file is not a recording."""
    from console.recording_blueprint import comparison_blueprint
    from console.recording_layout import COMPARE_METRICS, COMPARE_PREFIXES

    if align not in ("start", "none"):
        raise ValueError(f"align must be 'start' or 'none', got {align!r}")
    reads = [_read_chunks(Path(p)) for p in (a, b)]
    doc = {"a": _side(Path(a), reads[0]), "b": _side(Path(b), reads[1])}
    doc["rows"] = _comparison_rows(doc["a"], doc["b"])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id="softarm", recording_id=f"compare-{Path(a).stem}-{Path(b).stem}")
    rec.save(str(out))
    for read, prefix in zip(reads, COMPARE_PREFIXES):
        starts = [_joined(parts)[0][0] for parts in read.series.values() if parts]
        shift = int(min(starts)) if align == "start" and starts else 0
        rec.log(f"{prefix}/{META_RUN}", rr.TextDocument(json.dumps(read.meta, indent=2), media_type="text/markdown"),
                static=True)
        for entity, parts in read.series.items():
            t_ns, values = _joined(parts)
            rec.log(f"{prefix}/{entity}", rr.SeriesLines(names=read.names.get(entity, [])), static=True)
            rec.send_columns(f"{prefix}/{entity}", indexes=[rr.TimeColumn(TIMELINE, duration=_td64(t_ns - shift))],
                             columns=rr.Scalars.columns(scalars=values))
        for entity, parts in read.events.items():
            t_ns = np.concatenate([p[0] for p in parts])
            texts = [t for p in parts for t in p[1]]
            levels = [lv for p in parts for lv in p[2]]
            order = np.argsort(t_ns, kind="stable")
            rec.send_columns(f"{prefix}/{entity}", indexes=[rr.TimeColumn(TIMELINE, duration=_td64(t_ns[order] - shift))],
                             columns=rr.TextLog.columns(text=[texts[i] for i in order], level=[levels[i] for i in order]))
    table = format_comparison(doc, labels, markdown=True)
    rec.log(COMPARE_METRICS, rr.TextDocument(f"# {labels[0]} against {labels[1]}\n\n{table}\n",
                                             media_type="text/markdown"), static=True)
    contents = [_contents_of(r) for r in reads]
    rec.send_blueprint(comparison_blueprint(contents[0], contents[1], *COMPARE_PREFIXES, *labels),
                       make_active=True, make_default=True)
    rec.flush()
    rec.disconnect()
    return out


def _td64(t_ns: np.ndarray) -> np.ndarray:
    return np.asarray(t_ns, dtype=np.int64).view("timedelta64[ns]")
