"""Rerun recordings of runs: everything a reviewer needs, logged in columns.

A run's arrays go to one ``.rrd`` file with ``send_columns`` (one call per
quantity, not one per sample), on the ``time`` timeline in seconds of
plant time. Entities (angles in degrees for people, as the plots):

    plant/q_deg, plant/qd_deg_s, plant/p_plus_kpa, plant/p_minus_kpa
    goal/q_deg, command/u, controller/step_time_us, controller/fallbacks
    adaptive/q_ref_deg, adaptive/omega_rad_s2, adaptive/theta (adaptive runs)
    estimator/inertia_kg_m2 (runs that estimate the Grub's inertia)
    meta/run (a text document describing the run, static)

Vector entities carry one series per joint, named by ``SeriesLines``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

__all__ = [
    "RunArrays", "write_run_recording", "read_series", "RecordingError", "recording_summary", "recording_metrics",
    "list_recordings",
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


def _series(rec: rr.RecordingStream, path: str, t_s: np.ndarray, values: np.ndarray, names: list[str]) -> None:
    if values.size == 0:
        return
    values = values.reshape(len(t_s), -1)
    rec.log(path, rr.SeriesLines(names=names[: values.shape[1]]), static=True)
    rec.send_columns(path, indexes=[rr.TimeColumn("time", duration=t_s)], columns=rr.Scalars.columns(scalars=values))


def write_run_recording(
    path: Path,
    run: RunArrays,
    joint_names: tuple[str, ...],
    input_names: tuple[str, ...],
    meta: dict,
    adapted_links: tuple[str, ...] = (),
    theta_names: tuple[str, ...] = (),
) -> Path:
    """Write ``run`` to ``path`` (.rrd) and return the path; ``adapted_links``
    and ``theta_names`` name the adaptive series' columns."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id="softarm", recording_id=f"{meta.get('experiment', 'run')}-{path.stem}")
    rec.save(str(path))
    rec.log("meta/run", rr.TextDocument(json.dumps(meta, indent=2), media_type="text/markdown"), static=True)
    names = list(joint_names)
    t = run.t_s
    _series(rec, "plant/q_deg", t, np.rad2deg(run.q_rad), names)
    _series(rec, "plant/qd_deg_s", t, np.rad2deg(run.qd_rad_s), names)
    _series(rec, "plant/p_plus_kpa", t, run.p_plus_kpa, names)
    _series(rec, "plant/p_minus_kpa", t, run.p_minus_kpa, names)
    _series(rec, "goal/q_deg", t, np.rad2deg(run.q_goal_rad), names)
    _series(rec, "command/u", t, run.u, list(input_names))
    _series(rec, "controller/step_time_us", t, run.step_time_s * 1e6, ["step"])
    _series(rec, "controller/qp_time_us", t, run.qp_time_s * 1e6, ["qp"])
    _series(rec, "controller/fallbacks", t, run.fallbacks.astype(float), ["fallbacks"])
    if run.q_ref_rad is not None:
        _series(rec, "adaptive/q_ref_deg", t, np.rad2deg(run.q_ref_rad), list(adapted_links))
        _series(rec, "adaptive/omega_rad_s2", t, run.omega_rad_s2, list(adapted_links))
        _series(rec, "adaptive/theta", t, run.theta, list(theta_names))
    if run.inertia_kg_m2 is not None:
        _series(rec, "estimator/inertia_kg_m2", t, run.inertia_kg_m2, ["I"])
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


def _read_chunks(path: Path) -> tuple[dict, dict[str, list[tuple[np.ndarray, np.ndarray]]], dict[str, list[str]]]:
    """(meta, {entity: [(t_ns, values)]}, {entity: series names}) of a recording,
    in one pass over its chunks; raises :class:`RecordingError` when ``path``
    is not a rerun recording."""
    import pyarrow.compute as pc

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    meta: dict = {}
    series: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    names: dict[str, list[str]] = {}
    try:
        for chunk in _stream_chunks(path):
            entity = chunk.entity_path.lstrip("/")
            batch = chunk.to_record_batch()
            cols = batch.schema.names
            if chunk.is_static:
                if entity == "meta/run" and "TextDocument:text" in cols:
                    text = batch.column("TextDocument:text").to_pylist()[-1]
                    text = text[0] if isinstance(text, list) else text
                    try:
                        meta = json.loads(text)
                    except (TypeError, ValueError):
                        meta = {"text": text}
                elif "SeriesLines:names" in cols:
                    names[entity] = list(batch.column("SeriesLines:names").to_pylist()[-1] or [])
                continue
            if "Scalars:scalars" not in cols or "time" not in cols:
                continue
            t_ns = pc.cast(batch.column("time"), "int64").to_numpy()
            values = np.array(batch.column("Scalars:scalars").to_pylist(), dtype=float)
            series.setdefault(entity, []).append((t_ns, values.reshape(len(t_ns), -1)))
    except Exception as err:  # rerun raises its own (Rust-side) errors on garbage
        raise RecordingError(f"{path}: not a rerun recording ({type(err).__name__}: {err})") from None
    if not series and not meta:
        raise RecordingError(f"{path}: not a softarm recording (no meta/run and no time series)")
    return meta, series, names


def _joined(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    t = np.concatenate([p[0] for p in parts])
    v = np.concatenate([p[1] for p in parts])
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def _summary_of(path: Path, meta: dict, series: dict, names: dict) -> dict:
    entities = {}
    t_min, t_max = None, None
    for entity in sorted(series):
        t_ns, values = _joined(series[entity])
        entities[entity] = {"columns": int(values.shape[1]), "samples": int(len(t_ns)),
                            "names": names.get(entity, [])}
        if len(t_ns):
            t_min = t_ns[0] if t_min is None else min(t_min, t_ns[0])
            t_max = t_ns[-1] if t_max is None else max(t_max, t_ns[-1])
    main = entities.get("plant/q_deg") or (max(entities.values(), key=lambda e: e["samples"]) if entities else None)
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
    return _summary_of(path, *_read_chunks(path))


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
    meta, series, names = _read_chunks(path)
    summary = _summary_of(path, meta, series, names)
    missing = [e for e in ("plant/q_deg", "goal/q_deg") if e not in series]
    if missing:
        raise RecordingError(f"{path}: no {' and no '.join(missing)} series; cannot compute step metrics")
    t_ns, q_deg = _joined(series["plant/q_deg"])
    t_goal_ns, goal_deg = _joined(series["goal/q_deg"])
    # a writer killed between the two series' last chunks leaves one of them longer: keep
    # the rows both have (the shorter timeline must be the start of the longer one)
    n = min(len(t_ns), len(t_goal_ns))
    if not np.array_equal(t_ns[:n], t_goal_ns[:n]) or q_deg.shape[1:] != goal_deg.shape[1:]:
        raise RecordingError(f"{path}: plant/q_deg and goal/q_deg are not sampled together")
    t_ns, q_deg, goal_deg = t_ns[:n], q_deg[:n], goal_deg[:n]
    return {**summary, **series_metrics(t_ns, q_deg, goal_deg, names.get("plant/q_deg", []))}


def series_metrics(t_ns: np.ndarray, q_deg: np.ndarray, goal_deg: np.ndarray, joint_names=()) -> dict:
    """The metrics of :func:`recording_metrics` from the arrays themselves: sample times in
    integer ns (as the timeline keeps them), q and goal in degrees, shape (N, n). The live
    recorder (:mod:`console.recorder`) calls it on the very arrays it writes, so the live
    numbers and the file's are the same.

    Returns ``{"goal_kind", "links", "joints"}``: ``links`` as :func:`recording_metrics`
    documents, ``joints`` the RMS of goal - q of every joint by name (deg; a steady goal too)."""
    from controllers.metrics import rms_error_deg, step_metrics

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
