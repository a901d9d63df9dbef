"""Run an experiment headless: simulate, measure, report (docs/architecture.md, "Contracts").

``run_experiment(experiment, out_dir)`` runs every controller of the
experiment against the same simulated plant and goal script, and writes
into ``out_dir``:

- ``metrics.json`` (the contract of docs/architecture.md: per run, per link, the step
  metrics, the controller's step time and its solver failures),
- one ``<label>.rrd`` rerun recording per run,
- ``responses.png`` (q and q_goal per link, all controllers) and, for
  ``model-accuracy``, ``predictions.png``; ``adaptation.png`` (theta over
  time, Fig 4.5) and ``estimates.png`` (estimated inertia, Fig 4.1) where
  they apply, and ``theta-m0-<label>.json`` for every warmed-up theta.

It returns the metrics document; :func:`format_table` prints it beside the
thesis's numbers.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

import plant
from console.experiments.schema import ControllerSection, Experiment, ExperimentError
from console.loop.core import control_ticks
from console.recording import RunArrays, write_run_recording
from controllers import linearization as lin
from controllers.adaptive import AdaptiveGains, AdaptiveMPC
from controllers.catalog import ADAPTIVE_NAMES
from controllers.inertia import EstimatingMPC
from controllers.theta import ThetaFileError, load_theta, save_theta
from controllers.gains import ImpedanceMPCWeights, PressureMPCWeights, weight_set
from controllers.goals import SineTrajectory, StepSequence
from controllers.metrics import LINK_METRIC_NAMES, metric_heading, rms_error_deg, step_metrics
from controllers.registry import make_controller
from plant.impedance import ImpedanceArm
from plant.integrators import rk4_step
from plant.simulator import SimConfig, SimulatedPlant, make_simulated_plant

__all__ = ["run_experiment", "format_table", "Progress"]

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]  # (label, done, total)


@dataclass
class _Setup:
    experiment: Experiment
    true_model: plant.ArmModel
    nominal: plant.ArmModel
    joints: tuple[int, ...]  # controlled joints, 0-based
    goal: Any


# -- building the pieces ----------------------------------------------------------


def _sim_config(e: Experiment) -> SimConfig:
    p = e.plant
    return SimConfig(
        payload_location=p.payload_location,
        payload_schedule=tuple(tuple(x) for x in p.payload_schedule),
        mass_scale=p.mass_scale,
        inertia_scale=p.inertia_scale,
        param_scale=dict(p.param_scale),
        q_noise_std_rad=math.radians(p.q_noise_std_deg),
        qd_noise_std_rad_s=math.radians(p.qd_noise_std_deg_s),
        pressure_noise_std_kpa=p.pressure_noise_std_kpa,
        sensor_latency_s=p.sensor_latency_s,
        pressure_saturation_kpa=p.pressure_saturation_kpa,
        valve_flow_limit_kpa_s=p.valve_flow_limit_kpa_s or math.inf,
        initial_q_rad=None if p.initial_q_deg is None else tuple(math.radians(v) for v in p.initial_q_deg),
    )


def _nominal_model(e: Experiment) -> plant.ArmModel:
    """The controllers' model: the nominal plant, wrong on purpose as configured."""
    cm = e.controller_model
    model = plant.load_model(e.plant.name, cm.payload_kg, e.plant.payload_location, e.plant.joints)
    rng = np.random.default_rng(e.seed)
    n = model.n_joints
    if cm.mass_perturbation or cm.inertia_perturbation:
        mass = np.maximum(0.05, 1.0 + rng.uniform(-1.0, 1.0, n) * cm.mass_perturbation)
        inertia = np.maximum(0.05, 1.0 + rng.uniform(-1.0, 1.0, n) * cm.inertia_perturbation)
        model = model.perturbed(mass, inertia)
        log.info("controller model: mass x %s, inertia x %s", np.round(mass, 2), np.round(inertia, 2))
    if cm.param_scale:
        try:
            model = model.with_params(**{k: getattr(model.params, k) * v for k, v in cm.param_scale.items()})
        except AttributeError as err:
            raise ExperimentError(f"controller_model.param_scale: {err}") from None
    return model


def _goal(e: Experiment, n_joints: int, joints: tuple[int, ...]):
    g = e.goal
    direction = np.ones(len(joints)) if g.direction is None else np.asarray(g.direction, float)
    if direction.shape != (len(joints),):
        raise ExperimentError(f"goal.direction needs one factor per link in goal.links ({len(joints)})")
    offset = np.deg2rad(np.broadcast_to(np.asarray(g.offset_deg, float), (n_joints,))) if np.ndim(g.offset_deg) == 0 \
        else np.deg2rad(np.asarray(g.offset_deg, float))
    if offset.shape != (n_joints,):
        raise ExperimentError(f"goal.offset_deg needs one value or {n_joints} (one per joint)")
    amplitude = math.radians(g.amplitude_deg) * direction
    if g.kind == "sine":
        return SineTrajectory(amplitude, g.period_s, offset, joints, n_joints)
    return StepSequence.alternating(n_joints, joints, amplitude, g.hold_s, g.n_steps, start_s=g.start_s, offset_rad=offset)


def _setup(e: Experiment) -> _Setup:
    try:
        true_model = plant.load_model(e.plant.name, e.plant.payload_kg, e.plant.payload_location, e.plant.joints)
    except ValueError as err:
        raise ExperimentError(f"plant: {err}") from None
    n = true_model.n_joints
    bad = [link for link in e.goal.links if link > n]
    if bad:
        raise ExperimentError(f"goal.links: {e.plant.name} has links 1..{n}, not {bad}")
    joints = tuple(link - 1 for link in e.goal.links)
    return _Setup(e, true_model, _nominal_model(e), joints, _goal(e, n, joints))


def _weights(section: ControllerSection, model: plant.ArmModel, joints: tuple[int, ...], factors: dict | None = None):
    """The section's weight set (the thesis's by default), with the section's weights
    (scalars broadcast) on top, times the tuning ``factors`` ({"alpha": f, ...}) when given."""
    base = weight_set(model, section.weight_set, joints).model_dump()
    cls = ImpedanceMPCWeights if isinstance(model, ImpedanceArm) else PressureMPCWeights
    for key, value in section.weights.items():
        if key not in base:
            raise ExperimentError(f"controllers.{section.name}.weights: unknown weight {key!r}; known: {sorted(base)}")
        base[key] = tuple(value) if isinstance(value, tuple) else (float(value),) * len(joints)
    for key, factor in (factors or {}).items():
        base[key] = tuple(v * factor for v in base[key])
    try:
        return cls(**base)
    except ValueError as err:
        raise ExperimentError(f"controllers.{section.name}.weights: {err}") from None


# -- closed loop -------------------------------------------------------------------------


def _controller(setup: _Setup, section: ControllerSection, dt: float, horizon: int, factors: dict | None):
    """The section's controller for the experiment's nominal model."""
    e = setup.experiment
    nominal = setup.nominal
    try:
        if section.model_inertia_kg_m2 is not None:
            nominal = nominal.with_joint_inertia(section.model_inertia_kg_m2)
        gains = AdaptiveGains(**section.adaptive_gains) if section.adaptive_gains is not None else None
        regression = setup.true_model if section.regression == "true" else None
        return make_controller(
            section.name, nominal, dt, horizon,
            weights=_weights(section, nominal, setup.joints, factors),
            joints=setup.joints, backend=e.backend, options=dict(section.options),
            adaptive_gains=gains, regressor=section.regressor, regression_model=regression,
        )
    except (ValueError, TypeError) as err:
        raise ExperimentError(f"controllers.{section.display}: {err}") from None


def _run_loop(
    ctl, sim: SimulatedPlant, goal, n_ticks: int, rate_hz: float, progress: Progress | None, label: str
) -> RunArrays:
    """Tick ``ctl`` against ``sim`` for ``n_ticks`` control periods (:func:`console.loop.core.control_ticks`),
    recording everything."""
    info = sim.info
    n, nu = info.n_joints, info.n_inputs
    pneumatic = info.input_kind == plant.InputKind.PRESSURE
    arrays = RunArrays(
        t_s=np.empty(n_ticks), q_rad=np.empty((n_ticks, n)), qd_rad_s=np.empty((n_ticks, n)),
        p_plus_kpa=np.empty((n_ticks, n if pneumatic else 0)), p_minus_kpa=np.empty((n_ticks, n if pneumatic else 0)),
        u=np.empty((n_ticks, nu)), q_goal_rad=np.empty((n_ticks, n)), step_time_s=np.empty(n_ticks),
        qp_time_s=np.empty(n_ticks), fallbacks=np.empty(n_ticks, int),
    )
    adaptive = isinstance(ctl, AdaptiveMPC)
    estimating = isinstance(ctl, EstimatingMPC)
    if adaptive:
        k_links = len(ctl.joints)
        arrays.q_ref_rad = np.empty((n_ticks, k_links))
        arrays.omega_rad_s2 = np.empty((n_ticks, k_links))
        arrays.theta = np.empty((n_ticks, ctl.parameters().size))
    if estimating:
        arrays.inertia_kg_m2 = np.empty(n_ticks)
    every = max(1, n_ticks // 100)
    for tick in control_ticks(sim, ctl, goal, n_ticks, rate_hz):
        k, m, out = tick.k, tick.measurement, tick.output
        arrays.step_time_s[k] = tick.step_s
        arrays.t_s[k] = tick.t_s
        arrays.q_rad[k], arrays.qd_rad_s[k] = m.q_rad, m.qd_rad_s
        arrays.p_plus_kpa[k], arrays.p_minus_kpa[k] = m.p_plus_kpa, m.p_minus_kpa
        arrays.u[k], arrays.q_goal_rad[k] = out.u, tick.q_goal_rad
        arrays.qp_time_s[k] = out.plan.solver_time_s
        arrays.fallbacks[k] = int(out.plan.fallback.sum())
        if adaptive:
            tel = ctl.telemetry
            arrays.q_ref_rad[k], arrays.omega_rad_s2[k], arrays.theta[k] = tel.q_ref_rad, tel.omega_rad_s2, tel.theta
        if estimating:
            arrays.inertia_kg_m2[k] = ctl.estimate_kg_m2
        if progress and (k % every == 0 or k == n_ticks - 1):
            progress(label, k + 1, n_ticks)
    return arrays


def simulate_closed_loop(
    setup: _Setup, section: ControllerSection, progress: Progress | None = None,
    factors: dict | None = None, duration_s: float | None = None, controller=None,
) -> RunArrays:
    """One controller against the simulated plant for the experiment's duration
    (``controller``: an already built one, e.g. one whose theta was warmed up)."""
    e = setup.experiment
    rate = section.rate_hz or e.rate_hz
    horizon = section.horizon or e.horizon
    dt = 1.0 / rate
    ctl = controller or _controller(setup, section, dt, horizon, factors)
    if isinstance(ctl, AdaptiveMPC):
        ctl.reference_passthrough = e.goal.kind == "sine"  # thesis: q_ref = q_goal for sines
    sim = make_simulated_plant(setup.true_model, _sim_config(e), seed=e.seed, backend=e.plant.backend)
    n_ticks = int(round((duration_s or e.duration_s) * rate))
    return _run_loop(ctl, sim, setup.goal, n_ticks, rate, progress, section.display)


def warm_up_theta(setup: _Setup, section: ControllerSection, out_dir: Path, progress: Progress | None = None):
    """theta_{m=0} (Sec 4.2.3): the adaptive controller run for
    ``adaptation.warmup_s`` on the arm without payload, the same goal script
    repeated; returns the controller (theta settled) and the saved file."""
    e = setup.experiment
    rate = section.rate_hz or e.rate_hz
    dt = 1.0 / rate
    ctl = _controller(setup, section, dt, section.horizon or e.horizon, None)
    ctl.reference_passthrough = e.goal.kind == "sine"
    bare = setup.true_model.with_payload(0.0)
    config = dataclasses.replace(_sim_config(e), payload_schedule=())
    sim = make_simulated_plant(bare, config, seed=e.seed + 1, backend=e.plant.backend)
    warmup = e.adaptation.warmup_s
    repeats = e.goal.model_copy(update={"n_steps": max(e.goal.n_steps, math.ceil(warmup / e.goal.hold_s) + 1)})
    goal = _goal(e.model_copy(update={"goal": repeats}), setup.true_model.n_joints, setup.joints)
    _run_loop(ctl, sim, goal, int(round(warmup * rate)), rate, progress, f"theta_m=0 {section.display}")
    path = save_theta(out_dir / f"theta-m0-{_slug(section.display)}.json", ctl, e.plant.name)
    return ctl, path


def _tune(setup: _Setup, section: ControllerSection, progress: Progress | None) -> tuple[dict, list[dict]]:
    """The best of the experiment's candidate weight factors for this controller."""
    tuning = setup.experiment.tuning
    rng = np.random.default_rng(tuning.seed)  # the same candidates for every controller
    lo, hi = math.log(tuning.factor_min), math.log(tuning.factor_max)
    candidates = [{"alpha": 1.0, "beta": 1.0, "gamma": 1.0}] + [
        dict(zip(("alpha", "beta", "gamma"), np.exp(rng.uniform(lo, hi, 3)).round(4).tolist()))
        for _ in range(tuning.trials - 1)
    ]
    trials = []
    for k, factors in enumerate(candidates):
        arrays = simulate_closed_loop(setup, section, None, factors, tuning.duration_s)
        links = _run_metrics(setup, section, arrays, None)["links"]
        values = [m.get(tuning.objective) for m in links.values()]
        score = float(np.mean(values)) if all(v is not None for v in values) else math.inf
        if not np.all(np.isfinite(arrays.q_rad)):
            score = math.inf
        trials.append({"factors": factors, tuning.objective: score})
        if progress:
            progress(f"tune {section.display}", k + 1, len(candidates))
    best = min(trials, key=lambda t: t[tuning.objective])
    return best["factors"], trials


def _starting_controller(
    setup: _Setup, section: ControllerSection, out_dir: Path, progress: Progress | None, factors: dict | None
):
    """The section's controller and where its theta came from: an adaptive
    controller starts from theta_{m=0}, warmed up here or loaded from
    ``adaptation.theta_file``, when the experiment asks for it."""
    e = setup.experiment
    dt, horizon = 1.0 / (section.rate_hz or e.rate_hz), section.horizon or e.horizon
    if section.name not in ADAPTIVE_NAMES or not (e.adaptation.warmup_s or e.adaptation.theta_file):
        return _controller(setup, section, dt, horizon, factors), None
    if factors:
        raise ExperimentError(f"controllers.{section.display}: tuning an adaptive controller's weights is not offered")
    if e.adaptation.theta_file:
        ctl = _controller(setup, section, dt, horizon, None)
        try:
            load_theta(Path(e.adaptation.theta_file), ctl, e.plant.name)
        except ThetaFileError as err:
            raise ExperimentError(f"adaptation.theta_file: {err}") from None
        return ctl, str(e.adaptation.theta_file)
    ctl, path = warm_up_theta(setup, section, out_dir, progress)
    return ctl, path.name


def _adaptive_names(setup: _Setup, ctl) -> tuple[tuple[str, ...], tuple[str, ...]]:
    if not isinstance(ctl, AdaptiveMPC):
        return (), ()
    links = tuple(f"link {j + 1}" for j in ctl.joints)
    names = tuple(f"link {j + 1} {el}" for j, layout in zip(ctl.joints, ctl.parameter_layout()) for el in layout)
    return links, names


def settling_time(t_s: np.ndarray, values: np.ndarray, fraction: float = 0.05) -> float:
    """The time after which ``values`` (N, k) stays within ``fraction`` of its
    final value, in norm: ||v(t) - v_end|| <= fraction ||v_end|| (0 when it
    always was; NaN when v_end is 0)."""
    end = values[-1]
    scale = float(np.linalg.norm(end))
    if scale == 0.0:
        return math.nan
    outside = np.flatnonzero(np.linalg.norm(values - end, axis=1) > fraction * scale)
    return float(t_s[outside[-1] + 1] - t_s[0]) if outside.size else 0.0


def _adaptation_summary(setup: _Setup, ctl, arrays: RunArrays, theta_start: str | None) -> dict:
    """theta's settling per link (5% of its final value, from the run's start),
    and the final Omega (Sec 4.2.3: "the adaptive parameters require several
    minutes to settle")."""
    links = {}
    layout = ctl.parameter_layout()
    bounds = np.concatenate([[0], np.cumsum([len(link) for link in layout])])
    for k, j in enumerate(ctl.joints):
        seg = slice(int(bounds[k]), int(bounds[k + 1]))
        settle = settling_time(arrays.t_s, arrays.theta[:, seg])
        links[str(j + 1)] = {
            "theta_settling_5pct_s": None if math.isnan(settle) else settle,
            "theta_final": arrays.theta[-1, seg].tolist(),
            "omega_final_rad_s2": float(arrays.omega_rad_s2[-1, k]),
            "parameters": list(layout[k]),
        }
    settles = [v["theta_settling_5pct_s"] for v in links.values() if v["theta_settling_5pct_s"] is not None]
    # theta cycles with the goal (Sec 4.2.3: "cyclical behavior"); what it returns to at
    # the end of each hold is the slow part: when does that settle?
    changes = np.flatnonzero(np.any(np.diff(arrays.q_goal_rad, axis=0) != 0, axis=1))
    at_holds = np.concatenate([changes, [len(arrays.t_s) - 1]])
    steps = setup.experiment.goal.kind == "steps" and len(at_holds) > 1
    hold_settle = settling_time(arrays.t_s[at_holds], arrays.theta[at_holds]) if steps else math.nan
    return {"law": ctl.law, "theta_start": theta_start, "links": links,
            "theta_settling_5pct_s": max(settles) if settles else None,
            "theta_end_of_hold_settling_5pct_s": None if math.isnan(hold_settle) else hold_settle}


def _estimator_summary(setup: _Setup, arrays: RunArrays) -> dict:
    """Final estimate and the time after which it stays within 5% of the true
    inertia (Fig 4.1; the truth changes with a payload schedule: the final one)."""
    truth = float(setup.true_model.mass_matrix(np.zeros(setup.true_model.n_joints))[0, 0])
    est = arrays.inertia_kg_m2
    outside = np.flatnonzero(np.abs(est - truth) > 0.05 * truth)
    if not outside.size:
        within = 0.0
    elif outside[-1] + 1 < len(est):
        within = float(arrays.t_s[outside[-1] + 1])
    else:
        within = None
    return {"true_kg_m2": truth, "initial_kg_m2": float(est[0]), "final_kg_m2": float(est[-1]),
            "time_to_within_5pct_s": within}


def _run_metrics(setup: _Setup, section: ControllerSection, arrays: RunArrays, recording: str | None) -> dict:
    e = setup.experiment
    cols = list(setup.joints)
    t, q, goal = arrays.t_s, arrays.q_rad[:, cols], arrays.q_goal_rad[:, cols]
    links: dict[str, dict] = {}
    if e.goal.kind == "sine":
        for i, link in enumerate(e.goal.links):
            links[str(link)] = {"rms_error_deg": float(rms_error_deg(q[:, i], goal[:, i])[0])}
    else:
        per_link = step_metrics(t, q, goal, link_numbers=e.goal.links)
        for link in e.goal.links:
            links[str(link)] = _clean(per_link[link].as_dict())
    step_us = arrays.step_time_s * 1e6
    return {
        "controller": section.name,
        "label": section.display,
        "payload_kg": e.plant.payload_kg,
        "links": links,
        "solve_time_us": {
            "median": float(np.median(step_us)),
            "p99": float(np.percentile(step_us, 99)),
            "max": float(step_us.max()),
        },
        "qp_solver_time_us": {"median": float(np.median(arrays.qp_time_s * 1e6))},
        "solver_failures": int(arrays.fallbacks.sum()),
        "recording": recording,
    }


def _end_effector(setup: _Setup, arrays: RunArrays) -> tuple[dict, np.ndarray]:
    """Distance of the end effector from where the goal pose puts it (Fig 3.7)."""
    model = setup.true_model
    goal_cache: dict[bytes, np.ndarray] = {}
    dist = np.empty(len(arrays.t_s))
    for k, (q, g) in enumerate(zip(arrays.q_rad, arrays.q_goal_rad)):
        key = g.tobytes()
        if key not in goal_cache:
            goal_cache[key] = model.end_effector_position(g)
        dist[k] = np.linalg.norm(model.end_effector_position(q) - goal_cache[key])
    near = setup.experiment.report.near_m
    changes = np.flatnonzero(np.any(np.diff(arrays.q_goal_rad, axis=0) != 0, axis=1)) + 1
    starts = np.concatenate([[0], changes])
    ends = np.concatenate([changes, [len(dist)]])
    times = []
    for a, b in zip(starts, ends):
        outside = np.flatnonzero(dist[a:b] > near)
        reached = a + (outside[-1] + 1 if outside.size else 0)
        times.append(float(arrays.t_s[reached] - arrays.t_s[a]) if reached < b else math.nan)
    summary = {
        "final_distance_m": float(dist[-1]),
        "max_distance_m": float(dist.max()),
        "time_to_within_m": near,
        "time_to_within_s": [None if math.isnan(v) else v for v in times],
    }
    return summary, dist


def _plot_end_effector(path: Path, setup: _Setup, series: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 3.2))
    for label, t, d in series:
        ax.plot(t, 100 * d, lw=1.3, label=label)
    ax.axhline(100 * setup.experiment.report.near_m, color="k", ls=":", lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance to goal (cm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path, f"{setup.experiment.name}: end effector distance from the goal pose (Fig 3.7)")


def _clean(d: dict) -> dict:
    """NaN (a metric that is undefined, e.g. a rise never reached) as null in JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


# -- model accuracy (Fig 3.2) -----------------------------------------------------------


def _model_accuracy(setup: _Setup, out_dir: Path) -> dict:
    """The nonlinear plant under a q_des step from rest; at each horizon start the
    linearizations predict ``horizon_steps`` steps with the input held (Fig 3.2)."""
    e = setup.experiment
    ma = e.model_accuracy
    model, nominal = setup.true_model, setup.nominal
    n = model.n_joints
    u = setup.goal(max(e.goal.start_s, 0.0) + 1e-9)
    if model.input_kind == plant.InputKind.PRESSURE:
        raise ExperimentError("model-accuracy is defined for q_des inputs (Baxter, Fig 3.2)")
    dt = ma.step_s
    n_steps = int(round(e.duration_s / dt))
    x = model.rest_state()
    truth = np.empty((n_steps + 1, model.n_states))
    truth[0] = x
    for k in range(n_steps):  # RK4 at a tenth of the prediction step
        for _ in range(10):
            x = rk4_step(model.xdot, x, u, dt / 10)
        truth[k + 1] = x
    states, inputs = lin.joint_indices(nominal)
    predictions: list[dict] = []
    for start in ma.horizon_starts_s:
        k0 = int(round(start / dt))
        k1 = min(n_steps, k0 + ma.horizon_steps)
        x0 = truth[k0]
        for method in ma.methods:
            if method == "ct":
                disc = lin.coupling_torque(nominal, x0, u, dt)
                xs, path = x0[states], []
                for _ in range(k1 - k0):
                    xs = disc.step(xs, u[inputs])
                    path.append(xs[:, 1])
            else:
                linear = lin.taylor_series(nominal, x0, u) if method == "ts" else lin.fixed_state(nominal, x0)
                disc = lin.discretize(linear, dt)
                xs, path = x0, []
                for _ in range(k1 - k0):
                    xs = disc.step(xs, u)
                    path.append(xs[n : 2 * n])
            q_pred = np.array(path)
            q_true = truth[k0 + 1 : k1 + 1, n : 2 * n]
            err = np.rad2deg(np.abs(q_pred - q_true))[:, list(setup.joints)]
            predictions.append({
                "method": method, "start_s": start,
                "links": {str(j + 1): {"max_error_deg": float(err[:, i].max()), "end_error_deg": float(err[-1, i])}
                          for i, j in enumerate(setup.joints)},
                "q_pred_deg": np.rad2deg(q_pred[:, list(setup.joints)]).tolist(),
            })
    t = np.arange(n_steps + 1) * dt
    _plot_predictions(out_dir / "predictions.png", t, np.rad2deg(truth[:, n : 2 * n]), np.rad2deg(u), predictions, setup, dt)
    for p in predictions:
        p.pop("q_pred_deg")
    return {"experiment": e.name, "plant": e.plant.name, "kind": e.kind, "runs": [], "predictions": predictions}


# -- plots -----------------------------------------------------------------------------------


def _save(fig, path: Path, title: str, dpi: int = 110) -> None:
    """Title, lay out, write and close a figure."""
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_responses(path: Path, setup: _Setup, runs: list[tuple[str, RunArrays]]) -> None:
    plt = _plt()
    links = setup.experiment.goal.links
    fig, axes = plt.subplots(len(links), 1, figsize=(9, 2.6 * len(links)), sharex=True, squeeze=False)
    for row, (ax, link) in enumerate(zip(axes[:, 0], links)):
        j = link - 1
        t0, goal = runs[0][1].t_s, runs[0][1].q_goal_rad[:, j]
        ax.plot(t0, np.rad2deg(goal), "k--", lw=1.2, label="q_goal")
        for label, arr in runs:
            ax.plot(arr.t_s, np.rad2deg(arr.q_rad[:, j]), lw=1.2, label=label)
        ax.set_ylabel(f"link {link} (deg)")
        ax.grid(alpha=0.3)
        if row == 0:
            ax.legend(loc="best", fontsize=8, ncol=min(5, len(runs) + 1))
    axes[-1, 0].set_xlabel("time (s)")
    _save(fig, path, f"{setup.experiment.name}: {setup.experiment.plant.name}")


def _plot_adaptation(path: Path, setup: _Setup, runs: list[tuple[str, RunArrays]], docs: list[dict]) -> None:
    """theta over time, one row per adaptive run and one column per link (Fig 4.5)."""
    plt = _plt()
    adaptive = [(label, arr, doc) for (label, arr), doc in zip(runs, docs) if arr.theta is not None]
    links = setup.experiment.goal.links
    fig, axes = plt.subplots(len(adaptive), len(links), figsize=(4 * len(links), 2.6 * len(adaptive)),
                             sharex=True, squeeze=False)
    for row, (label, arr, doc) in enumerate(adaptive):
        start = 0
        for col, link in enumerate(links):
            names = doc["adaptation"]["links"][str(link)]["parameters"]
            ax = axes[row, col]
            ax.plot(arr.t_s, arr.theta[:, start : start + len(names)], lw=1)
            start += len(names)
            ax.set_title(f"{label}: link {link}", fontsize=9)
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    _save(fig, path, f"{setup.experiment.name}: adapted parameters (Fig 4.5)", dpi=100)


def _plot_estimates(path: Path, setup: _Setup, runs: list[tuple[str, RunArrays]]) -> None:
    """Each estimator's inertia over time against the truth (Fig 4.1)."""
    plt = _plt()
    truth = float(setup.true_model.mass_matrix(np.zeros(setup.true_model.n_joints))[0, 0])
    fig, ax = plt.subplots(figsize=(9, 3.2))
    for label, arr in runs:
        if arr.inertia_kg_m2 is not None:
            ax.plot(arr.t_s, arr.inertia_kg_m2, lw=1.3, label=label)
    ax.axhline(truth, color="k", ls="--", lw=1, label=f"true {truth:.3f}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("inertia (kg m^2)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path, f"{setup.experiment.name}: estimated inertia (Fig 4.1)")


def _plot_predictions(path: Path, t: np.ndarray, q_true_deg, u_deg, predictions, setup: _Setup, dt: float) -> None:
    plt = _plt()
    links = [j + 1 for j in setup.joints]
    colors = {"ts": "tab:green", "fs": "tab:red", "ct": "tab:blue"}
    fig, axes = plt.subplots(len(links), 1, figsize=(9, 2.6 * len(links)), sharex=True, squeeze=False)
    for i, (ax, link) in enumerate(zip(axes[:, 0], links)):
        ax.plot(t, q_true_deg[:, link - 1], "k", lw=1.5, label="nonlinear (Eq 3.4)")
        ax.axhline(u_deg[link - 1], color="darkgreen", lw=1, ls="-.", label="q_des")
        for p in predictions:
            q_pred = np.asarray(p["q_pred_deg"])[:, i]
            tp = p["start_s"] + dt * np.arange(1, len(q_pred) + 1)
            first = p["start_s"] == predictions[0]["start_s"]
            ax.plot(tp, q_pred, ":", color=colors[p["method"]], lw=2, label=p["method"].upper() if first else None)
        ax.set_ylabel(f"link {link} (deg)")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8, ncol=5)
    axes[-1, 0].set_xlabel("time (s)")
    _save(fig, path, "linearized predictions against the nonlinear model (Fig 3.2)")


# -- the whole experiment -------------------------------------------------------------------


def run_experiment(
    experiment: Experiment, out_dir: Path, progress: Progress | None = None, record: bool = True, plots: bool = True
) -> dict:
    """Run ``experiment``, write its outputs into ``out_dir``, return metrics.json's content
    (``plots=False``: no PNGs, as a tuning trial runs it)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    setup = _setup(experiment)
    if experiment.kind == "model-accuracy":
        doc = _model_accuracy(setup, out_dir)
    else:
        if not experiment.controllers:
            raise ExperimentError("controllers: a closed-loop experiment needs at least one controller")
        runs, docs, ee_series = [], [], []
        plan = [(section, None, None) for section in experiment.controllers]
        if experiment.tuning.trials:
            for section in (c for c in experiment.controllers if c.tune):
                factors, trials = _tune(setup, section, progress)
                tuned = section.model_copy(update={"label": f"{section.display} tuned"})
                plan.append((tuned, factors, trials))
        for section, factors, trials in plan:
            ctl, theta_start = _starting_controller(setup, section, out_dir, progress, factors)
            arrays = simulate_closed_loop(setup, section, progress, factors, controller=ctl)
            recording = None
            if record:
                path = out_dir / f"{_slug(section.display)}.rrd"
                meta = {"experiment": experiment.name, "controller": section.name, "label": section.display,
                        "plant": experiment.plant.name, "seed": experiment.seed, "weight_factors": factors,
                        "theta_start": theta_start}
                links, names = _adaptive_names(setup, ctl)
                write_run_recording(path, arrays, setup.true_model.joint_names, setup.true_model.input_names, meta,
                                    links, names)
                recording = path.name
            doc_run = _run_metrics(setup, section, arrays, recording)
            if arrays.theta is not None:
                doc_run["adaptation"] = _adaptation_summary(setup, ctl, arrays, theta_start)
            if arrays.inertia_kg_m2 is not None:
                doc_run["estimator"] = _estimator_summary(setup, arrays)
            if experiment.report.end_effector:
                doc_run["end_effector"], dist = _end_effector(setup, arrays)
                ee_series.append((section.display, arrays.t_s, dist))
            if factors is not None:
                doc_run["tuning"] = {"weight_factors": factors, "trials": trials}
            docs.append(doc_run)
            runs.append((section.display, arrays))
        if plots:
            _plot_responses(out_dir / "responses.png", setup, runs)
            if any(arr.theta is not None for _, arr in runs):
                _plot_adaptation(out_dir / "adaptation.png", setup, runs, docs)
            if any(arr.inertia_kg_m2 is not None for _, arr in runs):
                _plot_estimates(out_dir / "estimates.png", setup, runs)
            if ee_series:
                _plot_end_effector(out_dir / "end_effector.png", setup, ee_series)
        doc = {"experiment": experiment.name, "plant": experiment.plant.name, "kind": experiment.kind,
               "goal_kind": experiment.goal.kind, "runs": docs}
    doc["description"] = experiment.description
    doc["thesis"] = experiment.thesis.model_dump()
    (out_dir / "metrics.json").write_text(json.dumps(doc, indent=2))
    return doc


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in label).strip("-").lower() or "run"


# -- the table ---------------------------------------------------------------------------------

_COLUMNS = tuple((name, metric_heading(name)) for name in LINK_METRIC_NAMES)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"


def format_table(doc: dict) -> str:
    """Our metrics per run and link, the thesis's beside them as 'ours (thesis)'."""
    payload = doc["runs"][0]["payload_kg"] if doc.get("runs") else None
    thesis = {
        (r["controller"], r["link"], r["metric"]): r["value"]
        for r in doc.get("thesis", {}).get("rows", [])
        if (r.get("payload_kg") is None or payload is None or abs(r["payload_kg"] - payload) < 0.01)
        and (r.get("goal") is None or r["goal"] == doc.get("goal_kind"))
    }
    lines = [f"{doc['experiment']} on {doc['plant']}" + (f"  [thesis: {doc['thesis']['source']}]" if thesis else "")]
    if doc.get("predictions"):
        lines.append(f"{'method':8}{'start (s)':>10}  " + "  ".join(f"link {k}: max / end err (deg)" for k in doc["predictions"][0]["links"]))
        for p in doc["predictions"]:
            cells = "  ".join(f"{v['max_error_deg']:>14.3f} / {v['end_error_deg']:<8.3f}" for v in p["links"].values())
            lines.append(f"{p['method'].upper():8}{p['start_s']:>10.2f}  {cells}")
        return "\n".join(lines)
    present = [(k, h) for k, h in _COLUMNS if any(k in link for r in doc["runs"] for link in r["links"].values())]
    width = max([len("controller")] + [len(r["label"]) for r in doc["runs"]]) + 2
    header = f"{'controller':{width}}{'link':>5}  " + "".join(f"{h:>22}" for _, h in present) + f"{'step us (med/p99)':>22}"
    lines.append(header)
    for r in doc["runs"]:
        for link, m in r["links"].items():
            cells = []
            for key, _ in present:
                ref = thesis.get((r["label"], int(link), key), thesis.get((r["controller"], int(link), key)))
                cell = _fmt(m.get(key)) + (f" ({_fmt(ref)})" if ref is not None else "")
                cells.append(f"{cell:>22}")
            st = r["solve_time_us"]
            lines.append(f"{r['label']:{width}}{link:>5}  " + "".join(cells) + f"{st['median']:>13.0f} / {st['p99']:<7.0f}")
    for r in doc["runs"]:
        if "estimator" in r:
            est = r["estimator"]
            within = est["time_to_within_5pct_s"]
            lines.append(
                f"{r['label']}: inertia {est['initial_kg_m2']:.4f} -> {est['final_kg_m2']:.4f} kg m^2 "
                f"(true {est['true_kg_m2']:.4f}); within 5% from "
                + (f"{within:.2f} s" if within is not None else "never")
            )
        if "adaptation" in r:
            ad = r["adaptation"]
            settle = ad["theta_settling_5pct_s"]
            per_link = ", ".join(
                f"link {k}: " + ("-" if v["theta_settling_5pct_s"] is None else f"{v['theta_settling_5pct_s']:.1f} s")
                for k, v in ad["links"].items()
            )
            holds = ad.get("theta_end_of_hold_settling_5pct_s")
            lines.append(
                f"{r['label']}: theta settles (5%) in " + ("-" if settle is None else f"{settle:.1f} s")
                + f" ({per_link}); its end-of-hold values in " + ("-" if holds is None else f"{holds:.1f} s")
                + (f"; started from {ad['theta_start']}" if ad["theta_start"] else "")
            )
    if doc.get("thesis", {}).get("note"):
        lines.append(f"note: {doc['thesis']['note']}")
    return "\n".join(lines)
