"""``softarm bench``: controller and simulator speed, measured side by side in one run.

For each configuration the controller runs in closed loop against the
simulator, so the states and the active constraints are those of real use:
alternating steps big enough that input bounds bind on part of the ticks
(Baxter: +-30 deg on every controlled joint, every 0.75 s; King Louie: 60
deg on links 2-4 and back, every 0.5 s). Only the controller's step is timed
(linearize + discretize + build + solve). Each row reports the median and p99
of the step in microseconds over all ticks, and separately over the *free*
ticks (no bound binds: the Riccati plan is the answer) and the *binding*
ones (condensing and a QP for the problems that bind), the QP solver's own
time and the rest, and the ratios FS/CT and TS/CT of the medians in the same
run.

Then, in the same run:

- the **stage table**: CT-MPC's step on Baxter (7 joints) and King Louie
  (4 joints) cut into its stages (:meth:`LinearizedMPC.step`'s sequence,
  each stage timed from here), medians over free and binding ticks; the
  rigid-body terms (Pinocchio's M^-1, C, G) timed alone beside it;
- the **QP solvers** on the QPs those closed loops recorded: DAQP as the MPC
  calls it, OSQP, and (with ``softarm[solvers]`` installed) quadprog and
  proxsuite: median time and the largest deviation from DAQP's plan;
- the **adaptive** controllers' step on King Louie's links 2-4 with 3 lb
  unknown to them, each against plain CT-MPC in the same run, and as a share
  of the 300 Hz control period;
- the **simulator**: the real-time factor of each plant's simulator, the
  reference and the compiled backend, and of a CT-MPC closed loop on each.

Backends: ``daqp`` is the default path (the QP solver is called only for
problems whose unconstrained plan breaks a bound); ``daqp!`` and ``osqp!``
send every problem to that solver, which is how the solvers compare.

The machine is shared and noisy: compare the ratios, and rerun before
believing a lone number.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

import plant
from console.control import ControlSpec, control_spec
from console.loop.core import control_ticks
from controllers.mpc import ControlOutput, LinearizedMPC
from controllers.qp import PEER_SOLVERS, make_solver
from plant import Command
from plant.catalog import BAXTER_RIGHT_ARM
from plant.simulator import SIM_BACKENDS, SimulatedPlant

__all__ = [
    "BenchRow",
    "bench_controllers",
    "bench_stages",
    "bench_solvers",
    "bench_adaptive",
    "bench_simulator",
    "bench_closed_loop",
    "staged_step",
    "run_bench",
    "format_bench",
]

STAGES = ("continuous model", "discretize + split", "problem layout", "Riccati", "condense", "QP solves", "finish")


@dataclass
class BenchRow:
    plant: str
    joints: int
    method: str
    backend: str
    horizon: int
    rate_hz: float
    ticks: int
    median_us: float
    p99_us: float
    solver_median_us: float
    overhead_median_us: float
    unconstrained_pct: float
    failures: int
    free_median_us: float | None = None
    binding_median_us: float | None = None


def bench_goal(plant_name: str, n_joints: int, k: int, rate_hz: float) -> np.ndarray:
    """The bench's goal at tick k: Baxter +-30 deg on every joint, alternating every
    0.75 s; the pneumatic arms 60 deg on links 2-4 (the Grub: its link) and back, every 0.5 s."""
    goal = np.zeros(n_joints)
    if plant_name == "baxter":
        goal[:] = np.deg2rad(30.0) * (1.0 if (k // int(round(0.75 * rate_hz))) % 2 == 0 else -1.0)
    else:
        goal[1 if n_joints > 1 else 0 :] = np.deg2rad(60.0) * float((k // int(round(0.5 * rate_hz))) % 2 == 0)
    return goal


def _goal_of(plant_name: str, n_joints: int, rate_hz: float) -> Callable[[float], np.ndarray]:
    """:func:`bench_goal` as a function of the tick's time."""
    return lambda t_s: bench_goal(plant_name, n_joints, int(round(t_s * rate_hz)), rate_hz)


def _split(step_s: np.ndarray, binding: np.ndarray) -> tuple[float | None, float | None]:
    free, bound = step_s[~binding], step_s[binding]
    return (float(np.median(free) * 1e6) if free.size else None,
            float(np.median(bound) * 1e6) if bound.size else None)


def _time_controller(
    name: str, joints: tuple[str, ...] | None, method: str, backend: str, horizon: int, rate_hz: float, ticks: int,
) -> BenchRow:
    """``backend`` "daqp" / "osqp" as used (the unconstrained shortcut on);
    "daqp!" / "osqp!" send every problem to the solver."""
    shortcut = not backend.endswith("!")
    sim = SimulatedPlant.create(name, joints=joints, backend="compiled")
    model = plant.load_model(name, joints=joints)
    ctl = LinearizedMPC(model, method, 1.0 / rate_hz, horizon, backend=backend.rstrip("!"), shortcut=shortcut)
    step, solver, binding = np.empty(ticks), np.empty(ticks), np.zeros(ticks, bool)
    for tick in control_ticks(sim, ctl, _goal_of(name, model.n_joints, rate_hz), ticks, rate_hz):
        k, plan = tick.k, tick.output.plan
        step[k], solver[k], binding[k] = tick.step_s, plan.solver_time_s, not plan.unconstrained.all()
    warm = slice(ticks // 10, None)  # the first ticks warm caches up
    free, bound = _split(step[warm], binding[warm])
    return BenchRow(
        plant=name, joints=model.n_joints, method=method, backend=backend, horizon=horizon, rate_hz=rate_hz,
        ticks=ticks, median_us=float(np.median(step[warm]) * 1e6), p99_us=float(np.percentile(step[warm], 99) * 1e6),
        solver_median_us=float(np.median(solver[warm]) * 1e6),
        overhead_median_us=float(np.median((step - solver)[warm]) * 1e6),
        unconstrained_pct=100.0 * float(np.mean(~binding)), failures=ctl.failures,
        free_median_us=free, binding_median_us=bound,
    )


def thesis_spec(name: str) -> ControlSpec:
    """The rate and horizon the console runs plant ``name`` at: the thesis's
    (:func:`console.control.control_spec`, the one place they are written)."""
    return control_spec(plant.load_model(name))


def bench_controllers(
    ticks: int = 400, backends: tuple[str, ...] = ("daqp", "daqp!", "osqp!"), methods: tuple[str, ...] = ("ct", "fs", "ts"),
    baxter_joints: tuple[int, ...] = tuple(range(1, 8)), on_row: Callable[[BenchRow], None] | None = None,
) -> list[BenchRow]:
    """Baxter with 1..7 joints and King Louie's 4 joints, each at its rate and horizon
    (:func:`thesis_spec`: 200 Hz, T_c = 20; 300 Hz, T_c = 35)."""
    rows = []
    baxter, king_louie = thesis_spec("baxter"), thesis_spec("king-louie")
    configs = [("baxter", BAXTER_RIGHT_ARM[:k], baxter.horizon, baxter.rate_hz) for k in baxter_joints]
    configs.append(("king-louie", None, king_louie.horizon, king_louie.rate_hz))
    for name, joints, horizon, rate in configs:
        for backend in backends:
            for method in methods:
                # the coupled methods on big problems are slow: fewer ticks keep the bench short
                n = ticks if method == "ct" or (joints is not None and len(joints) <= 3) else max(60, ticks // 4)
                row = _time_controller(name, joints, method, backend, horizon, rate, n)
                rows.append(row)
                if on_row:
                    on_row(row)
    return rows


# -- the stage table -------------------------------------------------------------------


def staged_step(ctl: LinearizedMPC, x: np.ndarray, q_goal: np.ndarray,
                clock: Callable[[], float] = time.perf_counter) -> tuple[ControlOutput, np.ndarray]:
    """:meth:`LinearizedMPC.step` (without an offset), its stages timed one by one:
    the output and the seconds of each of :data:`STAGES`."""
    marks = [clock()]
    x, u, q_goal = ctl.tick_inputs(x, q_goal)
    linear = ctl.continuous_model(x, u)
    marks.append(clock())
    model, nominal = ctl.discretize(x, u, linear)
    marks.append(clock())
    problem = ctl.problem(model, x, u, q_goal)
    marks.append(clock())
    binding = ctl.solver.shortcut(problem)
    marks.append(clock())
    if binding.size:
        ctl.solver.condense(problem, binding)
        marks.append(clock())
        ctl.solver.solve_binding(problem, binding)
        marks.append(clock())
    else:
        marks += [marks[-1], marks[-1]]
    out = ctl.finish(problem, model, nominal)
    marks.append(clock())
    return out, np.diff(marks)


def _rigid_body_terms_us(model: plant.ArmModel, states: np.ndarray) -> float:
    """Median time of the rigid-body terms the Fixed-State model needs (M^-1, C and
    the uncancelled gravity), alone, over ``states``."""
    body, n = model.body, model.n_joints
    times = []
    for x in states:
        q, qd = x[n : 2 * n], x[:n]
        t0 = time.perf_counter()
        body.mass_matrix_inverse(q)
        body.coriolis_matrix(q, qd)
        model.residual_gravity(q) if hasattr(model, "residual_gravity") else body.gravity(q)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


STAGE_CONFIGS = ("baxter", "king-louie")
"""The plants of the stage table, every joint, at their rate and horizon (:func:`thesis_spec`)."""


def bench_stages(ticks: int = 400) -> tuple[list[dict], dict[str, list]]:
    """CT-MPC's stage table per configuration of :data:`STAGE_CONFIGS` (free and
    binding ticks), and the QPs the binding ticks solved: {config: [(H, f, lb, ub,
    warm start, DAQP's x), ...]} in tick order, per problem (:func:`bench_solvers`)."""
    rows, recorded = [], {}
    for name in STAGE_CONFIGS:
        spec = thesis_spec(name)
        horizon, rate = spec.horizon, spec.rate_hz
        sim = SimulatedPlant.create(name, backend="compiled")
        model = plant.load_model(name)
        ctl = LinearizedMPC(model, "ct", 1.0 / rate, horizon)
        stages, totals, binding, states = np.zeros((ticks, len(STAGES))), np.empty(ticks), np.zeros(ticks, bool), []
        qps: list = []
        staged: list[np.ndarray] = []

        def step(x: np.ndarray, q_goal: np.ndarray, ctl=ctl, staged=staged) -> ControlOutput:
            out, times = staged_step(ctl, x, q_goal)
            staged.append(times)
            return out

        for tick in control_ticks(sim, ctl, _goal_of(name, model.n_joints, rate), ticks, rate, step=step):
            k, out = tick.k, tick.output
            stages[k], totals[k] = staged[-1], tick.step_s
            binding[k] = not out.plan.unconstrained.all()
            states.append(tick.measurement.x)
            for i in np.flatnonzero(~out.plan.unconstrained):
                qps.append((int(i),) + ctl.solver.condensed_qp(int(i)) + (out.plan.u[i].ravel().copy(),))
        warm = slice(ticks // 10, None)
        label = f"{name} {model.n_joints}j CT T={horizon}"
        row = {"config": label, "ticks": ticks - ticks // 10, "binding_pct": 100.0 * float(np.mean(binding[warm])),
               "rigid_body_terms_us": _rigid_body_terms_us(model, np.array(states[warm][:200]))}
        for kind, sel in (("free", ~binding[warm]), ("binding", binding[warm])):
            if not sel.any():
                row[kind] = None
                continue
            part = stages[warm][sel]
            medians = {stage: float(np.median(part[:, j]) * 1e6) for j, stage in enumerate(STAGES)}
            total = float(np.median(totals[warm][sel]) * 1e6)
            medians["glue"] = max(0.0, total - float(np.median(part.sum(axis=1)) * 1e6))
            row[kind] = {"stages_us": medians, "total_us": total}
        row["all_median_us"] = float(np.median(totals[warm]) * 1e6)
        rows.append(row)
        recorded[label] = qps
    return rows, recorded


# -- the QP solvers on the recorded QPs ---------------------------------------------------------


def _available_solvers() -> tuple[list[str], list[str]]:
    available, missing = ["daqp", "osqp"], []
    for name in PEER_SOLVERS:
        try:
            make_solver(name, 2)
            available.append(name)
        except ImportError:
            missing.append(name)
    return available, missing


def bench_solvers(recorded: dict[str, list]) -> dict:
    """Every recorded QP through each available solver (one solver instance per
    problem, the QPs in tick order, warm-started where the solver takes it):
    median time, failures, and the largest deviation from DAQP's plan as the MPC had it."""
    available, missing = _available_solvers()
    out: dict = {"solvers": available, "missing": missing, "configs": []}
    for label, qps in recorded.items():
        if not qps:
            continue
        entry = {"config": label, "qps": len(qps), "variables": int(qps[0][2].size), "results": {}}
        for name in available:
            solvers: dict[int, object] = {}
            times, deviation, failures = [], 0.0, 0
            for problem, h, f, lb, ub, warm, x_mpc in qps:
                solver = solvers.setdefault(problem, make_solver(name, f.size))
                solution = solver.solve(h, f, lb, ub, warm)
                times.append(solution.solve_time_s)
                if solution.ok:
                    deviation = max(deviation, float(np.max(np.abs(np.clip(solution.x, lb, ub) - x_mpc))))
                else:
                    failures += 1
            entry["results"][name] = {"median_us": float(np.median(times) * 1e6), "failures": failures,
                                      "max_deviation": deviation}
        base = entry["results"]["daqp"]["median_us"]
        for r in entry["results"].values():
            r["over_daqp"] = r["median_us"] / base
        out["configs"].append(entry)
    return out


# -- adaptive controllers -----------------------------------------------------------------------

ADAPTIVE_BENCH = ("ct-mpc", "mrac-mpc", "mrac-direct", "composite-mpc")


def bench_adaptive(ticks: int = 400) -> list[dict]:
    """The adaptive controllers' step on King Louie (links 2-4, 300 Hz, T_c = 35),
    3 lb in the hand unknown to them, 20 deg steps every second."""
    from controllers.registry import make_controller

    spec = thesis_spec("king-louie")
    rate = spec.rate_hz
    rows = []
    for name in ADAPTIVE_BENCH:
        sim = SimulatedPlant(plant.load_model("king-louie", payload_kg=3 * plant.LB_KG))
        ctl = make_controller(name, plant.load_model("king-louie"), 1.0 / rate, spec.horizon, joints=(1, 2, 3))
        step, binding = np.empty(ticks), np.zeros(ticks, bool)

        def goal(t_s: float) -> np.ndarray:  # 20 deg on links 2-4 every other second
            return np.deg2rad([0.0, 20.0, 20.0, 20.0]) * (int(round(t_s * rate)) // int(rate) % 2)

        for tick in control_ticks(sim, ctl, goal, ticks, rate):
            step[tick.k], binding[tick.k] = tick.step_s, not tick.output.plan.unconstrained.all()
        warm = slice(ticks // 10, None)
        free, bound = _split(step[warm], binding[warm])
        rows.append({"controller": name, "median_us": float(np.median(step[warm]) * 1e6),
                     "p99_us": float(np.percentile(step[warm], 99) * 1e6), "free_median_us": free,
                     "binding_median_us": bound, "binding_pct": 100.0 * float(np.mean(binding[warm]))})
    base = rows[0]["median_us"]
    for r in rows:
        r["over_ct"] = r["median_us"] / base
        r["period_pct"] = r["median_us"] / (1e6 / rate) * 100.0
    return rows


# -- the simulator --------------------------------------------------------------------------------


def bench_simulator(duration_s: float = 2.0, repeats: int = 5) -> dict[str, dict]:
    """Real-time factor of each plant's simulator per backend (input held): the median of ``repeats`` runs."""
    out: dict[str, dict] = {}
    for name in plant.PLANT_NAMES:
        out[name] = {}
        for backend in SIM_BACKENDS:
            sim = SimulatedPlant.create(name, backend=backend)
            u = sim.rest_input()
            sim.write(Command(u + 0.1 * (sim.info.u_max - u)))
            sim.advance(0.01)  # compiles / warms up
            factors = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                sim.advance(duration_s)
                factors.append(duration_s / (time.perf_counter() - t0))
            out[name][backend] = {"rtf_median": float(np.median(factors)), "rtf_min": float(np.min(factors)),
                                  "runs": repeats}
    return out


CLOSED_LOOPS = ("king-louie-steps", "baxter-7dof", "grub-mrac")
"""The shipped experiments whose plant, rate, horizon, goal links, step and hold the closed-loop
bench takes (without their payloads and offsets: plain steps from 0)."""


def bench_closed_loop(duration_s: float = 4.0) -> dict[str, dict]:
    """A CT-MPC closed loop per plant on each simulator backend (a step on the
    goal links, the controller at its rate): simulated seconds per wall second,
    and the controller's share of the wall time."""
    from console.experiments.schema import load_experiment

    out: dict[str, dict] = {}
    for experiment in CLOSED_LOOPS:
        e = load_experiment(experiment)
        name, rate, horizon, amplitude_deg, hold_s = e.plant.name, e.rate_hz, e.horizon, e.goal.amplitude_deg, e.goal.hold_s
        joints = tuple(link - 1 for link in e.goal.links)
        out[name] = {}
        for backend in SIM_BACKENDS:
            sim = SimulatedPlant.create(name, backend=backend)
            model = plant.load_model(name)
            ctl = LinearizedMPC(model, "ct", 1.0 / rate, horizon, joints=joints)
            links = list(joints)
            ticks = int(round(duration_s * rate))
            hold = int(round(hold_s * rate))

            def goal(t_s: float, links=links, hold=hold, amplitude_deg=amplitude_deg, n=model.n_joints) -> np.ndarray:
                q = np.zeros(n)
                q[links] = np.deg2rad(amplitude_deg) * float((int(round(t_s * rate)) // hold) % 2 == 0)
                return q

            t_start = time.perf_counter()
            controller_s = sum(tick.step_s for tick in control_ticks(sim, ctl, goal, ticks, rate))
            wall = time.perf_counter() - t_start
            out[name][backend] = {"rtf": duration_s / wall, "controller_pct": 100.0 * controller_s / wall,
                                  "seconds": duration_s}
    return out


def _ratios(rows: list[BenchRow]) -> list[dict]:
    out = []
    keys = sorted({(r.plant, r.joints, r.backend) for r in rows})
    for plant_name, joints, backend in keys:
        med = {r.method: r.median_us for r in rows if (r.plant, r.joints, r.backend) == (plant_name, joints, backend)}
        if "ct" in med:
            out.append({
                "plant": plant_name, "joints": joints, "backend": backend,
                "fs_over_ct": med["fs"] / med["ct"] if "fs" in med else None,
                "ts_over_ct": med["ts"] / med["ct"] if "ts" in med else None,
            })
    return out


def run_bench(ticks: int = 400, json_path: Path | None = None, on_row: Callable[[BenchRow], None] | None = None,
              **kwargs) -> dict:
    """Everything, in one run; written to ``json_path`` when given."""
    rows = bench_controllers(ticks=ticks, on_row=on_row, **kwargs)
    stages, recorded = bench_stages(ticks)
    doc = {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "controllers": [asdict(r) for r in rows],
        "ratios": _ratios(rows),
        "stages": stages,
        "solvers": bench_solvers(recorded),
        "adaptive": bench_adaptive(ticks),
        "simulator": bench_simulator(),
        "closed_loop": bench_closed_loop(),
    }
    if json_path:
        json_path.write_text(json.dumps(doc, indent=2))
    return doc


def _us(value: float | None, width: int = 9) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.0f}"


def format_row(r: BenchRow) -> str:
    return (
        f"{r.plant:11}{r.joints:>3} {r.method.upper():>3}-MPC {r.backend:>5} T={r.horizon:<3}"
        f"{r.median_us:>9.0f}{r.p99_us:>9.0f}{_us(r.free_median_us)}{_us(r.binding_median_us)}"
        f"{r.solver_median_us:>9.0f}{r.overhead_median_us:>9.0f}{r.unconstrained_pct:>8.0f}%{r.failures:>6}"
    )


HEADER = (
    f"{'plant':11}{'n':>3} {'method':>7} {'QP':>5} {'':4}"
    f"{'med us':>9}{'p99 us':>9}{'free us':>9}{'bind us':>9}{'QP us':>9}{'rest us':>9}{'no-QP':>9}{'fail':>6}"
)


def format_bench(doc: dict) -> str:
    lines = [HEADER]
    lines += [format_row(BenchRow(**r)) for r in doc["controllers"]]
    lines.append("")
    lines.append("ratios of the medians (same run): FS/CT, TS/CT")
    for r in doc["ratios"]:
        fs = "-" if r["fs_over_ct"] is None else f"{r['fs_over_ct']:.1f}"
        ts = "-" if r["ts_over_ct"] is None else f"{r['ts_over_ct']:.1f}"
        lines.append(f"  {r['plant']:11}{r['joints']:>3} joints {r['backend']:>5}: FS/CT {fs:>6}  TS/CT {ts:>6}")
    lines.append("")
    if doc.get("stages"):
        lines.append("CT-MPC step by stage, median us (free ticks / binding ticks)")
        for row in doc["stages"]:
            free, bound = row.get("free"), row.get("binding")
            lines.append(f"  {row['config']}: {row['binding_pct']:.0f}% of {row['ticks']} ticks binding, "
                         f"all ticks {row['all_median_us']:.0f} us; M^-1, C, G alone {row['rigid_body_terms_us']:.1f} us")
            for stage in STAGES + ("glue",):
                a = "-" if free is None else f"{free['stages_us'][stage]:.1f}"
                b = "-" if bound is None else f"{bound['stages_us'][stage]:.1f}"
                lines.append(f"    {stage:22}{a:>9} /{b:>9}")
            a = "-" if free is None else f"{free['total_us']:.0f}"
            b = "-" if bound is None else f"{bound['total_us']:.0f}"
            lines.append(f"    {'step':22}{a:>9} /{b:>9}")
        lines.append("")
    solvers = doc.get("solvers")
    if solvers and solvers.get("configs"):
        lines.append("the recorded QPs through each solver: median us, x DAQP, largest |x - x_MPC|")
        for entry in solvers["configs"]:
            lines.append(f"  {entry['config']}: {entry['qps']} QPs of {entry['variables']} variables")
            for name, r in entry["results"].items():
                fail = f", {r['failures']} failed" if r["failures"] else ""
                lines.append(f"    {name:10}{r['median_us']:>8.0f} us  x{r['over_daqp']:<6.1f}"
                             f"  {r['max_deviation']:.1e}{fail}")
        if solvers.get("missing"):
            lines.append(f"  (not installed: {', '.join(solvers['missing'])}; pip install 'softarm[solvers]')")
        lines.append("")
    if doc.get("adaptive"):
        lines.append("adaptation on King Louie links 2-4, 3 lb unknown, 300 Hz, T_c = 35 (same run)")
        for r in doc["adaptive"]:
            lines.append(f"  {r['controller']:14}{r['median_us']:>8.0f} us median {r['p99_us']:>8.0f} us p99"
                         f"  free{_us(r.get('free_median_us'), 5)} bind{_us(r.get('binding_median_us'), 5)}"
                         f"   x{r['over_ct']:.1f} CT-MPC   {r['period_pct']:.0f}% of the period")
        lines.append("")
    lines.append("simulator real-time factor (median of runs, 1 kHz RK4): reference, compiled")
    for name, s in doc["simulator"].items():
        parts = [f"{backend} {v['rtf_median']:7.1f}x (min {v['rtf_min']:.1f}x)" for backend, v in s.items()]
        lines.append(f"  {name:11} " + "   ".join(parts))
    if doc.get("closed_loop"):
        lines.append("")
        lines.append("CT-MPC closed loop, simulated s per wall s (controller's share of the wall time)")
        for name, s in doc["closed_loop"].items():
            parts = [f"{backend} {v['rtf']:6.1f}x ({v['controller_pct']:.0f}%)" for backend, v in s.items()]
            lines.append(f"  {name:11} " + "   ".join(parts))
    return "\n".join(lines)
