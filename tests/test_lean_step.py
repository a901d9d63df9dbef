"""The lean CT step: the plans of recorded closed loops, and each stage against its reference.

``tests/data/recorded_plans.npz`` holds closed loops recorded with the general
implementation this one replaced (``tests/data/record_plans.py``, run at the
commit before the lean step): per tick the measured state, the goal and the
input applied, and whole plans on many ticks, free and binding. Replaying the
states through today's controllers must give the same inputs and plans to
1e-9: CT-MPC on Baxter (7 joints), King Louie and the Grub, FS- and TS-MPC
on a Baxter sub-arm, and King Louie's adaptive controllers.
"""

from __future__ import annotations

import sys
from pathlib import Path

import daqp
import numpy as np
import pytest
import scipy.linalg

import plant
from controllers import linearization as lin
from controllers.adaptive import rls_update
from controllers.kernels import affine_exponential, condense, condense_into, discretize_groups, lq_unconstrained
from controllers.qp import DaqpSolver
from controllers.registry import make_controller
from plant.catalog import BAXTER_RIGHT_ARM
from plant.simulator import SimulatedPlant

DATA = Path(__file__).parent / "data"
sys.path.insert(0, str(DATA))
import record_plans  # noqa: E402  (the scenarios the fixture was recorded with)

RECORDED = np.load(DATA / "recorded_plans.npz")


@pytest.mark.parametrize("name", sorted(record_plans.SCENARIOS))
def test_recorded_closed_loops_replay_to_the_same_plans(name: str) -> None:
    plant_name, sub, ctl_name, rate, horizon, joints, payload, *_ = record_plans.SCENARIOS[name]
    ctl = make_controller(ctl_name, plant.load_model(plant_name, joints=sub), 1.0 / rate, horizon, joints=joints)
    ctl.reset(SimulatedPlant.create(plant_name, payload_kg=payload, joints=sub).u)
    xs, goals, inputs = RECORDED[f"{name}/x"], RECORDED[f"{name}/goal"], RECORDED[f"{name}/u"]
    plans = dict(zip(RECORDED[f"{name}/plan_ticks"].tolist(), RECORDED[f"{name}/plans"]))
    binding = RECORDED[f"{name}/binding"]
    assert binding.any() and not binding.all(), "the recording covers free and binding ticks"
    checked_binding = 0
    for k, (x, goal) in enumerate(zip(xs, goals)):
        out = ctl.step(x, goal)
        assert np.abs(out.u - inputs[k]).max() <= 1e-9, f"tick {k}"
        assert np.array_equal(~out.plan.unconstrained, binding[k]), f"tick {k}: other problems bind"
        if k in plans:
            assert np.abs(out.plan.u - plans[k]).max() <= 1e-9, f"tick {k}"
            checked_binding += int(binding[k].any())
    assert checked_binding >= 3


# -- the stages against their references ---------------------------------------------------


def moving_state(model: plant.ArmModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n = model.n_joints
    x = model.rest_state()
    x[:n] = rng.normal(0.0, 1.0, n)
    x[n : 2 * n] = rng.uniform(-0.8, 0.8, n)
    if model.n_states > 2 * n:
        x[2 * n :] = rng.uniform(5.0, 130.0, 2 * n)
    u = rng.uniform(model.u_min, model.u_max) if model.n_states > 2 * n else x[n : 2 * n] + rng.normal(0, 0.2, n)
    return x, u


MODELS = [
    ("grub", {}, 1.0), ("grub", {"payload_kg": 1.0}, 0.2), ("king-louie", {}, 1.0),
    ("king-louie", {"payload_kg": 1.2}, 1.0), ("baxter", {}, 1.0), ("baxter", {"payload_kg": 2.0}, 1.0),
    ("baxter", {"joints": BAXTER_RIGHT_ARM[:3]}, 3.0),
]


@pytest.mark.parametrize("name, kwargs, mm_scale", MODELS)
def test_fixed_state_model_equals_the_models_state_matrices(name: str, kwargs: dict, mm_scale: float) -> None:
    model = plant.load_model(name, **kwargs)
    model = model.with_mass_matrix_scale(mm_scale) if mm_scale != 1.0 else model
    fast = lin.FixedStateModel(model)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, _u = moving_state(model, rng)
        ours, (a, b, c) = fast(x), model.state_matrices(x)
        for mine, ref in ((ours.A, a), (ours.B, b), (ours.c, c)):
            assert np.abs(mine - ref).max() <= 1e-12 * (1.0 + np.abs(ref).max())


def test_fixed_state_model_follows_new_parameters() -> None:
    model = plant.load_model("king-louie")
    fast = lin.FixedStateModel(model)
    x, _ = moving_state(model, np.random.default_rng(2))
    before = fast(x).A.copy()
    model.params = model.params.scaled(stiffness_nm_rad=2.0)
    assert not np.allclose(fast(x).A, before)
    assert np.allclose(fast(x).A, model.state_matrices(x)[0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["grub", "king-louie", "baxter"])
def test_structured_exponential_equals_scipy_on_the_arms_augmented_matrices(name: str) -> None:
    model = plant.load_model(name)
    rng = np.random.default_rng(3)
    nx, nu = model.n_states, model.n_inputs
    for dt in (0.001, 1 / 300, 0.01):
        x, _u = moving_state(model, rng)
        linear = lin.fixed_state(model, x)
        aug = np.zeros((nx + nu + 1, nx + nu + 1))
        aug[:nx, :nx], aug[:nx, nx : nx + nu], aug[:nx, -1] = linear.A * dt, linear.B * dt, linear.c * dt
        out = np.empty((nx, nx + nu + 1))
        affine_exponential(np.ascontiguousarray(aug[:nx]), nx + nu + 1, out)
        ref = scipy.linalg.expm(aug)[:nx]
        assert np.abs(out - ref).max() <= 1e-11 * np.abs(ref).max()


def test_structured_exponential_equals_scipy_on_dense_random_matrices() -> None:
    rng = np.random.default_rng(4)
    for scale in (0.01, 1.0, 20.0):
        top = rng.normal(size=(6, 9)) * scale
        out = np.empty_like(top)
        affine_exponential(top, 9, out)
        aug = np.zeros((9, 9))
        aug[:6] = top
        ref = scipy.linalg.expm(aug)[:6]
        assert np.abs(out - ref).max() <= 1e-10 * max(1.0, np.abs(ref).max())


@pytest.mark.parametrize("name", ["king-louie", "baxter"])
def test_discretize_groups_is_the_coupling_torque_split_of_the_full_discretization(name: str) -> None:
    """Per joint A_g, B_g, d_g of Eq 3.21-3.38 from one exponential, equal to
    discretizing the whole model and decoupling it; the nominal columns are
    the discretization of the model without the acceleration offset."""
    model = plant.load_model(name)
    rng = np.random.default_rng(5)
    x, u = moving_state(model, rng)
    linear = lin.fixed_state(model, x)
    offset = rng.normal(0.0, 3.0, model.n_joints)
    states, inputs = lin.joint_indices(model)
    dt = 1 / 300
    b_count, ms, mu = states.shape[0], states.shape[1], inputs.shape[1]
    a_g, b_g, d_g = np.empty((b_count, ms, ms)), np.empty((b_count, ms, mu)), np.empty((b_count, ms))
    nx, nu = model.n_states, model.n_inputs
    nominal = np.empty((nx, nx + nu + 1))
    discretize_groups(linear.A, linear.B, linear.c, offset, dt, x, u, states, inputs, a_g, b_g, d_g, nominal)
    c = linear.c.copy()
    c[: model.n_joints] += offset
    ref = lin.decouple(lin.discretize(lin.LinearModel(linear.A, linear.B, c), dt), x, u, states, inputs)
    for mine, theirs in ((a_g, ref.A), (b_g, ref.B), (d_g, ref.w)):
        assert np.abs(mine - theirs).max() <= 1e-11 * (1.0 + np.abs(theirs).max())
    plain = lin.discretize(linear, dt)
    for mine, theirs in ((nominal[:, :nx], plain.A), (nominal[:, nx : nx + nu], plain.B), (nominal[:, -1], plain.w)):
        assert np.abs(mine - theirs).max() <= 1e-11 * (1.0 + np.abs(theirs).max())


def random_problem(seed: int, b: int, nx: int, nu: int):
    rng = np.random.default_rng(seed)
    a = np.eye(nx)[None].repeat(b, 0) + 0.05 * rng.normal(size=(b, nx, nx))
    return (a, 0.1 * rng.normal(size=(b, nx, nu)), 0.01 * rng.normal(size=(b, nx)), rng.normal(size=(b, nx)),
            3 * rng.normal(size=(b, nx)), 0.2 * rng.normal(size=(b, nu)),
            rng.uniform(0.5, 2, (b, nx)) * (np.arange(nx) % 2 == 1), rng.uniform(0.1, 1, (b, nu)),
            rng.uniform(0, 0.5, (b, nu)), rng.normal(size=(b, nu)))


@pytest.mark.parametrize("nx, nu", [(2, 1), (4, 2), (3, 2)])
def test_riccati_of_each_size_gives_the_condensed_minimizer(nx: int, nu: int) -> None:
    horizon = 9
    terms = random_problem(nx * 10 + nu, 3, nx, nu) + (horizon,)
    h, f = condense(*terms)
    reference = np.linalg.solve(h, -f[..., None])[..., 0]
    wide = np.full((3, horizon * nu), 1e9)
    plans, inside = lq_unconstrained(*terms, -wide, wide)
    assert inside.all()
    assert np.allclose(plans, reference, rtol=1e-9, atol=1e-9)
    tight = 0.5 * np.abs(reference).max(axis=1, keepdims=True) * np.ones((1, horizon * nu))
    tight[1] = 1e9
    plans_again, inside = lq_unconstrained(*terms, -tight, tight)
    assert inside.tolist() == [False, True, False]
    assert np.array_equal(plans_again[1], plans[1])


def test_condense_into_writes_only_the_problems_asked_for() -> None:
    horizon, nu = 6, 2
    terms = random_problem(7, 3, 4, nu) + (horizon,)
    h_all, f_all = condense(*terms)
    h = np.full((3, horizon * nu, horizon * nu), 7.0)
    f = np.full((3, horizon * nu), 7.0)
    condense_into(*terms, np.array([2, 0]), h, f)
    assert np.array_equal(h[[0, 2]], h_all[[0, 2]]) and np.array_equal(f[[0, 2]], f_all[[0, 2]])
    assert np.all(h[1] == 7.0) and np.all(f[1] == 7.0)


def test_daqp_solver_keeps_daqps_warm_start_and_answers() -> None:
    """The persistent workspace with the warm start as DAQP's senses gives what a
    fresh ``daqp.solve(..., primal_start=)`` gives, iteration for iteration."""
    rng = np.random.default_rng(8)
    n = 16
    solver = DaqpSolver(n)
    warm = np.zeros(n)
    for _ in range(12):
        m = rng.normal(size=(n, n))
        h = m @ m.T + n * np.eye(n)
        f = rng.normal(size=n) * 40
        lb, ub = -np.ones(n), np.ones(n)
        ours = solver.solve(h, f, lb, ub, warm)
        x, _fval, flag, info = daqp.solve(h, f, np.zeros((0, n)), ub, lb, primal_start=warm, iter_limit=1000)
        assert ours.ok and flag == 1
        assert np.abs(ours.x - x).max() <= 1e-12
        assert ours.iterations == info["iterations"]
        warm = np.concatenate([ours.x[1:], ours.x[-1:]])


def test_daqp_solver_is_not_fooled_by_non_contiguous_arrays() -> None:
    rng = np.random.default_rng(9)
    n = 10
    m = rng.normal(size=(n, n))
    h = m @ m.T + n * np.eye(n)
    f = rng.normal(size=n) * 30
    lb, ub = -np.ones(n), np.ones(n)
    reference = DaqpSolver(n).solve(h, f, lb, ub, None)
    strided_f = np.zeros(2 * n)
    strided_f[::2] = f
    fortran = np.asfortranarray(h + np.triu(np.ones((n, n)), 1) * 0.0)
    ours = DaqpSolver(n).solve(fortran, strided_f[::2], lb, ub, np.zeros(2 * n)[::2])
    assert ours.ok and np.abs(ours.x - reference.x).max() <= 1e-12


# -- the composite law's RLS, compiled, against the numpy it replaced ---------------------------


def rls_reference(theta, cov, segments, phi, scales, delta, lam, prior, deadband):
    """The numpy implementation the compiled RLS replaced (PredictionErrorLaw.update)."""
    for i, seg in enumerate(segments):
        h = -phi[seg] / scales[seg]
        y = delta[i]
        scaled = theta[seg] * scales[seg]
        if not (np.isfinite(y) and np.all(np.isfinite(h))) or abs(y - h @ scaled) < deadband:
            continue
        p = cov[i]
        ph = p @ h
        k = ph / (lam + h @ ph)
        scaled = scaled + k * (y - h @ scaled)
        theta[seg] = scaled / scales[seg]
        p = (p - np.outer(k, ph)) / lam
        if np.trace(p) > prior * p.shape[0]:
            p = prior * np.eye(p.shape[0])
        cov[i] = 0.5 * (p + p.T)


def test_compiled_rls_equals_the_numpy_update_it_replaced() -> None:
    rng = np.random.default_rng(10)
    sizes = [5, 2, 5]
    starts = np.cumsum([0] + sizes[:-1])
    segments = [slice(s, s + k) for s, k in zip(starts, sizes)]
    total = sum(sizes)
    scales = rng.uniform(0.5, 50.0, total)
    theta_ref, cov_ref = np.zeros(total), [np.eye(k) for k in sizes]
    theta, cov = np.zeros(total), np.zeros((3, 5, 5))
    for i, k in enumerate(sizes):
        cov[i, :k, :k] = np.eye(k)
    for step in range(300):
        phi = rng.normal(size=total) * scales
        delta = rng.normal(size=3) * 3
        if step == 40:
            delta[1] = np.nan  # teaches nothing
        if step == 50:
            phi[0] = np.inf
        rls_reference(theta_ref, cov_ref, segments, phi, scales, delta, 0.98, 1.0, 0.05)
        rls_update(theta, cov, starts.astype(np.int64), np.array(sizes, np.int64), phi, scales, delta, 0.98, 1.0, 0.05)
    assert np.allclose(theta, theta_ref, rtol=1e-9, atol=1e-12)
    for i, k in enumerate(sizes):
        assert np.allclose(cov[i, :k, :k], cov_ref[i], rtol=1e-9, atol=1e-12)


# -- the peer solvers the bench holds DAQP against --------------------------------------------------


@pytest.mark.parametrize("peer", ["quadprog", "proxsuite"])
def test_peer_solvers_find_daqps_plans(peer: str) -> None:
    pytest.importorskip(peer)
    from controllers.qp import make_solver

    rng = np.random.default_rng(11)
    n = 12
    solver = make_solver(peer, n)
    for _ in range(4):
        m = rng.normal(size=(n, n))
        h = m @ m.T + n * np.eye(n)
        f = rng.normal(size=n) * 30
        lb, ub = -np.ones(n), np.ones(n)
        ours, reference = solver.solve(h, f, lb, ub, None), DaqpSolver(n).solve(h, f, lb, ub, None)
        assert ours.ok and reference.ok
        assert np.abs(ours.x - reference.x).max() <= 1e-6


# -- the unrolled Riccati kernels, generated from the looped one ------------------------------------


def test_the_unrolled_riccati_module_is_what_its_generator_writes() -> None:
    from controllers import riccati_codegen

    assert Path(riccati_codegen.__file__).with_name("riccati_unrolled.py").read_text() == riccati_codegen.generate()


@pytest.mark.parametrize("nx, nu", [(2, 1), (4, 2)])
def test_unrolled_riccati_equals_the_looped_kernel(nx: int, nu: int) -> None:
    from controllers.kernels import looped_riccati_kernel, riccati_kernel
    from controllers.riccati_unrolled import KERNELS

    assert riccati_kernel(nx, nu) is KERNELS[(nx, nu)]
    horizon, b = 12, 4
    terms = list(random_problem(nx * 7 + nu, b, nx, nu))
    terms[7] = terms[7].copy()
    terms[7][3] = -5.0  # problem 3: a negative rate weight makes Quu indefinite, no unconstrained plan
    terms[8] = terms[8].copy()
    terms[8][3] = 0.0
    lb, ub = np.full((b, horizon * nu), -1e9), np.full((b, horizon * nu), 1e9)
    lb[1], ub[1] = -0.01, 0.01  # problem 1 breaks its bounds
    outs = []
    for kernel in (looped_riccati_kernel(nx, nu), riccati_kernel(nx, nu)):
        plans, inside = np.full((b, horizon * nu), 3.0), np.ones(b, bool)
        kernel(*terms, horizon, lb, ub, plans, inside)
        outs.append((plans, inside))
    (p_loop, in_loop), (p_unrolled, in_unrolled) = outs
    assert in_loop.tolist() == in_unrolled.tolist() == [True, False, True, False]
    assert np.abs(p_loop - p_unrolled).max() <= 1e-12 * (1 + np.abs(p_loop).max())
    assert np.all(p_unrolled[3] == 0.0)
