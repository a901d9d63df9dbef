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
    """A vector series of a recording as (t_s (N,), values (N, k)), sorted by time."""
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    entity = "/" + entity.lstrip("/")
    times, values = [], []
    for chunk in RrdReader(str(path)).stream():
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


def _read_chunks(path: Path) -> tuple[dict, dict[str, list[tuple[np.ndarray, np.ndarray]]], dict[str, list[str]]]:
    """(meta, {entity: [(t_ns, values)]}, {entity: series names}) of a recording,
    in one pass over its chunks; raises :class:`RecordingError` when ``path``
    is not a rerun recording."""
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    meta: dict = {}
    series: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    names: dict[str, list[str]] = {}
    try:
        for chunk in RrdReader(str(path)).stream():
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
    with the summary's fields beside them. Raises :class:`RecordingError` when the
    file is not a recording or lacks plant/q_deg or goal/q_deg."""
    from controllers.metrics import rms_error_deg, step_metrics

    path = Path(path)
    meta, series, names = _read_chunks(path)
    summary = _summary_of(path, meta, series, names)
    missing = [e for e in ("plant/q_deg", "goal/q_deg") if e not in series]
    if missing:
        raise RecordingError(f"{path}: no {' and no '.join(missing)} series; cannot compute step metrics")
    t_ns, q_deg = _joined(series["plant/q_deg"])
    t_goal_ns, goal_deg = _joined(series["goal/q_deg"])
    if not np.array_equal(t_ns, t_goal_ns) or q_deg.shape != goal_deg.shape:
        raise RecordingError(f"{path}: plant/q_deg and goal/q_deg are not sampled together")
    t = t_ns * 1e-9  # the timeline keeps integer nanoseconds: times within 1 ns of the live ones
    q, goal = np.deg2rad(q_deg), np.deg2rad(goal_deg)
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
    return {**summary, "goal_kind": goal_kind, "links": links}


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
