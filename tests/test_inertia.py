"""The mass-matrix scale of the models and the online inertia estimators (thesis Sec 4.1, Eq 4.1-4.7)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import scipy.optimize

import plant
from controllers.inertia import (
    EstimatingMPC,
    LeastSquares,
    MovingHorizon,
    RecursiveLeastSquares,
    inertia_regression,
)
from controllers.mpc import LinearizedMPC
from plant import Command
from plant.integrators import rk4_step
from plant.simulator import SimConfig, SimulatedPlant

THREE_LB = 3 * plant.LB_KG
NOMINAL_I = 0.047  # the bare Grub's link about its joint (thesis Sec 4.1.1)
RATE_HZ = 100.0  # the thesis's simulation rate


def random_states(model: plant.ArmModel, seed: int, count: int = 5):
    rng = np.random.default_rng(seed)
    n = model.n_joints
    for _ in range(count):
        yield rng.uniform(-1.0, 1.0, n), rng.uniform(-2.0, 2.0, n), rng.uniform(-3.0, 3.0, n)


# -- the mass-matrix scale ---------------------------------------------------------


@pytest.mark.parametrize("scale", [0.3, 4.0])
def test_scale_multiplies_m_and_c_divides_minv_and_keeps_gravity(scale: float) -> None:
    model = plant.load_model("king-louie")
    scaled = model.with_mass_matrix_scale(scale)
    for q, qd, _ in random_states(model, 1):
        assert np.allclose(scaled.mass_matrix(q), scale * model.mass_matrix(q), rtol=1e-12)
        assert np.allclose(scaled.coriolis_matrix(q, qd), scale * model.coriolis_matrix(q, qd), rtol=1e-12)
        assert np.allclose(scaled.body.mass_matrix_inverse(q), np.linalg.inv(scaled.mass_matrix(q)), rtol=1e-9)
        assert np.array_equal(scaled.gravity(q), model.gravity(q))
        assert scaled.body.kinetic_energy(q, qd) == pytest.approx(0.5 * qd @ scaled.mass_matrix(q) @ qd, rel=1e-12)
    assert model.body.mass_matrix_scale == 1.0  # with_mass_matrix_scale made a copy


@pytest.mark.parametrize("name", ["grub", "king-louie"])
def test_forward_dynamics_solves_the_scaled_equation_of_motion(name: str) -> None:
    """qdd = (sM)^-1 (tau - sC qd - G): the inertia changes, gravity does not."""
    model = plant.load_model(name, payload_kg=THREE_LB)
    s = 0.2
    body = model.with_mass_matrix_scale(s).body
    reference = model.body
    for q, qd, tau in random_states(model, 2):
        m, c, g = reference.mass_matrix(q), reference.coriolis_matrix(q, qd), reference.gravity(q)
        expected = np.linalg.solve(s * m, tau - s * c @ qd - g)
        assert np.allclose(body.forward_dynamics(q, qd, tau), expected, rtol=1e-9, atol=1e-9)


def central_difference(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d f / d x, column by column."""
    return np.column_stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(x.size)])


def test_forward_dynamics_derivatives_with_scale_match_central_differences() -> None:
    model = plant.load_model("king-louie", payload_kg=THREE_LB)
    body = model.with_mass_matrix_scale(0.3).body
    for q, qd, tau in random_states(model, 3, count=3):
        ddq_dq, ddq_dqd, ddq_dtau = body.forward_dynamics_derivatives(q, qd, tau)
        fd_q = central_difference(lambda v: body.forward_dynamics(v, qd, tau), q)
        fd_qd = central_difference(lambda v: body.forward_dynamics(q, v, tau), qd)
        fd_tau = central_difference(lambda v: body.forward_dynamics(q, qd, v), tau)
        assert np.allclose(ddq_dq, fd_q, rtol=1e-5, atol=1e-4)
        assert np.allclose(ddq_dqd, fd_qd, rtol=1e-5, atol=1e-4)
        assert np.allclose(ddq_dtau, fd_tau, rtol=1e-5, atol=1e-4)
    # the gravity term M^-1 (1 - 1/s) dG/dq of d qdd/dq matters: without it the check fails
    q, qd, tau = next(random_states(model, 3))
    unscaled_minv = body.mass_matrix_inverse(q) * body.mass_matrix_scale
    gravity_term = unscaled_minv @ ((1 - 1 / body.mass_matrix_scale) * body.gravity_derivative(q))
    without = body.forward_dynamics_derivatives(q, qd, tau)[0] - gravity_term
    assert not np.allclose(without, central_difference(lambda v: body.forward_dynamics(v, qd, tau), q), atol=1e-2)


def test_scale_one_gives_exactly_what_pinocchio_gives() -> None:
    """s = 1 (the default, or set back) changes no number anywhere."""
    body = plant.load_model("king-louie").body
    body.set_mass_matrix_scale(0.5)
    body.set_mass_matrix_scale(1.0)
    model, data = body.model, body.model.createData()
    for q, qd, tau in random_states(plant.load_model("king-louie"), 4, count=2):
        assert np.array_equal(body.mass_matrix(q), pin.crba(model, data, q))
        assert np.array_equal(body.coriolis_matrix(q, qd), pin.computeCoriolisMatrix(model, data, q, qd))
        assert np.array_equal(body.mass_matrix_inverse(q), pin.computeMinverse(model, data, q))
        assert body.kinetic_energy(q, qd) == pin.computeKineticEnergy(model, data, q, qd)
        assert np.array_equal(body.forward_dynamics(q, qd, tau), pin.aba(model, data, q, qd, tau))
        ours = body.forward_dynamics_derivatives(q, qd, tau)
        theirs = pin.computeABADerivatives(model, data, q, qd, tau)
        assert all(np.array_equal(a, b) for a, b in zip(ours, theirs))


def test_scale_survives_copies_payloads_and_link_scaling() -> None:
    model = plant.load_model("grub").with_mass_matrix_scale(0.25)
    unscaled = plant.load_model("grub", payload_kg=THREE_LB).perturbed(mass_scale=1.5)
    loaded = model.with_payload(THREE_LB).perturbed(mass_scale=1.5).copy()
    assert loaded.body.mass_matrix_scale == 0.25
    q = np.array([0.4])
    assert loaded.mass_matrix(q) == pytest.approx(0.25 * unscaled.mass_matrix(q), rel=1e-12)
    assert loaded.gravity(q) == pytest.approx(unscaled.gravity(q), rel=1e-12)


def test_with_joint_inertia_sets_the_grubs_m_and_keeps_its_gravity() -> None:
    """Table 4.1's 0.01 kg m^2, below the bare link's 0.047, with the link's gravity."""
    grub = plant.load_model("grub", payload_kg=THREE_LB)
    light = grub.with_joint_inertia(0.01)
    for q in (np.array([-0.7]), np.zeros(1), np.array([1.1])):
        assert light.mass_matrix(q)[0, 0] == pytest.approx(0.01, rel=1e-12)
        assert np.array_equal(light.gravity(q), grub.gravity(q))
    assert light.with_joint_inertia(1.0).mass_matrix(np.zeros(1))[0, 0] == pytest.approx(1.0, rel=1e-12)
    assert grub.mass_matrix(np.zeros(1))[0, 0] == pytest.approx(0.089, abs=5e-4)  # untouched


def test_scaled_model_conserves_its_mechanical_energy() -> None:
    """Without damping and with the pressures held, s T + V is conserved by xdot."""
    model = plant.load_model("grub", payload_kg=THREE_LB).with_params(damping_nms_rad=0.0)
    model = model.with_joint_inertia(0.01)
    u = np.array([70.0, 20.0])
    x = np.array([0.0, 0.0, 70.0, 20.0])  # pressures at their steady state: constant torque
    e0 = model.mechanical_energy(x, u)
    for _ in range(500):
        x = rk4_step(model.xdot, x, u, 1e-4)
    assert abs(x[1]) > 0.1  # it moved
    assert model.mechanical_energy(x, u) == pytest.approx(e0, abs=1e-6 * abs(e0) + 1e-9)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_scales_and_inertias_are_refused(bad: float) -> None:
    grub = plant.load_model("grub")
    with pytest.raises(ValueError, match="scale"):
        grub.body.set_mass_matrix_scale(bad)
    with pytest.raises(ValueError, match="inertia"):
        grub.with_joint_inertia(bad)
    assert grub.body.mass_matrix_scale == 1.0


def test_joint_inertia_of_a_multi_joint_model_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="1-DoF.*4 joints"):
        plant.load_model("king-louie").with_joint_inertia(0.01)


# -- the estimators ----------------------------------------------------------------


ESTIMATORS = {
    "LS": lambda **kw: LeastSquares(NOMINAL_I, **kw),
    "RLS": lambda **kw: RecursiveLeastSquares(NOMINAL_I, **kw),
    "MHE": lambda **kw: MovingHorizon(NOMINAL_I, **kw),
}


def excitation_samples(qd_noise_std_rad_s: float = 0.0, duration_s: float = 5.0, seed: int = 1):
    """(qdd, rhs) pairs at 100 Hz from the simulated Grub with 3 lb at its CoM
    driven by antagonistic pressures sweeping 0.3-1.8 Hz, and its true M."""
    sim = SimulatedPlant.create("grub", THREE_LB, SimConfig(qd_noise_std_rad_s=qd_noise_std_rad_s), seed=seed)
    truth = sim.true_model
    samples, previous = [], None
    for k in range(int(duration_s * RATE_HZ)):
        t = k / RATE_HZ
        x = sim.read().x
        rhs = inertia_regression(truth, x)
        if previous is not None:
            samples.append(((x[0] - previous[0]) * RATE_HZ, 0.5 * (rhs + previous[1])))
        previous = (x[0], rhs)
        swing = 40.0 * np.sin(2 * np.pi * (0.3 + 0.3 * t) * t)
        sim.write(Command(np.array([60.0 + swing, 60.0 - swing])))
        sim.advance(1.0 / RATE_HZ)
    return np.array(samples), float(truth.mass_matrix(np.zeros(1))[0, 0])


@pytest.fixture(scope="module")
def clean_samples():
    return excitation_samples()


@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimator_converges_to_the_true_inertia_of_the_loaded_grub(name: str, clean_samples) -> None:
    samples, true_i = clean_samples
    assert true_i == pytest.approx(0.089, abs=5e-4)  # thesis Sec 4.1.1
    estimator = ESTIMATORS[name]()
    trace = np.array([estimator.update(qdd, rhs) for qdd, rhs in samples])
    assert estimator.estimate == pytest.approx(true_i, rel=0.02)
    assert np.all(np.abs(trace[-100:] - true_i) < 0.02 * true_i)  # and stays there


def test_least_squares_is_eq_4_2_over_all_data(clean_samples) -> None:
    samples, _ = clean_samples
    ls = LeastSquares(NOMINAL_I)
    for qdd, rhs in samples[:137]:
        ls.update(qdd, rhs)
    qdd, rhs = samples[:137, 0], samples[:137, 1]
    assert ls.estimate == pytest.approx(float(qdd @ rhs / (qdd @ qdd)), rel=1e-12)


def test_rls_is_eq_4_4_to_4_7(clean_samples) -> None:
    samples, _ = clean_samples
    lam, rho, inertia = 0.98, 0.5, NOMINAL_I
    rls = RecursiveLeastSquares(inertia, forgetting=lam, rho0=rho)
    for qdd, rhs in samples[40:90]:
        delta = rhs - qdd * inertia  # Eq 4.4
        eps = rho * qdd / (lam + qdd**2 * rho)  # Eq 4.5
        rho = rho * (1 - eps * qdd) / lam  # Eq 4.6
        inertia = inertia + delta * eps  # Eq 4.7
        assert rls.update(qdd, rhs) == pytest.approx(inertia, rel=1e-10)
        assert rls.covariance == pytest.approx(rho, rel=1e-10)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimator_stays_bounded_on_noisy_and_hostile_data(name: str) -> None:
    samples, _ = excitation_samples(qd_noise_std_rad_s=np.deg2rad(0.5), duration_s=3.0)
    rng = np.random.default_rng(5)
    hostile = np.column_stack([rng.normal(0, 1e-3, 300), rng.normal(0, 1e3, 300)])  # tiny qdd, huge rhs
    for data in (samples, hostile):
        estimator = ESTIMATORS[name](i_max=0.5)
        trace = np.array([estimator.update(qdd, rhs) for qdd, rhs in data])
        assert np.all(np.isfinite(trace))
        assert np.all((trace > 0.0) & (trace <= 0.5))


@pytest.mark.parametrize("name", ESTIMATORS)
def test_nan_and_inf_samples_are_ignored(name: str, clean_samples) -> None:
    samples, _ = clean_samples
    clean, broken = ESTIMATORS[name](), ESTIMATORS[name]()
    for k, (qdd, rhs) in enumerate(samples[:200]):
        if k % 17 == 5:
            before = broken.estimate
            for bad in ((np.nan, rhs), (qdd, np.inf), (-np.inf, np.nan), (1e200, 1e200), (1e200, 1.0)):
                assert broken.update(*bad) == before
        assert broken.update(qdd, rhs) == clean.update(qdd, rhs)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_reset_starts_again_from_the_initial_value(name: str, clean_samples) -> None:
    samples, _ = clean_samples
    estimator, fresh = ESTIMATORS[name](), ESTIMATORS[name]()
    for qdd, rhs in samples[:150]:
        estimator.update(qdd, rhs)
    estimator.reset()
    assert estimator.estimate == NOMINAL_I
    for qdd, rhs in samples[150:260]:
        assert estimator.update(qdd, rhs) == fresh.update(qdd, rhs)
    estimator.reset(0.2)
    assert estimator.estimate == 0.2


def mhe_cost(i: float, qdd: np.ndarray, rhs: np.ndarray, i_prev: float, alpha: float, beta: float) -> float:
    """Eq 4.3 written out."""
    return float(np.sum(alpha * (i * qdd - rhs) ** 2 + beta * (i - i_prev) ** 2))


@pytest.mark.parametrize("true_i, i_max, active", [(0.09, 1.0, None), (0.8, 0.3, "upper"), (-0.2, 1.0, "lower")])
def test_mhe_closed_form_is_the_minimizer_of_eq_4_3(true_i: float, i_max: float, active: str | None) -> None:
    rng = np.random.default_rng(6)
    horizon, alpha, beta = 25, 2.0, 3.0
    qdd = rng.normal(0, 5, 60)
    rhs = true_i * qdd + rng.normal(0, 0.2, 60)
    mhe = MovingHorizon(0.05, horizon=horizon, alpha=alpha, beta=beta, i_max=i_max)
    for k in range(60):
        i_prev = mhe.estimate
        mhe.update(qdd[k], rhs[k])
        window = slice(max(0, k + 1 - horizon), k + 1)
        ref = scipy.optimize.minimize_scalar(
            mhe_cost, bounds=(mhe.i_min, i_max), method="bounded",
            args=(qdd[window], rhs[window], i_prev, alpha, beta), options={"xatol": 1e-12},
        )
        assert mhe.estimate == pytest.approx(ref.x, abs=1e-7)
    expected_at = {"upper": i_max, "lower": mhe.i_min, None: None}[active]
    if expected_at is not None:
        assert mhe.estimate == pytest.approx(expected_at)
    else:
        assert mhe.i_min < mhe.estimate < i_max


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: RecursiveLeastSquares(0.047, forgetting=0.0), "forgetting"),
        (lambda: RecursiveLeastSquares(0.047, rho0=-1.0), "rho0"),
        (lambda: MovingHorizon(0.047, horizon=0), "horizon"),
        (lambda: MovingHorizon(0.047, beta=float("nan")), "beta"),
        (lambda: LeastSquares(float("nan")), "initial"),
        (lambda: LeastSquares(0.047, i_max=0.0), "i_max"),
    ],
)
def test_bad_estimator_settings_are_refused(make, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()


def test_regression_needs_a_one_dof_pneumatic_model() -> None:
    with pytest.raises(ValueError, match="1-DoF pneumatic"):
        inertia_regression(plant.load_model("king-louie"), np.zeros(16))
    with pytest.raises(ValueError, match="1-DoF pneumatic"):
        EstimatingMPC(LinearizedMPC(plant.load_model("baxter", joints=("right_e0",)), "ct", 0.01, 5),
                      RecursiveLeastSquares(0.047), 0.01)


# -- MPC with the estimate -------------------------------------------------------


def test_estimating_mpc_learns_the_payloads_inertia_in_closed_loop() -> None:
    """The thesis's simulation (Sec 4.1.1): CT-MPC at 100 Hz on the Grub with
    3 lb at the CoM that its model lacks, RLS from 0.047; the MPC's model
    carries the estimate as it is updated."""
    sim = SimulatedPlant.create("grub", THREE_LB)
    true_i = float(sim.true_model.mass_matrix(np.zeros(1))[0, 0])
    mpc = LinearizedMPC(plant.load_model("grub"), "ct", 1.0 / RATE_HZ, 30)
    # Eq 4.1 with the true gravity, as the thesis's estimates settling at the true 0.089 imply.
    ctl = EstimatingMPC(mpc, RecursiveLeastSquares(NOMINAL_I), 1.0 / RATE_HZ, regression_model=sim.true_model)
    ctl.reset(sim.u)
    first_step_s = 0.5
    times = np.arange(int(5.0 * RATE_HZ)) / RATE_HZ
    goals = np.deg2rad(np.select([times < first_step_s, times < 2.5, times < 4.0], [0.0, 30.0, -20.0], 10.0))
    estimates, inputs = [], []
    for goal in goals:
        out = ctl.step(sim.read().x, np.array([goal]))
        sim.write(Command(out.u))
        sim.advance(1.0 / RATE_HZ)
        estimates.append(ctl.estimate_kg_m2)
        inputs.append(out.u)
        assert ctl.model.mass_matrix(np.zeros(1))[0, 0] == pytest.approx(ctl.estimate_kg_m2, rel=1e-12)
    estimates, inputs = np.array(estimates), np.array(inputs)
    assert np.all(estimates[times < first_step_s] == NOMINAL_I)  # nothing to learn at rest
    within = np.abs(estimates - true_i) < 0.05 * true_i
    assert within[times >= first_step_s + 1.0].all()  # within 5% a second after the first step, and stays
    assert np.all(inputs >= mpc.model.u_min) and np.all(inputs <= mpc.model.u_max)
    assert ctl.failures == 0

    ctl.reset(sim.u)
    assert ctl.estimate_kg_m2 == NOMINAL_I
    assert ctl.model.mass_matrix(np.zeros(1))[0, 0] == pytest.approx(NOMINAL_I, rel=1e-12)
