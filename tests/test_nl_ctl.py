"""NL-CTL: nonlinear MPC by Gauss-Newton SQP over the true model (thesis Sec 3.4.3)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

import plant
from console.loop.core import control_ticks
from controllers.condensed import Plan
from controllers.discretization import AffineModel
from controllers.gains import ImpedanceMPCWeights, PressureMPCWeights, default_weights
from controllers.mpc import ControlOutput
from controllers.nl_ctl import NonlinearMPC, ltv_prediction_matrix
from controllers.qp import QPSolution
from controllers.registry import CONTROLLER_NAMES, make_controller
from plant import Command
from plant.simulator import SimulatedPlant

BAXTER_3 = ("right_s0", "right_s1", "right_e0")


@pytest.fixture(scope="module")
def baxter3() -> plant.ArmModel:
    return plant.load_model("baxter", joints=BAXTER_3)


@pytest.fixture(scope="module")
def grub() -> plant.ArmModel:
    return plant.load_model("grub")


def test_ltv_prediction_matrix_matches_a_simulation_of_the_time_varying_model() -> None:
    rng = np.random.default_rng(0)
    t, nx, nu = 7, 4, 2
    a = np.eye(nx) + 0.2 * rng.normal(size=(t, nx, nx))
    b = rng.normal(size=(t, nx, nu))
    u = rng.normal(size=(t, nu))
    g = ltv_prediction_matrix(a, b)
    x, xs = np.zeros(nx), []
    for k in range(t):  # from x0 = 0 with w = 0 only the input response remains
        x = a[k] @ x + b[k] @ u[k]
        xs.append(x)
    assert np.allclose(g.reshape(t * nx, t * nu) @ u.ravel(), np.ravel(xs), rtol=1e-12, atol=1e-12)
    assert np.all(g[0, :, 1:] == 0.0)  # causal: x_1 does not depend on u_1..


def test_linearization_passes_through_the_rollout_and_matches_its_sensitivity(grub: plant.ArmModel) -> None:
    ctl = NonlinearMPC(grub, 0.01, 4)
    x0 = np.array([0.5, 0.4, 50.0, 20.0])
    u_full = np.array([[60.0, 10.0], [70.0, 5.0], [80.0, 0.0], [90.0, 0.0]])
    xs = ctl.rollout(x0, u_full)
    ltv = ctl.linearize(xs, u_full)
    assert np.allclose((ltv.A @ xs[:-1, :, None])[..., 0] + (ltv.B @ u_full[:, :, None])[..., 0] + ltv.w, xs[1:])
    # B_0 against a central difference of the one-step rollout.
    eps = 1e-3
    for i in range(2):
        du = np.zeros_like(u_full)
        du[0, i] = eps
        fd = (ctl.rollout(x0, u_full + du)[1] - ctl.rollout(x0, u_full - du)[1]) / (2 * eps)
        assert np.allclose(ltv.B[0, :, i], fd, rtol=1e-3, atol=1e-9)


def test_sqp_decreases_the_nonlinear_cost_monotonically_and_reaches_the_optimum(grub: plant.ArmModel) -> None:
    """A known-exact problem: the cost is the controller's own rollout of the
    Grub (gravity and ABA nonlinear in q); the converged plan must match
    L-BFGS-B with the bounds on the same cost, with the pressure bounds active."""
    horizon = 5
    weights = PressureMPCWeights(alpha=(1000.0,), beta=(0.01,), gamma=(1e-4,), p_target_kpa=(35.0,))
    ctl = NonlinearMPC(grub, 0.05, horizon, weights, max_iterations=30, tolerance=1e-9)
    x0, goal = np.array([1.0, 0.6, 35.0, 35.0]), np.array([-0.6])
    u_held = grub.rest_input()
    ctl.reset(u_held)
    trace = ctl.solve(x0, ctl.goal_state(goal), ctl.shifted_previous(), u_held)
    u = trace.u
    assert not trace.qp_failed and trace.converged
    assert trace.costs.size >= 3  # a nonlinear problem: more than one Gauss-Newton step
    assert np.all(np.diff(trace.costs) <= 0.0)
    assert trace.costs[-1] < 0.7 * trace.costs[0]
    assert np.any(u == grub.u_max) and np.any(u == grub.u_min)  # the bounds bind

    def cost(v: np.ndarray) -> float:
        return ctl.cost(x0, goal, v, u_held)

    bounds = [(grub.params.p_min_kpa, grub.params.p_max_kpa)] * (2 * horizon)
    opts = {"ftol": 1e-15, "gtol": 1e-10, "maxiter": 20000}
    refs = [
        scipy.optimize.minimize(cost, start, method="L-BFGS-B", bounds=bounds, options=opts)
        for start in (np.full(2 * horizon, 35.0), u.ravel())
    ]
    best = min(r.fun for r in refs)
    assert cost(u) == pytest.approx(trace.costs[-1], rel=1e-12)
    assert cost(u) <= best * (1 + 1e-5)
    assert np.allclose(u.ravel(), refs[0].x, atol=0.5)  # kPa


def test_the_line_search_keeps_the_descent_when_the_model_is_wrong(grub: plant.ArmModel) -> None:
    """With a QP model whose input gain is 3x too weak the full steps overshoot;
    the line search must cut them back so that J still falls at every iterate."""
    weights = PressureMPCWeights(alpha=(100.0,), beta=(0.001,), gamma=(0.0,), p_target_kpa=(35.0,))
    ctl = NonlinearMPC(grub, 0.02, 10, weights, max_iterations=8, tolerance=1e-9)
    exact = ctl.linearize

    def weak_inputs(xs, u_full):
        ltv = exact(xs, u_full)
        b = ltv.B / 3.0
        w = xs[1:] - (ltv.A @ xs[:-1, :, None])[..., 0] - (b @ u_full[:, :, None])[..., 0]
        return AffineModel(ltv.A, b, w)

    ctl.linearize = weak_inputs
    u_held = grub.rest_input()
    result = ctl.solve(np.array([0.0, 0.1, 35.0, 35.0]), ctl.goal_state(np.array([-0.1])), ctl.shifted_previous(), u_held)
    assert np.any(result.steps < 1.0)  # the line search had to act
    assert np.all(np.diff(result.costs) < 0.0)
    assert result.costs[-1] < 0.8 * result.costs[0]


def test_zero_error_gives_zero_correction(baxter3: plant.ArmModel) -> None:
    ctl = NonlinearMPC(baxter3, 1 / 300, 30)
    ctl.reset(baxter3.rest_input())
    out = ctl.step(baxter3.rest_state(), np.zeros(3))
    assert isinstance(out, ControlOutput) and isinstance(out.plan, Plan)
    assert np.allclose(out.u, baxter3.rest_input(), atol=1e-12)
    assert np.allclose(out.plan.u, 0.0, atol=1e-12)
    assert ctl.last_result.costs[-1] == pytest.approx(0.0, abs=1e-20)


def test_closed_loop_baxter_three_joints_reaches_a_20_deg_step(baxter3: plant.ArmModel) -> None:
    """The thesis's simulation setting: 300 Hz, T_c = 30, Table 3.1's weights."""
    rate = 300.0
    ctl = NonlinearMPC(baxter3, 1 / rate, 30)
    sim = SimulatedPlant.create("baxter", joints=BAXTER_3)
    goal = np.deg2rad(np.full(3, 20.0))
    q = []
    for tick in control_ticks(sim, ctl, lambda t: goal, int(1.2 * rate), rate):
        u = tick.output.u
        assert np.all(u >= baxter3.u_min) and np.all(u <= baxter3.u_max)
        q.append(tick.measurement.q_rad)
    q_deg = np.rad2deg(np.array(q))
    assert ctl.failures == 0
    assert np.all(np.abs(q_deg[-1] - 20.0) < 1.0)  # within 5% of the step
    assert np.all(q_deg.max(axis=0) < 21.0)  # overshoot under 5%
    assert np.all(q_deg[int(0.6 * rate)] > 10.0)  # and not creeping


def test_bounds_hold_under_hostile_goals_and_bad_measurements(baxter3: plant.ArmModel, grub: plant.ArmModel) -> None:
    for model, rate, horizon in ((baxter3, 300.0, 30), (grub, 100.0, 20)):
        ctl = NonlinearMPC(model, 1 / rate, horizon)
        sim = SimulatedPlant(model)
        ctl.reset(sim.u)
        n = model.n_joints
        goals = [np.full(n, 100.0), np.full(n, -100.0), np.full(n, 1e6), np.full(n, np.nan)]
        for k in range(40):
            sim.advance_to(k / rate)
            x = sim.read().x
            if k == 25:
                x = np.full_like(x, np.inf)
            out = ctl.step(x, goals[(k // 10) % len(goals)])
            assert np.all(np.isfinite(out.u))
            assert np.all(out.u >= model.u_min) and np.all(out.u <= model.u_max)
            assert np.all(out.plan.u >= model.u_min) and np.all(out.plan.u <= model.u_max)
            assert sim.write(Command(out.u)).faults == plant.Fault.NONE  # never clamped by the plant
            assert out.plan.fallback.all() == (k == 25 or k >= 30)
        assert ctl.failures == 11  # the NaN goals (10 ticks) and the infinite state, nothing else


class _FailingSolver:
    name = "failing"

    def solve(self, h, f, lb, ub, x_warm) -> QPSolution:
        return QPSolution(np.full(h.shape[0], np.nan), False, "forced failure", 0, 0.0)


def test_a_failed_qp_falls_back_to_the_shifted_previous_plan(baxter3: plant.ArmModel) -> None:
    eager = ImpedanceMPCWeights(alpha=(100.0,) * 3, beta=(0.0,) * 3, gamma=(1e-3,) * 3)
    ctl = NonlinearMPC(baxter3, 1 / 300, 10, eager)
    ctl.reset(baxter3.rest_input())
    first = ctl.step(baxter3.rest_state(), np.full(3, 2.0))  # beyond joint 2's limit: the solver runs
    assert not first.plan.unconstrained.any() and not first.plan.fallback.any()
    expected = np.concatenate([first.plan.u[0, 1:], first.plan.u[0, -1:]])
    ctl._solver = _FailingSolver()
    out = ctl.step(baxter3.rest_state(), np.full(3, 2.0))
    assert out.plan.fallback.all() and ctl.failures == 1
    assert np.array_equal(out.plan.u[0], expected)
    assert np.array_equal(out.u, expected[0])


def test_uncontrolled_joints_keep_their_input(baxter3: plant.ArmModel) -> None:
    held = np.array([0.1, -0.3, 0.2])
    ctl = NonlinearMPC(baxter3, 1 / 300, 10, default_weights(baxter3, (0, 2)), joints=(0, 2))
    ctl.reset(held)
    x = np.concatenate([np.zeros(3), held])
    out = ctl.step(x, np.deg2rad([20.0, 0.0, -20.0]))
    assert out.u[1] == held[1]
    assert out.u[0] > held[0] and out.u[2] < held[2]
    assert out.plan.u.shape == (1, 10, 2)


def test_weights_are_checked(baxter3: plant.ArmModel) -> None:
    ctl = NonlinearMPC(baxter3, 1 / 300, 10)
    with pytest.raises(TypeError):
        ctl.set_weights(PressureMPCWeights(alpha=(1.0,) * 3, beta=(1.0,) * 3, gamma=(0.0,) * 3, p_target_kpa=(0.0,) * 3))
    with pytest.raises(ValueError):
        ctl.set_weights(ImpedanceMPCWeights(alpha=(1.0,), beta=(0.0,), gamma=(1.0,)))


def test_registry_builds_nl_ctl(baxter3: plant.ArmModel) -> None:
    assert "nl-ctl" in CONTROLLER_NAMES
    ctl = make_controller("nl-ctl", baxter3, 1 / 300, 30, joints=(0, 1, 2), options={"max_iterations": 3})
    assert isinstance(ctl, NonlinearMPC)
    assert ctl.max_iterations == 3 and ctl.horizon == 30 and ctl.joints == (0, 1, 2)
    with pytest.raises(ValueError, match="nl-ctl options"):
        make_controller("nl-ctl", baxter3, 1 / 300, 30, options={"ki_1_s": 1.0})
