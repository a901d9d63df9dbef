"""``softarm bench``'s controller section: its staged step is the controller's step,
and every section reports what it says (free and binding ticks, stages, solvers).
No speed is asserted here (the bench measures; this machine is shared)."""

from __future__ import annotations

import numpy as np
import pytest

import plant
from console import bench
from controllers.mpc import LinearizedMPC
from plant import Command
from plant.simulator import SimulatedPlant


@pytest.mark.parametrize("name, horizon, rate", [("baxter", 20, 200.0), ("king-louie", 35, 300.0)])
def test_the_staged_step_is_the_controllers_step(name: str, horizon: int, rate: float) -> None:
    """The bench times LinearizedMPC.step's stages one by one; the sequence it runs
    must be the step itself (same inputs, plans and state), free and binding ticks."""
    model = plant.load_model(name)
    staged, plain = (LinearizedMPC(model, "ct", 1.0 / rate, horizon) for _ in range(2))
    sim = SimulatedPlant.create(name, backend="compiled")
    for ctl in (staged, plain):
        ctl.reset(sim.u)
    kinds = set()
    for k in range(90):
        sim.advance_to(k / rate)
        x = sim.read().x
        goal = bench.bench_goal(name, model.n_joints, k, rate)
        out, seconds = bench.staged_step(staged, x, goal)
        ref = plain.step(x, goal)
        assert np.array_equal(out.u, ref.u) and np.array_equal(out.plan.u, ref.plan.u)
        assert np.array_equal(out.plan.unconstrained, ref.plan.unconstrained)
        assert seconds.shape == (len(bench.STAGES),) and np.all(seconds >= 0.0)
        kinds.add(bool(ref.plan.unconstrained.all()))
        sim.write(Command(ref.u))
    assert kinds == {True, False}, "the bench's goals give free and binding ticks"


def test_the_bench_sections_report_free_and_binding_ticks_stages_and_solvers() -> None:
    row = bench._time_controller("baxter", None, "ct", "daqp", 20, 200.0, 120)
    assert row.free_median_us is not None and row.binding_median_us is not None
    assert 0.0 < row.unconstrained_pct < 100.0
    line = bench.format_row(row)
    assert line.split()[:3] == ["baxter", "7", "CT-MPC"]

    stages, recorded = bench.bench_stages(ticks=90)
    assert [r["config"] for r in stages] == ["baxter 7j CT T=20", "king-louie 4j CT T=35"]
    for r in stages:
        assert set(r["binding"]["stages_us"]) == set(bench.STAGES) | {"glue"}
        assert r["free"]["stages_us"]["QP solves"] == 0.0 < r["binding"]["stages_us"]["QP solves"]
    solvers = bench.bench_solvers(recorded)
    for entry in solvers["configs"]:
        results = entry["results"]
        assert results["daqp"]["max_deviation"] <= 1e-9 and results["daqp"]["failures"] == 0
        for name in ("osqp", "quadprog", "proxsuite"):
            if name in results:
                assert results[name]["max_deviation"] <= 1e-3, name  # the same plans, to each solver's tolerance
    text = bench.format_bench({"controllers": [], "ratios": [], "stages": stages, "solvers": solvers,
                               "simulator": {}})
    assert "Riccati" in text and "daqp" in text


def test_the_bench_runs_the_console_s_rate_and_horizon_and_the_experiments_steps() -> None:
    """One place for the thesis's rate and horizon (console.control.control_spec): the bench's
    configurations and the thesis's experiments agree with it."""
    from console.experiments.schema import load_experiment

    for experiment in bench.CLOSED_LOOPS:
        e = load_experiment(experiment)
        if e.plant.name != "grub":  # the Grub's simulations in the thesis ran at 100 Hz (Ch 4)
            spec = bench.thesis_spec(e.plant.name)
            assert (e.rate_hz, e.horizon) == (spec.rate_hz, spec.horizon), experiment
    assert (bench.thesis_spec("king-louie").rate_hz, bench.thesis_spec("king-louie").horizon) == (300.0, 35)
    assert (bench.thesis_spec("baxter").rate_hz, bench.thesis_spec("baxter").horizon) == (200.0, 20)
