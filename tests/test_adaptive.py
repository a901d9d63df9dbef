"""MRAC/MPC, direct MRAC and the composite law (Eq 4.8-4.15), and theta files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

import plant
from controllers.adaptive import AdaptiveGains, AdaptiveMPC, _static_input_gain, default_adaptive_gains
from controllers.linearization import joint_indices
from controllers.mpc import LinearizedMPC
from controllers.regressor import GRUB_PHI, KING_LOUIE_PHI, Regressor, RegressorError, default_layout
from controllers.registry import make_controller
from controllers.theta import ThetaFileError, load_theta, save_theta
from plant import Command
from plant.simulator import SimulatedPlant

LB = plant.LB_KG
GRUB_DT = 0.01  # the thesis's Grub rate, 100 Hz


def grub_mrac(law: str = "mrac-mpc", nominal_payload_kg: float = 0.0, gains: AdaptiveGains | None = None):
    model = plant.load_model("grub", payload_kg=nominal_payload_kg, payload_location="end")
    return AdaptiveMPC(LinearizedMPC(model, "ct", GRUB_DT, 30), law, gains=gains)


def run(ctl, sim: SimulatedPlant, goal_rad, seconds: float, dt: float = GRUB_DT, record=None):
    ctl.reset(sim.u)
    for k in range(int(round(seconds / dt))):
        sim.advance_to(sim.t_s + dt if k else sim.t_s)
        m = sim.read()
        goal = goal_rad(k * dt) if callable(goal_rad) else goal_rad
        out = ctl.step(m.x, np.atleast_1d(goal))
        assert np.all(out.u >= sim.info.u_min - 1e-9) and np.all(out.u <= sim.info.u_max + 1e-9)
        sim.write(Command(out.u))
        if record is not None:
            record.append((ctl.theta.copy(), ctl.telemetry.omega_rad_s2.copy(), ctl.telemetry.phi.copy()))


def grub_sim(payload_lb: float) -> SimulatedPlant:
    return SimulatedPlant(plant.load_model("grub", payload_kg=payload_lb * LB, payload_location="end"), seed=0)


# -- the regressor -------------------------------------------------------------------------


def test_regressors_are_the_thesis_columns() -> None:
    kl = plant.load_model("king-louie")
    assert default_layout(kl, (1, 2, 3)) == KING_LOUIE_PHI[1:]
    assert [len(c) for c in KING_LOUIE_PHI] == [6, 2, 10, 10]  # Eq 4.15 without its zero padding
    assert KING_LOUIE_PHI[2] == KING_LOUIE_PHI[3]  # "Columns 3 and 4 are identical"
    grub = plant.load_model("grub")
    assert default_layout(grub, (0,)) == GRUB_PHI and len(GRUB_PHI[0]) == 6  # Eq 4.14


def test_regressor_elements_are_entries_of_a_times_states() -> None:
    kl = plant.load_model("king-louie")
    rng = np.random.default_rng(3)
    x = kl.rest_state().copy()
    x[:4], x[4:8] = rng.normal(0, 0.5, 4), rng.uniform(-0.6, 0.6, 4)
    a, _, c = kl.state_matrices(x)
    reg = Regressor(kl, [("a[2,6]", "g[2]", "M[2,2]", "1"), ("a[3,11]",)])
    phi = reg.evaluate(kl, x, a)
    g = np.linalg.solve(kl.mass_matrix(x[4:8]), kl.gravity(x[4:8]))
    assert phi[0] == pytest.approx(a[1, 5] * x[5])  # a_2,6 q_2, numbered from 1
    assert phi[1] == pytest.approx(g[1]) and phi[1] == pytest.approx(-c[1])  # M^-1 G of link 2 (Eq 3.13)
    assert phi[2] == pytest.approx(kl.mass_matrix(x[4:8])[1, 1])
    assert phi[3] == 1.0
    assert phi[4] == pytest.approx(a[2, 10] * x[10])  # a_3,11 p3+
    assert reg.per_link_sum(np.ones(5)).tolist() == [4.0, 1.0]


@pytest.mark.parametrize("bad", ["a[0,1]", "a[17,1]", "g[5]", "q", "a[1]", "M[5,5]"])
def test_a_bad_regressor_element_is_a_clear_error(bad: str) -> None:
    with pytest.raises(RegressorError, match="regressor element"):
        Regressor(plant.load_model("king-louie"), [(bad,)])


# -- gains -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "change, field",
    [({"gamma": ((-1.0,) * 6,)}, "gamma"), ({"sigma": ((math.nan,) * 6,)}, "sigma"),
     ({"alpha_ref": (0.0,)}, "alpha_ref"), ({"gamma": ((1.0,) * 5,)}, "gamma")],
)
def test_negative_nan_or_misshapen_gains_are_refused(change: dict, field: str) -> None:
    base = default_adaptive_gains(GRUB_PHI, "grub").model_dump()
    with pytest.raises(ValidationError, match=field):
        AdaptiveGains(**{**base, **change})


def test_gains_of_another_layout_are_refused_and_the_old_ones_kept() -> None:
    ctl = grub_mrac()
    before = ctl.gains
    with pytest.raises(ValueError, match="regressor sizes"):
        ctl.set_gains(default_adaptive_gains(KING_LOUIE_PHI, "king-louie"))
    assert ctl.gains is before


def test_an_unknown_law_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown adaptive law"):
        grub_mrac().set_law("l1")


# -- the law (Eq 4.9-4.12) ----------------------------------------------------------------------


def test_nothing_adapts_inside_the_deadband() -> None:
    """|q_err| < 1 deg: theta' = 0 (Eq 4.11), so theta stays exactly where it was."""
    ctl = grub_mrac()
    sim = grub_sim(3.0)
    start = np.deg2rad(0.5)  # a goal half a degree away: the arm settles within the deadband
    history: list = []
    run(ctl, sim, start, 4.0, record=history)
    assert np.all(np.abs(np.rad2deg(ctl.telemetry.q_err_rad)) < 1.0)
    thetas = np.array([h[0] for h in history])
    assert np.all(thetas == 0.0)


def test_theta_stays_bounded_under_sigma_modification_with_a_persistent_error() -> None:
    """A goal the arm cannot reach with 3 lb keeps q_err large for a minute; with
    sigma-modification each theta_j is driven towards Gamma_j Phi_j sign(e) / sigma_j,
    so it never exceeds the largest such value met (Eq 4.11)."""
    gains = default_adaptive_gains(GRUB_PHI, "grub").model_copy(update={"sigma": ((2.0,) * 6,)})
    ctl = grub_mrac(gains=gains)
    sim = grub_sim(3.0)
    history: list = []
    run(ctl, sim, np.deg2rad(150.0), 60.0, record=history)
    assert abs(np.rad2deg(ctl.telemetry.q_err_rad[0])) > 20.0  # the error did persist
    thetas = np.array([h[0] for h in history])
    phis = np.array([h[2] for h in history])
    bound = np.max(ctl._gamma * np.abs(phis) / gains.flat("sigma"), axis=0)
    assert np.all(np.isfinite(thetas))
    assert np.all(np.abs(thetas).max(axis=0) <= bound * (1 + 1e-6) + 1e-12)
    # and it is not frozen either: theta sits near its equilibrium, not at zero
    assert np.abs(thetas[-1]).max() > 0.1 * bound.max()


def test_mrac_mpc_removes_most_of_the_steady_error_an_unknown_payload_causes() -> None:
    """The point of Sec 4.2: 3 lb the controller does not know sags the Grub; the
    adaptive terms enter the MPC model (Eq 4.8) and pull the arm to the goal."""
    goal = np.deg2rad(30.0)
    nominal = LinearizedMPC(plant.load_model("grub"), "ct", GRUB_DT, 30)
    sim = grub_sim(3.0)
    run(nominal, sim, goal, 12.0)
    sag_nominal = abs(goal - sim.read().q_rad[0])
    ctl = grub_mrac()
    sim = grub_sim(3.0)
    run(ctl, sim, goal, 12.0)
    sag_adaptive = abs(goal - sim.read().q_rad[0])
    assert np.rad2deg(sag_nominal) > 3.0
    assert sag_adaptive < 0.5 * sag_nominal
    assert np.all(ctl.telemetry.omega_rad_s2 != 0.0)


def test_with_the_payload_known_the_adaptive_terms_stay_smaller() -> None:
    """Omega compensates what the model gets wrong: with the 3 lb in the model the
    MRAC terms stay well below those the unknown payload needs, and the composite
    law's prediction-error part learns (almost) nothing."""
    goal = lambda t: np.deg2rad(30.0 if (t // 4) % 2 == 0 else -10.0)  # noqa: E731
    results = {}
    for known in (0.0, 3.0):
        for law in ("mrac-mpc", "composite-mpc"):
            ctl = grub_mrac(law, nominal_payload_kg=known * LB)
            history: list = []
            run(ctl, grub_sim(3.0), goal, 16.0, record=history)
            results[(known, law)] = (np.mean([np.abs(h[1]).sum() for h in history]), ctl)
    assert results[(3.0, "mrac-mpc")][0] < 0.6 * results[(0.0, "mrac-mpc")][0]
    learnt = {known: np.abs(results[(known, "composite-mpc")][1]._pe.theta).sum() for known in (0.0, 3.0)}
    assert learnt[3.0] < 0.1 * learnt[0.0]


def test_the_reference_model_follows_eq_4_9_and_sines_pass_through() -> None:
    ctl = grub_mrac()
    sim = grub_sim(0.0)
    ctl.reset(sim.u)
    x = sim.read().x
    ctl.step(x, np.array([1.0]))
    alpha = ctl.gains.alpha_ref[0]
    assert ctl.telemetry.q_ref_rad[0] == pytest.approx(1.0 - math.exp(-alpha * GRUB_DT), rel=1e-9)
    ctl.reference_passthrough = True
    ctl.step(x, np.array([0.7]))
    assert ctl.telemetry.q_ref_rad[0] == 0.7


def test_the_law_changes_live_and_keeps_theta() -> None:
    ctl = grub_mrac()
    run(ctl, grub_sim(3.0), np.deg2rad(30.0), 3.0)
    learnt = ctl.theta.copy()
    assert np.any(learnt != 0.0)
    ctl.set_law("none")
    out = ctl.step(grub_sim(3.0).read().x, np.array([0.3]))
    assert np.array_equal(ctl.theta, learnt) and np.all(ctl.telemetry.omega_rad_s2 == 0.0)
    assert np.all(np.isfinite(out.u))
    ctl.set_law("mrac-direct")
    assert np.array_equal(ctl.theta, learnt)


# -- Omega in the model (Eq 4.8) and in the input (Eq 4.13) ---------------------------------------


def test_omega_enters_the_model_as_an_acceleration_discretized_exactly() -> None:
    """accel_offset = -Omega on link 2's continuous acceleration row: each joint's
    disturbance d changes by exactly the zero-order-hold response of the full
    model to that constant acceleration (scipy's expm as the reference), about
    -Omega dt on qd_2; A and B of the per-joint models are untouched."""
    import scipy.linalg

    kl = plant.load_model("king-louie")
    dt = 1 / 300
    mpc = LinearizedMPC(kl, "ct", dt, 35)
    rng = np.random.default_rng(0)
    x, u = kl.rest_state().copy(), kl.rest_input()
    x[4:8] = rng.uniform(-0.5, 0.5, 4)
    states, _ = joint_indices(kl)
    omega = np.array([0.0, 5.0, 0.0, 0.0])
    plain = mpc.linearize(x, u)
    shifted = mpc.linearize(x, u, accel_offset=-omega)
    a = kl.state_matrices(x)[0]
    aug = np.zeros((17, 17))
    aug[:16, :16] = a * dt
    aug[:16, 16] = np.concatenate([-omega, np.zeros(12)]) * dt
    response = scipy.linalg.expm(aug)[:16, 16]
    assert np.allclose(shifted.w - plain.w, response[states], rtol=1e-9, atol=1e-13)
    assert (shifted.w - plain.w)[1, 0] == pytest.approx(-5.0 * dt, rel=0.1)
    assert np.array_equal(shifted.A, plain.A) and np.array_equal(shifted.B, plain.B)


def test_direct_mrac_adds_the_input_that_makes_omega_of_acceleration() -> None:
    """Eq 4.13 through the inputs' static gain: the correction's steady effect on
    the link's acceleration is Omega itself (before clamping)."""
    grub = plant.load_model("grub")
    mpc = LinearizedMPC(grub, "ct", GRUB_DT, 30)
    linear = mpc.continuous_model(grub.rest_state(), grub.rest_input())
    gain = _static_input_gain(linear, grub, 1)
    g = gain[0]
    du = g / (g @ g) * 2.5
    assert g @ du == pytest.approx(2.5)
    assert du[0] > 0 > du[1]  # more pressure in the + chamber, less in the - one


# -- theta as a first-class state -----------------------------------------------------------------


def test_theta_saved_and_loaded_gives_the_identical_next_control(tmp_path) -> None:
    for law in ("mrac-mpc", "composite-mpc"):
        a = grub_mrac(law)
        sim = grub_sim(3.0)
        run(a, sim, np.deg2rad(30.0), 3.0)
        path = save_theta(tmp_path / f"{law}.json", a, "grub")
        b = grub_mrac(law)
        load_theta(path, b, "grub")
        m = sim.read()
        a.reset(sim.u)
        b.reset(sim.u)
        ua = a.step(m.x, np.array([0.2])).u
        ub = b.step(m.x, np.array([0.2])).u
        assert np.array_equal(ua, ub)
        assert np.array_equal(a.theta, b.theta)


def test_reset_keeps_theta_and_reset_theta_clears_it() -> None:
    ctl = grub_mrac("composite-mpc")
    run(ctl, grub_sim(3.0), np.deg2rad(30.0), 2.0)
    learnt = ctl.theta.copy()
    ctl.reset()
    assert np.array_equal(ctl.theta, learnt)
    ctl.reset_theta()
    assert np.all(ctl.theta == 0.0) and np.all(ctl._pe.theta == 0.0)


def test_a_theta_file_for_another_plant_or_regressor_is_refused_and_changes_nothing(tmp_path) -> None:
    grub = grub_mrac()
    run(grub, grub_sim(3.0), np.deg2rad(30.0), 2.0)
    path = save_theta(tmp_path / "grub.json", grub, "grub")
    kl = AdaptiveMPC(LinearizedMPC(plant.load_model("king-louie"), "ct", 1 / 300, 35, joints=(1, 2, 3)), "mrac-mpc")
    with pytest.raises(ThetaFileError, match="plant 'grub', not 'king-louie'"):
        load_theta(path, kl, "king-louie")
    other = AdaptiveMPC(LinearizedMPC(plant.load_model("grub"), "ct", GRUB_DT, 30), "mrac-mpc",
                        layout=[("a[1,2]", "g[1]")])
    before = other.theta.copy()
    with pytest.raises(ThetaFileError, match="regressor"):
        load_theta(path, other, "grub")
    assert np.array_equal(other.theta, before)
    doc = json.loads(path.read_text())
    doc["theta"][0][0] = "x"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(ThetaFileError, match="finite number"):
        load_theta(bad, grub, "grub")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ThetaFileError, match="not a theta file"):
        load_theta(tmp_path / "junk.json", grub, "grub")
    with pytest.raises(ThetaFileError, match="no theta file"):
        load_theta(tmp_path / "missing.json", grub, "grub")


# -- the registry -----------------------------------------------------------------------------------


def test_the_registry_builds_the_adaptive_controllers_with_scalar_gains() -> None:
    kl = plant.load_model("king-louie")
    for name in ("mrac-mpc", "mrac-direct", "composite-mpc"):
        ctl = make_controller(name, kl, 1 / 300, 35, joints=(1, 2, 3), options={"gamma": 50.0, "sigma": 0.5})
        assert ctl.law == name and ctl.joints == (1, 2, 3)
        assert set(ctl.gains.flat("gamma")) == {50.0} and set(ctl.gains.flat("sigma")) == {0.5}
    with pytest.raises(ValueError, match="options are"):
        make_controller("mrac-mpc", kl, 1 / 300, 35, options={"gain": 1.0})
    with pytest.raises(ValidationError):
        make_controller("mrac-mpc", kl, 1 / 300, 35, options={"gamma": -1.0})


def test_an_adaptive_controller_never_commands_outside_the_actuator_limits() -> None:
    """Direct MRAC adds Omega to the input itself: the sum is clamped."""
    gains = default_adaptive_gains(GRUB_PHI, "grub").model_copy(update={"gamma": ((200.0,) * 6,)})
    ctl = grub_mrac("mrac-direct", gains=gains)
    run(ctl, grub_sim(3.0), lambda t: np.deg2rad(60.0 if (t // 2) % 2 == 0 else -60.0), 8.0)
