"""``softarm bench``: controller and simulator speed, measured side by side in one run.

For each configuration the controller runs in closed loop against the
simulator (so the states and the active constraints are those of real use:
a 20 deg step on every controlled joint) and only the controller's step is
timed: linearize + discretize + build + solve. Each row reports the median
and p99 of the step in microseconds, the QP solver's own time (as the solver
reports it) and the rest (Python, numpy, Pinocchio), and the ratios FS/CT
and TS/CT of the medians in the same run. The simulator section reports the
real-time factor (simulated seconds per wall second) per plant. The
adaptation section times the adaptive laws (Ch 4) on King Louie's links 2-4
with 3 lb unknown, each against plain CT-MPC in the same run, and as a share
of the 300 Hz control period.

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
from controllers.mpc import LinearizedMPC
from plant import Command
from plant.catalog import BAXTER_RIGHT_ARM
from plant.simulator import SimulatedPlant

__all__ = ["BenchRow", "bench_controllers", "bench_adaptive", "bench_simulator", "run_bench", "format_bench"]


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


def _time_controller(
    name: str, joints: tuple[str, ...] | None, method: str, backend: str, horizon: int, rate_hz: float, ticks: int,
    goal_deg: float,
) -> BenchRow:
    """``backend`` "daqp" / "osqp" as used (the unconstrained shortcut on);
    "daqp!" / "osqp!" send every problem to the solver."""
    shortcut = not backend.endswith("!")
    sim = SimulatedPlant.create(name, joints=joints)
    model = plant.load_model(name, joints=joints)
    controlled = tuple(range(model.n_joints))
    ctl = LinearizedMPC(model, method, 1.0 / rate_hz, horizon, joints=controlled, backend=backend.rstrip("!"),
                        shortcut=shortcut)
    ctl.reset(sim.u)
    goal = np.zeros(model.n_joints)
    goal[list(controlled)] = np.deg2rad(goal_deg)
    step, solver, unconstrained = np.empty(ticks), np.empty(ticks), 0
    for k in range(ticks):
        sim.advance_to(k / rate_hz)
        x = sim.read().x
        t0 = time.perf_counter()
        out = ctl.step(x, goal)
        step[k] = time.perf_counter() - t0
        solver[k] = out.plan.solver_time_s
        unconstrained += int(out.plan.unconstrained.all())
        sim.write(Command(out.u))
    warm = step[ticks // 10 :]  # the first ticks warm caches up
    return BenchRow(
        plant=name, joints=len(controlled), method=method, backend=backend, horizon=horizon, rate_hz=rate_hz,
        ticks=ticks, median_us=float(np.median(warm) * 1e6), p99_us=float(np.percentile(warm, 99) * 1e6),
        solver_median_us=float(np.median(solver[ticks // 10 :]) * 1e6),
        overhead_median_us=float(np.median((step - solver)[ticks // 10 :]) * 1e6),
        unconstrained_pct=100.0 * unconstrained / ticks, failures=ctl.failures,
    )


def bench_controllers(
    ticks: int = 400, backends: tuple[str, ...] = ("daqp", "daqp!", "osqp!"), methods: tuple[str, ...] = ("ct", "fs", "ts"),
    baxter_joints: tuple[int, ...] = tuple(range(1, 8)), on_row: Callable[[BenchRow], None] | None = None,
) -> list[BenchRow]:
    """Baxter with 1..7 joints at 200 Hz, T_c = 20, and King Louie's 4 joints at 300 Hz, T_c = 35."""
    rows = []
    configs = [("baxter", BAXTER_RIGHT_ARM[:k], 20, 200.0) for k in baxter_joints]
    configs.append(("king-louie", None, 35, 300.0))
    for name, joints, horizon, rate in configs:
        for backend in backends:
            for method in methods:
                # the coupled methods on big problems are slow: fewer ticks keep the bench short
                n = ticks if method == "ct" or (joints is not None and len(joints) <= 3) else max(60, ticks // 4)
                row = _time_controller(name, joints, method, backend, horizon, rate, n, 20.0)
                rows.append(row)
                if on_row:
                    on_row(row)
    return rows


ADAPTIVE_BENCH = ("ct-mpc", "mrac-mpc", "mrac-direct", "composite-mpc")


def bench_adaptive(ticks: int = 400) -> list[dict]:
    """The adaptive controllers' step on King Louie (links 2-4, 300 Hz, T_c = 35),
    3 lb in the hand unknown to them, 20 deg steps every second."""
    from controllers.registry import make_controller

    rate = 300.0
    rows = []
    for name in ADAPTIVE_BENCH:
        sim = SimulatedPlant(plant.load_model("king-louie", payload_kg=3 * plant.LB_KG))
        ctl = make_controller(name, plant.load_model("king-louie"), 1.0 / rate, 35, joints=(1, 2, 3))
        ctl.reset(sim.u)
        step = np.empty(ticks)
        for k in range(ticks):
            sim.advance_to(k / rate)
            goal = np.deg2rad([0.0, 20.0, 20.0, 20.0]) * ((k // int(rate)) % 2)
            x = sim.read().x
            t0 = time.perf_counter()
            out = ctl.step(x, goal)
            step[k] = time.perf_counter() - t0
            sim.write(Command(out.u))
        warm = step[ticks // 10 :] * 1e6
        rows.append({"controller": name, "median_us": float(np.median(warm)), "p99_us": float(np.percentile(warm, 99))})
    base = rows[0]["median_us"]
    for r in rows:
        r["over_ct"] = r["median_us"] / base
        r["period_pct"] = r["median_us"] / (1e6 / rate) * 100.0
    return rows


def bench_simulator(duration_s: float = 2.0, repeats: int = 5) -> dict[str, dict]:
    """Real-time factor of each plant's simulator: the median of ``repeats`` runs."""
    out = {}
    for name in plant.PLANT_NAMES:
        sim = SimulatedPlant.create(name)
        u = sim.rest_input()
        sim.write(Command(u + 0.1 * (sim.info.u_max - u)))
        factors = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            sim.advance(duration_s)
            factors.append(duration_s / (time.perf_counter() - t0))
        out[name] = {"rtf_median": float(np.median(factors)), "rtf_min": float(np.min(factors)), "runs": repeats}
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
    doc = {
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "controllers": [asdict(r) for r in rows],
        "ratios": _ratios(rows),
        "adaptive": bench_adaptive(ticks),
        "simulator": bench_simulator(),
    }
    if json_path:
        json_path.write_text(json.dumps(doc, indent=2))
    return doc


def format_row(r: BenchRow) -> str:
    return (
        f"{r.plant:11}{r.joints:>3} {r.method.upper():>3}-MPC {r.backend:>5} T={r.horizon:<3}"
        f"{r.median_us:>9.0f}{r.p99_us:>9.0f}{r.solver_median_us:>9.0f}{r.overhead_median_us:>9.0f}"
        f"{r.unconstrained_pct:>8.0f}%{r.failures:>6}"
    )


HEADER = (
    f"{'plant':11}{'n':>3} {'method':>7} {'QP':>5} {'':4}"
    f"{'med us':>9}{'p99 us':>9}{'QP us':>9}{'rest us':>9}{'no-QP':>9}{'fail':>6}"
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
    if doc.get("adaptive"):
        lines.append("adaptation on King Louie links 2-4, 3 lb unknown, 300 Hz, T_c = 35 (same run)")
        for r in doc["adaptive"]:
            lines.append(f"  {r['controller']:14}{r['median_us']:>8.0f} us median {r['p99_us']:>8.0f} us p99"
                         f"   x{r['over_ct']:.1f} CT-MPC   {r['period_pct']:.0f}% of the period")
        lines.append("")
    lines.append("simulator real-time factor (median of runs, 1 kHz RK4)")
    for name, s in doc["simulator"].items():
        lines.append(f"  {name:11} {s['rtf_median']:6.1f}x  (min {s['rtf_min']:.1f}x)")
    return "\n".join(lines)
