"""The simulator: integration accuracy, conservation, valves, sensing, the plant interface."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import plant
from plant import LB_KG, Command, Fault, load_model
from plant.integrators import rk4_step
from plant.simulator import SimConfig, SimulatedPlant


def test_rk4_matches_the_matrix_exponential_to_fourth_order() -> None:
    a = np.array([[0.0, 1.0], [-40.0, -0.5]])
    b = np.array([[0.0], [40.0]])
    x0, u = np.array([0.3, -0.1]), np.array([0.2])

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return a @ x + b @ u

    aug = np.zeros((3, 3))
    aug[:2, :2], aug[:2, 2:] = a, b
    errors = []
    for dt in (0.01, 0.005):
        exact = scipy.linalg.expm(aug * dt) @ np.concatenate([x0, u])
        errors.append(np.abs(rk4_step(f, x0, u, dt) - exact[:2]).max())
    assert errors[0] < 1e-6
    assert errors[0] / errors[1] == pytest.approx(32.0, rel=0.15)  # local error O(dt^5)


@pytest.mark.parametrize("name", plant.PLANT_NAMES)
def test_energy_is_conserved_without_damping_or_input_change(name: str) -> None:
    """10 s of undamped motion from a displaced pose: bounded energy drift."""
    model = load_model(name)
    if name == "baxter":
        model = model.with_params(kd_nms_rad=0.0)
        q0 = np.deg2rad([20.0, -20.0, 15.0, 30.0, 10.0, -10.0, 5.0])
    else:
        model = model.with_params(damping_nms_rad=0.0)
        q0 = np.deg2rad([25.0, 30.0, -20.0, 15.0])[: model.n_joints]
    sim = SimulatedPlant(model, SimConfig(initial_q_rad=tuple(q0)))
    sim.write(Command(sim.rest_input()))  # pressures (or q_des) held at rest: the arm swings
    e0 = model.mechanical_energy(sim.state, sim.u)
    energies, travel = [], 0.0
    for _ in range(100):
        sim.advance(0.1)
        energies.append(model.mechanical_energy(sim.state, sim.u))
        travel = max(travel, np.abs(sim.state[model.n_joints : 2 * model.n_joints] - q0).max())
    swing = np.ptp(energies)
    moving = abs(e0 - model.mechanical_energy(model.rest_state(), sim.u))
    assert np.rad2deg(travel) > 10.0  # it swung
    assert swing < 2e-4 * moving, f"energy drift {swing:.3g} J of {moving:.3g} J"


@pytest.mark.parametrize("name", ["grub", "king-louie"])
def test_chamber_pressure_follows_the_first_order_response(name: str) -> None:
    sim = SimulatedPlant.create(name)
    n = sim.info.n_joints
    p0 = sim.rest_input()
    u = p0.copy()
    u[:n] = 100.0
    u[n:] = 10.0
    sim.write(Command(u))
    alpha = sim.true_model.params.alpha_plus_1_s[0]
    p_ss = sim.true_model.steady_state_pressure(u)
    for t_check in (0.1, 0.25, 0.5, 2.0):
        sim.advance(t_check - sim.t_s)
        m = sim.read()
        expected = p_ss + (p0 - p_ss) * np.exp(alpha * m.t_s)
        assert np.allclose(np.concatenate([m.p_plus_kpa, m.p_minus_kpa]), expected, atol=1e-6)
    sim.advance(3.0)
    m = sim.read()
    assert np.allclose(m.p_plus_kpa, 100.0, atol=1e-3) and np.allclose(m.p_minus_kpa, 10.0, atol=1e-3)


def test_pressure_saturation_is_never_exceeded() -> None:
    sim = SimulatedPlant.create("king-louie", config=SimConfig(pressure_saturation_kpa=90.0))
    sim.write(Command(np.full(8, sim.info.u_max[0])))
    seen_max = 0.0
    saturated = False
    for _ in range(3000):
        sim.step()
        m = sim.read()
        seen_max = max(seen_max, m.p_plus_kpa.max(), m.p_minus_kpa.max())
        saturated |= bool(m.faults & Fault.PRESSURE_SATURATED)
    assert seen_max <= 90.0
    assert seen_max == pytest.approx(90.0)
    assert saturated


def test_valve_flow_limit_bounds_the_pressure_rate() -> None:
    limit = 50.0  # kPa/s, far below the unlimited 4 * 100 kPa/s of a full step
    sim = SimulatedPlant.create("grub", config=SimConfig(valve_flow_limit_kpa_s=limit))
    sim.write(Command(np.array([137.9, 0.0])))
    previous = sim.read()
    for _ in range(500):
        sim.step()
        m = sim.read()
        rate = np.abs(np.concatenate([m.p_plus_kpa - previous.p_plus_kpa, m.p_minus_kpa - previous.p_minus_kpa]))
        assert rate.max() / sim.dt_s <= limit * (1 + 1e-9)
        previous = m
    assert previous.p_plus_kpa[0] == pytest.approx(35.0 + limit * 0.5, rel=1e-6)


def test_the_same_seed_gives_the_same_trajectory() -> None:
    config = SimConfig(q_noise_std_rad=0.01, pressure_noise_std_kpa=0.5, sensor_latency_s=0.005)

    def run(seed: int) -> np.ndarray:
        sim = SimulatedPlant.create("king-louie", config=config, seed=seed)
        rows = []
        for k in range(300):
            if k % 3 == 0:
                m = sim.read()
                u = sim.rest_input() + np.concatenate([np.full(4, 20.0), np.full(4, -20.0)]) * np.sin(0.01 * k)
                sim.write(Command(u))
                rows.append(np.concatenate([[m.t_s], m.q_rad, m.p_plus_kpa]))
            sim.step()
        return np.array(rows)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_sensor_latency_delays_measurements() -> None:
    sim = SimulatedPlant.create("grub", config=SimConfig(sensor_latency_s=0.02))
    sim.write(Command(np.array([120.0, 0.0])))
    sim.advance(0.5)
    assert sim.read().t_s == pytest.approx(0.48)
    assert sim.read().q_rad[0] < sim.state[1]  # the arm is still rising


def test_sensor_noise_has_the_configured_spread() -> None:
    sim = SimulatedPlant.create("grub", config=SimConfig(q_noise_std_rad=0.01), seed=3)
    samples = np.array([sim.read().q_rad[0] for _ in range(4000)])
    assert np.std(samples) == pytest.approx(0.01, rel=0.05)
    assert abs(np.mean(samples)) < 0.001


def test_payload_schedule_attaches_and_detaches_on_time() -> None:
    """Pick and place: 3 lb on at 0.5 s and off at 1.0 s; the loaded arm sags."""
    schedule = ((0.5, 3 * LB_KG), (1.0, 0.0))
    sim = SimulatedPlant.create("king-louie", config=SimConfig(payload_schedule=schedule))
    u = sim.rest_input()
    u[1] += 30.0  # raise link 2 a little
    sim.write(Command(u))
    sim.advance(0.49)
    assert sim.payload_kg == 0.0
    sim.advance(0.02)
    assert sim.payload_kg == pytest.approx(3 * LB_KG)
    sim.advance(0.5)
    assert sim.payload_kg == 0.0
    sim.reset()
    assert sim.payload_kg == 0.0 and sim.t_s == 0.0


def test_a_payload_changes_where_the_arm_settles() -> None:
    def settle(payload_kg: float) -> float:
        sim = SimulatedPlant.create("king-louie", payload_kg=payload_kg)
        u = sim.rest_input()
        u[1] += 40.0
        u[5] -= 20.0
        sim.write(Command(u))
        sim.advance(8.0)
        return float(np.rad2deg(sim.read().q_rad[1]))

    bare, loaded = settle(0.0), settle(3 * LB_KG)
    assert bare > 15.0
    assert loaded < bare - 5.0


def test_scaled_true_plant_differs_from_nominal() -> None:
    nominal = SimulatedPlant.create("grub")
    stiffer = SimulatedPlant.create("grub", config=SimConfig(param_scale={"stiffness_nm_rad": 2.0}))
    for sim in (nominal, stiffer):
        sim.write(Command(np.array([80.0, 20.0])))
        sim.advance(5.0)
    ratio = nominal.read().q_rad[0] / stiffer.read().q_rad[0]
    assert ratio == pytest.approx(2.0, rel=0.1)  # gravity makes it not exactly 2
    with pytest.raises(ValueError, match="stifness"):
        SimulatedPlant.create("grub", config=SimConfig(param_scale={"stifness": 2.0}))


def test_baxter_step_in_q_des_rings_and_settles_at_q_des() -> None:
    sim = SimulatedPlant.create("baxter")
    q_des = np.zeros(7)
    q_des[2] = np.deg2rad(20.0)
    sim.write(Command(q_des))
    peak = 0.0
    for _ in range(200):
        sim.advance(0.01)
        peak = max(peak, sim.read().q_rad[2])
    assert peak > np.deg2rad(25.0)  # underdamped: overshoot
    sim.advance(60.0)
    assert sim.read().q_rad[2] == pytest.approx(np.deg2rad(20.0), abs=np.deg2rad(0.5))


# -- the plant interface: bad commands never reach the physics ------------------------


def test_nan_command_is_rejected_and_the_previous_input_kept() -> None:
    sim = SimulatedPlant.create("king-louie")
    good = sim.rest_input() + 10.0
    assert sim.write(Command(good)).ok
    bad = good.copy()
    bad[3] = np.nan
    status = sim.write(Command(bad))
    assert not status.ok
    assert "p_des_plus" in status.message and "kl_wrist" in status.message
    assert np.array_equal(sim.u, good)
    sim.advance(0.1)
    m = sim.read()
    assert m.faults & Fault.REJECTED_COMMAND
    assert np.all(np.isfinite(m.q_rad))
    assert not sim.read().faults  # faults are reported once


def test_out_of_range_command_is_clamped_to_the_actuator_limits() -> None:
    sim = SimulatedPlant.create("grub")
    status = sim.write(Command(np.array([500.0, -20.0])))
    assert status.ok and status.faults & Fault.CLAMPED_COMMAND
    assert np.array_equal(sim.u, [sim.info.u_max[0], 0.0])


def test_wrong_size_command_is_rejected() -> None:
    sim = SimulatedPlant.create("baxter")
    status = sim.write(Command(np.zeros(3)))
    assert not status.ok and "7" in status.message


def test_plant_describes_itself() -> None:
    sim = SimulatedPlant.create("baxter")
    assert isinstance(sim, plant.Plant)
    info = sim.info
    assert info.joint_names[0] == "right_s0" and info.n_inputs == 7
    assert info.urdf_path.name == "baxter.urdf" and info.urdf_path.exists()
    assert info.rate_hz == pytest.approx(1000.0)
    kl = SimulatedPlant.create("king-louie").info
    assert kl.input_kind == plant.InputKind.PRESSURE and kl.n_inputs == 8
    assert kl.urdf_path.exists()


def test_bad_payload_keeps_the_simulation_unharmed() -> None:
    sim = SimulatedPlant.create("king-louie")
    sim.advance(0.1)
    for bad in (-1.0, float("nan"), 50.0):
        with pytest.raises(ValueError, match="payload_kg"):
            sim.set_payload(bad)
    assert sim.payload_kg == 0.0
    sim.advance(0.1)
    assert sim.t_s == pytest.approx(0.2)


def test_bad_simulator_settings_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        SimConfig(dt_s=0.0)
    with pytest.raises(ValueError, match="q_noise_std_rad"):
        SimConfig(q_noise_std_rad=-1.0)
    with pytest.raises(ValueError, match="payload_kg"):
        SimulatedPlant.create("grub", config=SimConfig(payload_schedule=((1.0, -2.0),)))
    with pytest.raises(plant.UnknownPlantError):
        SimulatedPlant.create("nightcrawler")


def test_advance_to_keeps_plant_time_on_the_controller_clock() -> None:
    """300 Hz ticks over a 1 kHz simulator: no drift after many ticks."""
    sim = SimulatedPlant.create("grub")
    for k in range(1, 301):
        sim.advance_to(k / 300.0)
        assert k / 300.0 - sim.dt_s < sim.t_s <= k / 300.0 + 1e-12
    assert sim.t_s == pytest.approx(1.0)


def test_the_safe_state_vents_every_chamber_at_once_and_holds_until_a_write() -> None:
    sim = SimulatedPlant.create("king-louie")
    sim.write(Command(np.full(8, 90.0)))
    sim.advance(0.5)
    p_before = sim.state[8:]
    status = sim.write_safe_state()
    assert status.ok and np.all(status.applied == 0.0) and np.all(sim.u == 0.0)
    sim.advance(0.05)
    assert np.all(sim.state[8:] < p_before)  # venting from the very next step
    assert np.all(sim.write_safe_state().applied == 0.0)
    assert sim.write(Command(np.full(8, 40.0))).ok and np.all(sim.u == 40.0)  # a write releases it


def test_baxters_safe_state_holds_the_last_measured_q_clipped_to_the_input_limits() -> None:
    sim = SimulatedPlant.create("baxter")
    q0 = np.array([0.3, -0.2, 0.4, 0.5, 0.0, 0.3, 0.0])
    q0[0] = sim.info.u_max[0] + 0.2  # past its input limit (only a simulator starts there)
    sim = SimulatedPlant.create("baxter", config=SimConfig(initial_q_rad=tuple(q0)))
    measured = sim.read().q_rad
    held = sim.write_safe_state().applied
    np.testing.assert_array_equal(held, np.clip(measured, sim.info.u_min, sim.info.u_max))
    assert held[0] == sim.info.u_max[0]
    sim.advance(0.2)
    assert np.abs(sim.read().q_rad - held).max() > 0.01  # the arm moves on (toward it): the hold stays
    np.testing.assert_array_equal(sim.write_safe_state().applied, held)
    np.testing.assert_array_equal(sim.u, held)
