"""TS, FS and CT linearizations (Eq 3.18-3.38) and their discretization."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import plant
from controllers import linearization as lin
from controllers.discretization import c2d, expm
from plant.integrators import rk4_step
from plant.pneumatic import PneumaticArm

DT_S = 1.0 / 300.0


def moving_state(model: plant.ArmModel, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A state in motion, away from rest, and an input that is not the rest input."""
    rng = np.random.default_rng(seed)
    n = model.n_joints
    q = rng.uniform(-0.6, 0.6, n)
    qd = rng.normal(0.0, 0.8, n)
    if isinstance(model, PneumaticArm):
        x = np.concatenate([qd, q, rng.uniform(10, 120, 2 * n)])
        u = rng.uniform(10, 120, 2 * n)
    else:
        x, u = np.concatenate([qd, q]), q + rng.normal(0, 0.3, n)
    return x, u


def simulate(model: plant.ArmModel, x0: np.ndarray, u: np.ndarray, duration_s: float, substeps: int = 40) -> np.ndarray:
    x = x0.copy()
    for _ in range(substeps):
        x = rk4_step(model.xdot, x, u, duration_s / substeps)
    return x


# -- the matrix exponential and c2d ------------------------------------------------


def test_expm_matches_scipy_on_stacks_of_stiff_and_mild_matrices() -> None:
    rng = np.random.default_rng(0)
    for scale in (0.01, 1.0, 30.0):
        stack = rng.normal(size=(5, 6, 6)) * scale
        ours = expm(stack)
        for k in range(5):
            ref = scipy.linalg.expm(stack[k])
            assert np.abs(ours[k] - ref).max() <= 1e-10 * max(1.0, np.abs(ref).max())


def test_c2d_of_an_affine_model_is_exact() -> None:
    """Discrete steps of the c2d model equal the exact solution of the ODE."""
    a = np.array([[0.0, 1.0], [-50.0, -1.0]])
    b = np.array([[0.0], [50.0]])
    c = np.array([0.5, -9.81])
    x0, u = np.array([0.2, 0.1]), np.array([0.3])
    disc = c2d(a, b, c, 0.01)
    x = x0
    for _ in range(10):
        x = disc.step(x, u)

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return a @ x + b @ u + c

    ref = x0
    for _ in range(10000):
        ref = rk4_step(f, ref, u, 1e-5)
    assert np.allclose(x, ref, atol=1e-10)


# -- the three methods ----------------------------------------------------------------


@pytest.mark.parametrize("name", plant.PLANT_NAMES)
def test_each_linearization_is_exact_at_the_current_state(name: str) -> None:
    """All three reproduce f(x0, u0) at (x0, u0): xdot = A x0 + B u0 + c."""
    model = plant.load_model(name, payload_kg=1.0)
    x0, u0 = moving_state(model, 1)
    f0 = model.xdot(x0, u0)
    for linear in (lin.taylor_series(model, x0, u0), lin.fixed_state(model, x0)):
        assert np.allclose(linear.A @ x0 + linear.B @ u0 + linear.c, f0, atol=1e-9)
    # CT is defined on the discrete model: each joint predicts the next step
    # exactly as the full FS model does (that is what d is for, Eq 3.27).
    fs = lin.discretize(lin.fixed_state(model, x0), DT_S)
    ct = lin.coupling_torque(model, x0, u0, DT_S)
    states, inputs = lin.joint_indices(model)
    assert np.allclose(ct.step(x0[states], u0[inputs]), fs.step(x0, u0)[states], atol=1e-12)


@pytest.mark.parametrize("name", plant.PLANT_NAMES)
def test_one_step_predictions_match_the_nonlinear_model_to_first_order(name: str) -> None:
    """Each discrete model's one-step prediction error shrinks like dt^2 (it is
    exact in xdot at the current state); a model wrong to first order would only
    shrink like dt."""
    model = plant.load_model(name)
    x0, u0 = moving_state(model, 2)
    states, inputs = lin.joint_indices(model)
    for dt in (2e-3, 2.5e-4):
        truth = simulate(model, x0, u0, dt)
        ts = lin.discretize(lin.taylor_series(model, x0, u0), dt).step(x0, u0)
        fs = lin.discretize(lin.fixed_state(model, x0), dt).step(x0, u0)
        ct = lin.coupling_torque(model, x0, u0, dt).step(x0[states], u0[inputs])
        scale = np.abs(truth - x0).max()
        errors = [np.abs(ts - truth).max(), np.abs(fs - truth).max(), np.abs(ct - truth[states]).max()]
        if dt == 2e-3:
            coarse = errors
    fine = errors
    for e_coarse, e_fine in zip(coarse, fine):
        assert e_fine < 0.1 * scale
        assert e_coarse / max(e_fine, 1e-15) > 16.0  # dt^2 gives 64, dt gives 8


@pytest.mark.parametrize("name", ["grub", "king-louie", "baxter"])
def test_taylor_series_is_the_best_local_model_for_small_input_changes(name: str) -> None:
    """TS captures df/du exactly; a small input change is predicted to second order."""
    model = plant.load_model(name)
    x0, u0 = moving_state(model, 3)
    du = 1e-3 * (model.u_max - model.u_min) / 10
    ts = lin.taylor_series(model, x0, u0)
    assert np.allclose(ts.A @ x0 + ts.B @ (u0 + du) + ts.c, model.xdot(x0, u0 + du), atol=1e-9)


def test_coupling_torque_equals_fixed_state_for_one_joint() -> None:
    """The thesis: for one DoF, CT and FS coincide (the Grub, Sec 4.1.1)."""
    grub = plant.load_model("grub", payload_kg=1.0)
    for seed in range(4):
        x0, u0 = moving_state(grub, seed)
        fs = lin.discretize(lin.fixed_state(grub, x0), DT_S)
        ct = lin.coupling_torque(grub, x0, u0, DT_S)
        assert np.allclose(ct.A[0], fs.A, atol=1e-13)
        assert np.allclose(ct.B[0], fs.B, atol=1e-13)
        # FS keeps gravity as its affine term; CT's disturbance is that same term
        # (no other joints to couple to), so the predictions agree for any input.
        u = np.array([100.0, 5.0])
        assert np.allclose(ct.step(x0, u)[0], fs.step(x0, u), atol=1e-10)


@pytest.mark.parametrize("name", ["king-louie", "baxter"])
def test_coupling_torque_holds_the_coupling_fixed_over_the_horizon(name: str) -> None:
    """Over a horizon CT drifts from FS only through the coupling it holds
    fixed: with every other joint pinned (no coupling motion), an input step on
    one joint gives the same prediction in CT and FS for that joint at the
    first step, and the gap grows with the horizon."""
    model = plant.load_model(name)
    x0, u0 = moving_state(model, 4)
    states, inputs = lin.joint_indices(model)
    fs = lin.discretize(lin.fixed_state(model, x0), DT_S)
    ct = lin.coupling_torque(model, x0, u0, DT_S)
    u = u0.copy()
    u[inputs[1]] += 0.05 * (model.u_max[inputs[1]] - model.u_min[inputs[1]])
    x_fs, x_ct = x0.copy(), x0[states].copy()
    gaps = []
    for _ in range(20):
        x_fs, x_ct = fs.step(x_fs, u), ct.step(x_ct, u[inputs])
        gaps.append(np.abs(x_ct[1] - x_fs[states[1]]).max())
    travel = np.abs(x_fs[states[1]] - x0[states[1]]).max()
    assert gaps[0] < 0.05 * travel
    assert gaps[-1] > gaps[0]


def test_joint_indices_follow_the_thesis_state_order() -> None:
    kl = plant.load_model("king-louie")
    states, inputs = lin.joint_indices(kl)
    assert states[1].tolist() == [1, 5, 9, 13]  # qd_2, q_2, p+_2, p-_2 (Eq 3.31: j = i + n, ...)
    assert inputs[1].tolist() == [1, 5]
    bax = plant.load_model("baxter")
    states, inputs = lin.joint_indices(bax)
    assert states[6].tolist() == [6, 13] and inputs[6].tolist() == [6]
