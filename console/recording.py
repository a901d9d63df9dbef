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

__all__ = ["RunArrays", "write_run_recording", "read_series"]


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
