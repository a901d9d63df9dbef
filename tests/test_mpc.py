"""Condensed MPC, the QP backends and the TS/FS/CT-MPC controllers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

import plant
from controllers.condensed import CondensedMPC, QuadraticCost
from controllers.discretization import AffineModel
from controllers.gains import ImpedanceMPCWeights, PressureMPCWeights, default_weights
from controllers.mpc import LinearizedMPC
from controllers.qp import DaqpSolver, OsqpSolver, QPSolution, make_solver
from plant import Command
from plant.simulator import SimulatedPlant


def random_problem(seed: int, b: int = 2, nx: int = 4, nu: int = 2):
    rng = np.random.default_rng(seed)
    a = np.eye(nx)[None].repeat(b, 0) + 0.05 * rng.normal(size=(b, nx, nx))
    bm = 0.1 * rng.normal(size=(b, nx, nu))
    w = 0.01 * rng.normal(size=(b, nx))
    x0, x_ref, u_prev = rng.normal(size=(b, nx)), 3 * rng.normal(size=(b, nx)), 0.2 * rng.normal(size=(b, nu))
    cost = QuadraticCost(
        rng.uniform(0.5, 2, (b, nx)) * (np.arange(nx) % 2 == 1),  # weight on every other state, as on q
        rng.uniform(0.1, 1, (b, nu)),
        rng.uniform(0, 0.5, (b, nu)),
        rng.normal(size=(b, nu)),
    )
    bounds = -0.5 * np.ones((b, nu)), 0.5 * np.ones((b, nu))
    return AffineModel(a, bm, w), x0, x_ref, u_prev, cost, bounds


def reference_cost(model, x0, x_ref, u_prev, cost, i, u_flat, horizon, nu):
    """The MPC cost by simulation, written out term by term (Eq 3.39-3.40)."""
    u = u_flat.reshape(horizon, nu)
    x, prev, total = x0[i], u_prev[i], 0.0
    for k in range(horizon):
        x = model.A[i] @ x + model.B[i] @ u[k] + model.w[i]
        total += np.sum(cost.state_weight[i] * (x - x_ref[i]) ** 2)
        total += np.sum(cost.rate_weight[i] * (u[k] - prev) ** 2)
        total += np.sum(cost.target_weight[i] * (u[k] - cost.u_target[i]) ** 2)
        prev = u[k]
    return total


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_condensed_plan_minimizes_the_cost_written_out_by_simulation(backend: str) -> None:
    horizon, nu = 6, 2
    model, x0, x_ref, u_prev, cost, (lo, hi) = random_problem(1)
    plan = CondensedMPC(horizon, 4, nu, 2, backend).solve(model, x0, x_ref, u_prev, cost, lo, hi)
    assert not plan.unconstrained.any()  # the bounds bind: the solver was used
    for i in range(2):
        ref = scipy.optimize.minimize(
            lambda u: reference_cost(model, x0, x_ref, u_prev, cost, i, u, horizon, nu),
            np.zeros(horizon * nu), bounds=[(-0.5, 0.5)] * (horizon * nu), method="L-BFGS-B",
            options={"ftol": 1e-15, "gtol": 1e-11, "maxiter": 20000},
        )
        ours = reference_cost(model, x0, x_ref, u_prev, cost, i, plan.u[i].ravel(), horizon, nu)
        assert ours <= ref.fun + 1e-7
        assert np.allclose(plan.u[i].ravel(), ref.x, atol=1e-4)


def test_unconstrained_shortcut_gives_the_solvers_answer() -> None:
    horizon, nu = 5, 2
    model, x0, x_ref, u_prev, cost, _ = random_problem(2)
    wide = -1e6 * np.ones((2, nu)), 1e6 * np.ones((2, nu))
    plan = CondensedMPC(horizon, 4, nu, 2).solve(model, x0, 0.01 * x_ref, u_prev, cost, *wide)
    assert plan.unconstrained.all()
    for i in range(2):
        ref = scipy.optimize.minimize(
            lambda u: reference_cost(model, x0, 0.01 * x_ref, u_prev, cost, i, u, horizon, nu),
            np.zeros(horizon * nu), method="BFGS", options={"gtol": 1e-10},
        )
        assert np.allclose(plan.u[i].ravel(), ref.x, atol=1e-5)


def test_daqp_and_osqp_give_the_same_plans() -> None:
    for seed in range(5):
        model, x0, x_ref, u_prev, cost, (lo, hi) = random_problem(seed + 10, b=3)
        plans = [CondensedMPC(8, 4, 2, 3, backend).solve(model, x0, x_ref, u_prev, cost, lo, hi) for backend in ("daqp", "osqp")]
        assert plans[0].ok.all() and plans[1].ok.all()
        assert np.allclose(plans[0].u, plans[1].u, atol=1e-4)


def test_daqp_is_given_contiguous_arrays() -> None:
    """DAQP 0.11 silently returns wrong plans for non-C-contiguous arrays."""
    rng = np.random.default_rng(3)
    l = rng.normal(size=(12, 12))
    h_f = np.asfortranarray(l @ l.T + 12 * np.eye(12))
    big = np.zeros(24)
    big[::2] = rng.normal(size=12) * 30
    f_strided = big[::2]
    assert not h_f.flags.c_contiguous and not f_strided.flags.c_contiguous
    lb, ub = -np.ones(12), np.ones(12)
    ours = DaqpSolver(12).solve(h_f.T.T, f_strided, lb, ub, None)
    reference = OsqpSolver(12).solve(np.ascontiguousarray(h_f), np.ascontiguousarray(f_strided), lb, ub, None)
    assert ours.ok and reference.ok
    assert np.allclose(ours.x, reference.x, atol=1e-5)


def test_unknown_backend_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="gurobi.*daqp, osqp"):
        make_solver("gurobi", 3)


# -- the controllers -------------------------------------------------------------------


def without_stiffness_term(model: plant.ArmModel, joints) -> PressureMPCWeights | None:
    """The thesis's weights, with the stiffness term off for the pneumatic arms
    (see test_stiffness_term_trades_tracking_for_co_contraction)."""
    weights = default_weights(model, tuple(joints))
    if isinstance(weights, PressureMPCWeights):
        return weights.model_copy(update={"gamma": (0.0,) * len(joints)})
    return weights


def run_closed_loop(name: str, method: str, joints, goal_deg: float, duration_s: float, rate_hz: float, horizon: int,
                    weights=None):
    sim = SimulatedPlant.create(name)
    model = plant.load_model(name)
    ctl = LinearizedMPC(model, method, 1.0 / rate_hz, horizon, joints=joints, weights=weights)
    ctl.reset(sim.u)
    goal = np.zeros(model.n_joints)
    goal[list(joints)] = np.deg2rad(goal_deg)
    q, u = [], []
    for _ in range(int(duration_s * rate_hz)):
        m = sim.read()
        out = ctl.step(m.x, goal)
        sim.write(Command(out.u))
        sim.advance(1.0 / rate_hz)
        q.append(m.q_rad.copy())
        u.append(out.u.copy())
    return np.rad2deg(np.array(q)), np.array(u), ctl, sim


@pytest.mark.parametrize(
    "name, method, joints, duration_s",
    [
        ("grub", "ct", (0,), 3.0),
        ("grub", "ts", (0,), 3.0),
        ("king-louie", "ct", (1, 2, 3), 6.0),
        ("king-louie", "fs", (2, 3), 6.0),
        ("baxter", "ct", (2,), 3.0),
        ("baxter", "ts", (2,), 3.0),
    ],
)
def test_closed_loop_reaches_a_20_degree_step(name: str, method: str, joints, duration_s: float) -> None:
    weights = without_stiffness_term(plant.load_model(name), joints)
    q, u, ctl, sim = run_closed_loop(name, method, joints, 20.0, duration_s, 100.0, 20, weights)
    final = q[-20:, list(joints)]
    assert np.all(np.abs(final - 20.0) < 3.0), f"{name}/{method}: ended at {final[-1]}"
    assert np.all(u >= sim.info.u_min - 1e-9) and np.all(u <= sim.info.u_max + 1e-9)
    assert ctl.failures == 0


def test_stiffness_term_trades_tracking_for_co_contraction() -> None:
    """The thesis's gamma = 5e-5 (per kPa^2 here; the thesis states no unit)
    pulls both chambers towards p_target and so leaves a steady-state offset on
    the simulated Grub; without it the step is reached exactly."""
    model = plant.load_model("grub")
    finals = {}
    for label, weights in (("thesis", default_weights(model)), ("no stiffness term", without_stiffness_term(model, (0,)))):
        q, _, _, _ = run_closed_loop("grub", "ct", (0,), 20.0, 5.0, 300.0, 35, weights)
        finals[label] = q[-1, 0]
    assert abs(finals["no stiffness term"] - 20.0) < 0.3
    assert 5.0 < 20.0 - finals["thesis"] < 10.0


@pytest.mark.parametrize("name", plant.PLANT_NAMES)
@pytest.mark.parametrize("method", ["ct", "fs"])
def test_input_bounds_hold_under_hostile_goals(name: str, method: str) -> None:
    sim = SimulatedPlant.create(name)
    model = plant.load_model(name)
    ctl = LinearizedMPC(model, method, 0.01, 10)
    ctl.reset(sim.u)
    rng = np.random.default_rng(4)
    for k in range(60):
        goal = rng.choice([-1, 1], model.n_joints) * np.deg2rad(rng.choice([90.0, 720.0, 1e4]))
        out = ctl.step(sim.read().x, goal)
        assert np.all(out.u >= sim.info.u_min) and np.all(out.u <= sim.info.u_max)
        assert np.all(out.plan.u >= sim.info.u_min[ctl._input_idx][:, None, :] - 1e-12)
        sim.write(Command(out.u))
        sim.advance(0.01)
    assert np.all(np.isfinite(sim.read().q_rad))


class FailingSolver:
    """A QP backend that always fails, as a solver hitting its iteration limit would."""

    name = "failing"

    def solve(self, h, f, lb, ub, x_warm) -> QPSolution:
        return QPSolution(np.full(lb.size, np.nan), False, "iteration limit", 10000, 0.0)


def test_solver_failure_falls_back_to_the_shifted_previous_plan() -> None:
    model = plant.load_model("king-louie")
    eager = default_weights(model).model_copy(update={"beta": (0.001,) * 4})  # drive into the bounds
    ctl = LinearizedMPC(model, "ct", 0.01, 10, weights=eager)
    x = model.rest_state()
    goal = np.deg2rad([0.0, 120.0, 80.0, 0.0])
    first = ctl.step(x, goal)
    assert ctl.failures == 0
    ctl._mpc._solvers = [FailingSolver() for _ in ctl._mpc._solvers]
    second = ctl.step(x, goal)
    constrained = ~first.plan.unconstrained
    assert constrained.any()
    assert ctl.failures == int((~second.plan.unconstrained).sum())
    i = int(np.flatnonzero(constrained & second.plan.fallback)[0])
    assert np.allclose(second.plan.u[i, :-1], first.plan.u[i, 1:])  # shifted by one step
    assert np.all(np.isfinite(second.u))
    assert np.all(second.u >= model.u_min) and np.all(second.u <= model.u_max)


def test_weights_are_validated_with_clear_errors() -> None:
    with pytest.raises(ValueError, match="alpha"):
        ImpedanceMPCWeights(alpha=(1.0, float("nan")), beta=(0.1, 0.1), gamma=(1.0, 1.0))
    with pytest.raises(ValueError, match="gamma"):
        ImpedanceMPCWeights(alpha=(1.0,), beta=(0.1,), gamma=(-1.0,))
    with pytest.raises(ValueError, match="beta"):
        PressureMPCWeights(alpha=(1.0,), beta=(float("inf"),), gamma=(0.0,), p_target_kpa=(30.0,))
    with pytest.raises(ValueError, match="one value per joint"):
        ImpedanceMPCWeights(alpha=(1.0, 2.0), beta=(0.1,), gamma=(1.0, 1.0))
    model = plant.load_model("baxter")
    ctl = LinearizedMPC(model, "ct", 0.005, 20)
    with pytest.raises(TypeError, match="ImpedanceMPCWeights"):
        ctl.set_weights(default_weights(plant.load_model("grub")))
    with pytest.raises(ValueError, match="7"):
        ctl.set_weights(ImpedanceMPCWeights(alpha=(1.0,), beta=(0.1,), gamma=(1.0,)))


def test_default_weights_are_the_thesis_values() -> None:
    bax = default_weights(plant.load_model("baxter"))
    assert bax.alpha == (3.0, 10.0, 10.0, 5.0, 10.0, 5.0, 5.0)  # Table 3.1
    assert bax.gamma[1] == 700.0
    kl = default_weights(plant.load_model("king-louie"))
    assert kl.alpha == (10.0,) * 4 and kl.beta == (0.7,) * 4 and kl.gamma == (5e-5,) * 4  # Sec 3.4.2


def test_unknown_method_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="'xs'.*ts, fs, ct"):
        LinearizedMPC(plant.load_model("grub"), "xs", 0.01, 10)  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", range(4))
def test_riccati_shortcut_equals_the_condensed_minimizer_and_flags_the_bounds(seed: int) -> None:
    """The Riccati recursion gives -H^-1 f of the condensed QP, and says which
    problems it leaves to the solver (outside the bounds)."""
    from controllers.kernels import condense, lq_unconstrained

    horizon, nu = 7, 2
    model, x0, x_ref, u_prev, cost, _ = random_problem(seed + 20, b=3)
    terms = (model.A, model.B, model.w, x0, x_ref, u_prev, cost.state_weight, cost.rate_weight,
             cost.target_weight, cost.u_target, horizon)
    h, f = condense(*terms)
    reference = np.linalg.solve(h, -f[..., None])[..., 0]
    wide = np.full((3, horizon * nu), 1e9)
    plans, inside = lq_unconstrained(*terms, -wide, wide)
    assert inside.all()
    assert np.allclose(plans, reference, rtol=1e-9, atol=1e-9)
    tight = np.abs(reference).max(axis=1, keepdims=True) * np.ones((1, horizon * nu)) * 0.5
    tight[0] = 1e9  # problem 0 unbounded, the others cut at half their largest input
    _, inside = lq_unconstrained(*terms, -tight, tight)
    assert inside.tolist() == [True, False, False]
