"""The compiled simulator backend: its rigid-body kernels against Pinocchio, its
trajectories against the reference simulator's, in open and closed loop."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

import plant
from controllers.registry import make_controller
from plant import Command, Fault
from plant.actuation import actuation_form
from plant.catalog import BAXTER_RIGHT_ARM
from plant.compiled_simulator import CompiledSimulatedPlant
from plant.serial_chain import chain_of, forward_dynamics, gravity_torques
from plant.simulator import SimConfig, SimulatedPlant, make_simulated_plant

BODIES = [
    ("grub", {}), ("grub", {"payload_kg": 1.2, "payload_location": "end"}), ("king-louie", {}),
    ("king-louie", {"payload_kg": 1.36}), ("baxter", {}), ("baxter", {"payload_kg": 2.0}),
    ("baxter", {"joints": BAXTER_RIGHT_ARM[2:5]}),
]


@pytest.mark.parametrize("name, kwargs", BODIES)
def test_articulated_body_and_gravity_equal_pinocchios(name: str, kwargs: dict) -> None:
    model = plant.load_model(name, **kwargs).perturbed(1.3, 0.7)
    body, n = model.body, model.n_joints
    chain = chain_of(body)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, qd, tau = rng.uniform(-2, 2, n), rng.normal(0, 2, n), rng.normal(0, 10, n)
        qdd = pin.aba(body.model, body.data, q, qd, tau)
        g = pin.computeGeneralizedGravity(body.model, body.data, q)
        assert np.abs(forward_dynamics(chain, q, qd, tau) - qdd).max() <= 1e-12 * (1 + np.abs(qdd).max())
        assert np.abs(gravity_torques(chain, q) - g).max() <= 1e-12 * (1 + np.abs(g).max())


def test_a_joint_that_is_not_revolute_is_refused() -> None:
    import pinocchio

    model = pinocchio.Model()
    model.addJoint(0, pinocchio.JointModelPX(), pinocchio.SE3.Identity(), "slide")
    body = plant.load_model("grub").body
    body.model = model
    with pytest.raises(ValueError, match="not a revolute joint"):
        chain_of(body)


@pytest.mark.parametrize("name", plant.PLANT_NAMES)
def test_actuation_form_reproduces_the_models_dynamics(name: str) -> None:
    """xdot from the form (rigid body + T_x x + T_u u, L_x x + L_u u) equals the model's xdot."""
    model = plant.load_model(name, payload_kg=0.5)
    form = actuation_form(model)
    rng = np.random.default_rng(1)
    n = model.n_joints
    for _ in range(10):
        x = model.rest_state() + rng.normal(0, 0.5, model.n_states)
        u = model.rest_input() + rng.normal(0, 0.2, model.n_inputs)
        q, qd = x[n : 2 * n], x[:n]
        tau = form.torque_x @ x + form.torque_u @ u
        if form.compensated:
            tau = tau + model.compensation_body.gravity(q)
        xdot = np.concatenate([model.body.forward_dynamics(q, qd, tau), form.rates_x @ x + form.rates_u @ u])
        ref = model.xdot(x, u)
        assert np.abs(xdot - ref).max() <= 1e-12 * (1 + np.abs(ref).max())


CONFIGS = [
    SimConfig(),
    SimConfig(payload_schedule=((0.2, 0.9), (0.55, 0.0)), sensor_latency_s=0.003, mass_scale=1.2,
              inertia_scale=0.8, q_noise_std_rad=1e-3, pressure_noise_std_kpa=0.2),
]


@pytest.mark.parametrize("name", plant.PLANT_NAMES)
@pytest.mark.parametrize("config", CONFIGS, ids=["plain", "deviations"])
def test_open_loop_trajectories_equal_the_reference_simulators(name: str, config: SimConfig) -> None:
    sims = [SimulatedPlant.create(name, config=config, seed=3, backend=b) for b in ("reference", "compiled")]
    assert isinstance(sims[1], CompiledSimulatedPlant) and not isinstance(sims[0], CompiledSimulatedPlant)
    rng = np.random.default_rng(2)
    info = sims[0].info
    for k in range(240):
        if k % 40 == 0:
            u = rng.uniform(info.u_min, info.u_max) if name != "baxter" else rng.uniform(-0.5, 0.5, info.n_inputs)
            statuses = [s.write(Command(u)) for s in sims]
            assert statuses[0].faults == statuses[1].faults
        for s in sims:
            s.advance_to(k / 300.0)
        a, b = sims[0].read(), sims[1].read()
        assert a.t_s == b.t_s and a.faults == b.faults
        assert np.abs(a.x - b.x).max() <= 1e-9
        assert sims[0].payload_kg == sims[1].payload_kg
    sims[0].advance(0.05)
    sims[1].advance(0.05)
    assert np.abs(sims[0].state - sims[1].state).max() <= 1e-9


def test_saturation_and_valve_limits_act_as_in_the_reference() -> None:
    config = SimConfig(pressure_saturation_kpa=60.0, valve_flow_limit_kpa_s=150.0)
    sims = [SimulatedPlant.create("king-louie", config=config, backend=b) for b in ("reference", "compiled")]
    for s in sims:
        s.write(Command(np.full(s.info.n_inputs, s.info.u_max[0])))
    faults = []
    for k in range(1, 200):
        for s in sims:
            s.advance_to(k / 100.0)
        a, b = sims[0].read(), sims[1].read()
        assert a.faults == b.faults and np.abs(a.x - b.x).max() <= 1e-9
        faults.append(a.faults)
    assert any(Fault.PRESSURE_SATURATED in f for f in faults)
    assert sims[1].state[8:].max() <= 60.0


def test_a_mass_matrix_scaled_true_model_is_simulated_as_the_reference_does() -> None:
    true = plant.load_model("grub").with_joint_inertia(0.02)
    sims = [make_simulated_plant(true, backend=b) for b in ("reference", "compiled")]
    for s in sims:
        s.write(Command(np.array([80.0, 10.0])))
        s.advance(0.5)
    assert np.abs(sims[0].state - sims[1].state).max() <= 1e-9
    assert abs(sims[1].state[1]) > 0.1  # it moved


@pytest.mark.parametrize("name, controller, joints, rate", [
    ("king-louie", "ct-mpc", (1, 2, 3), 300.0), ("baxter", "ct-mpc", None, 200.0), ("grub", "mrac-mpc", None, 100.0),
])
def test_closed_loop_trajectories_equal_the_reference_simulators(name, controller, joints, rate) -> None:
    runs = []
    for backend in ("reference", "compiled"):
        sim = SimulatedPlant.create(name, payload_kg=0.4, backend=backend)
        model = plant.load_model(name)
        ctl = make_controller(controller, model, 1.0 / rate, 20, joints=joints)
        ctl.reset(sim.u)
        goal = np.full(model.n_joints, math.radians(25.0))
        states = []
        for k in range(int(rate)):
            sim.advance_to(k / rate)
            x = sim.read().x
            sim.write(Command(ctl.step(x, goal).u))
            states.append(x)
        runs.append(np.array(states))
    assert np.abs(runs[0] - runs[1]).max() <= 1e-9
    assert np.abs(runs[0][-1, model.n_joints : 2 * model.n_joints][list(joints or [0])]).max() > 0.1


def test_the_same_seed_gives_the_same_noise_on_either_backend() -> None:
    config = SimConfig(q_noise_std_rad=0.01, qd_noise_std_rad_s=0.02)
    sims = [SimulatedPlant.create("baxter", config=config, seed=7, backend=b) for b in ("reference", "compiled")]
    for k in range(1, 20):
        for s in sims:
            s.advance_to(k * 0.005)
        assert np.abs(sims[0].read().x - sims[1].read().x).max() <= 1e-9
    sims[1].reset()
    sims[0].reset()
    assert np.array_equal(sims[0].read().x, sims[1].read().x)


def test_unknown_backend_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="'jit'.*reference, compiled"):
        SimulatedPlant.create("grub", backend="jit")


def test_an_experiment_picks_the_backend_by_its_plant_backend_key(tmp_path) -> None:
    """``plant.backend = "compiled"`` (a --set override, as `softarm tune` trial keys are)
    runs the same experiment to the same metrics."""
    from console.experiments.runner import run_experiment
    from console.experiments.schema import ExperimentError, load_experiment

    sets = ["duration_s=1.5", "goal.hold_s=0.75", "controllers.1.tune=false"]
    runs = {}
    for backend in ("reference", "compiled"):
        e = load_experiment("king-louie-steps", sets + [f'plant.backend="{backend}"'])
        assert e.plant.backend == backend
        runs[backend] = run_experiment(e, tmp_path / backend, record=False, plots=False)["runs"]
    for ref, fast in zip(runs["reference"], runs["compiled"]):
        for link, metrics in ref["links"].items():
            for key, value in metrics.items():
                other = fast["links"][link][key]
                assert (value is None and other is None) or abs(value - other) <= 1e-6 * max(1.0, abs(value)), key
    with pytest.raises(ExperimentError, match="plant.backend"):
        load_experiment("king-louie-steps", ['plant.backend="gpu"'])
