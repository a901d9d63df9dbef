"""Physics of the three plant models: invariants that catch real mistakes."""

from __future__ import annotations

import numpy as np
import pytest

import plant
from plant import LB_KG, load_model
from plant.impedance import ImpedanceArm
from plant.pneumatic import PneumaticArm

G0 = 9.81
PLANTS = plant.PLANT_NAMES


def random_configs(model: plant.ArmModel, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    lo, hi = model.q_min_rad, model.q_max_rad
    return [(rng.uniform(lo, hi), rng.normal(0.0, 1.5, model.n_joints)) for _ in range(count)]


@pytest.fixture(params=PLANTS)
def model(request: pytest.FixtureRequest) -> plant.ArmModel:
    return load_model(request.param)


@pytest.fixture(params=PLANTS)
def loaded_model(request: pytest.FixtureRequest) -> plant.ArmModel:
    name = request.param
    kg = 2.0 if name == "baxter" else 3 * LB_KG
    return load_model(name, payload_kg=kg)


# -- structure ------------------------------------------------------------------


def test_sizes_and_state_order() -> None:
    grub, kl, bax = (load_model(n) for n in PLANTS)
    assert (grub.n_joints, grub.n_states, grub.n_inputs) == (1, 4, 2)
    assert (kl.n_joints, kl.n_states, kl.n_inputs) == (4, 16, 8)
    assert (bax.n_joints, bax.n_states, bax.n_inputs) == (7, 14, 7)
    assert bax.joint_names == ("right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2")
    assert isinstance(kl, PneumaticArm) and isinstance(bax, ImpedanceArm)


def test_baxter_joint_limits_come_from_the_manufacturer_urdf() -> None:
    bax = load_model("baxter")
    # URDF values of right_s1 and right_e1 (limit lower/upper).
    assert bax.q_min_rad[1] == pytest.approx(-2.147)
    assert bax.q_max_rad[1] == pytest.approx(1.047)
    assert bax.q_min_rad[3] == pytest.approx(-0.05)
    assert bax.q_max_rad[3] == pytest.approx(2.618)
    assert np.array_equal(bax.u_min, bax.q_min_rad)


def test_pneumatic_input_limits_are_0_to_20_psi() -> None:
    for name in ("grub", "king-louie"):
        m = load_model(name)
        assert np.all(m.u_min == 0.0)
        assert np.allclose(m.u_max, 20 * 6.894757, atol=0.05)


def test_king_louie_arm_weighs_about_five_pounds() -> None:
    kl = load_model("king-louie")
    assert kl.body.total_mass_kg == pytest.approx(5 * LB_KG, rel=0.01)
    loaded = load_model("king-louie", payload_kg=3 * LB_KG)
    assert loaded.body.total_mass_kg - kl.body.total_mass_kg == pytest.approx(3 * LB_KG)


# -- rigid-body invariants ---------------------------------------------------------


def test_mass_matrix_is_symmetric_positive_definite(loaded_model: plant.ArmModel) -> None:
    for q, _ in random_configs(loaded_model, 20, seed=1):
        m = loaded_model.mass_matrix(q)
        assert np.allclose(m, m.T, atol=1e-12)
        assert np.linalg.eigvalsh(m).min() > 0.0


def test_mdot_minus_2c_is_skew_symmetric(loaded_model: plant.ArmModel) -> None:
    h = 1e-6
    for q, qd in random_configs(loaded_model, 10, seed=2):
        mdot = (loaded_model.mass_matrix(q + h * qd) - loaded_model.mass_matrix(q - h * qd)) / (2 * h)
        n = mdot - 2.0 * loaded_model.coriolis_matrix(q, qd)
        scale = max(1.0, np.abs(mdot).max())
        assert np.abs(n + n.T).max() < 1e-6 * scale


def test_coriolis_matrix_gives_the_velocity_product_terms(model: plant.ArmModel) -> None:
    """C(q, qd) qd equals the inverse dynamics at zero acceleration minus gravity."""
    import pinocchio as pin

    for q, qd in random_configs(model, 5, seed=3):
        rnea = pin.rnea(model.body.model, model.body.data, q, qd, np.zeros_like(q))
        assert np.allclose(model.coriolis_matrix(q, qd) @ qd, rnea - model.gravity(q), atol=1e-9)


def test_gravity_is_the_gradient_of_potential_energy(loaded_model: plant.ArmModel) -> None:
    h = 1e-6
    body = loaded_model.body
    for q, _ in random_configs(loaded_model, 10, seed=4):
        grad = np.array(
            [
                (body.potential_energy(q + h * e) - body.potential_energy(q - h * e)) / (2 * h)
                for e in np.eye(loaded_model.n_joints)
            ]
        )
        assert np.allclose(loaded_model.gravity(q), grad, atol=1e-5)


def test_king_louie_mass_matrix_matches_an_independent_planar_derivation() -> None:
    """With the shoulder abduction at 0, joints 2-4 form a planar chain whose
    mass matrix follows from the URDF numbers by hand (a reference that does
    not use Pinocchio)."""
    kl = load_model("king-louie")
    lengths = [0.30, 0.28]  # URDF: upper arm and forearm, joint to joint
    links = [  # (mass, CoM distance below its joint, Iyy about the CoM): URDF
        (0.95, 0.15, 0.009797),
        (0.62, 0.14, 0.005167),
        (0.40, 0.07, 0.001153),
    ]

    def down(t: float) -> np.ndarray:
        """(x, z) of the unit vector -z rotated about +y by t."""
        return np.array([-np.sin(t), -np.cos(t)])

    def planar_mass_matrix(q234: np.ndarray) -> np.ndarray:
        theta = np.cumsum(q234)  # absolute link angles about y
        pivots = [np.zeros(2)]
        for k, length in enumerate(lengths):
            pivots.append(pivots[-1] + length * down(theta[k]))
        m_out = np.zeros((3, 3))
        for i, (mass, com, iyy) in enumerate(links):
            c = pivots[i] + com * down(theta[i])
            jac = np.zeros((2, 3))
            for k in range(i + 1):  # a rotation dtheta about +y at pivot k moves r by (r_z, -r_x)
                r = c - pivots[k]
                jac[:, k] = [r[1], -r[0]]
            jw = (np.arange(3) <= i).astype(float)
            m_out += mass * jac.T @ jac + iyy * np.outer(jw, jw)
        return m_out

    rng = np.random.default_rng(5)
    for _ in range(10):
        q234 = rng.uniform(-1.2, 1.2, 3)
        q = np.concatenate([[0.0], q234])
        assert np.allclose(kl.mass_matrix(q)[1:, 1:], planar_mass_matrix(q234), atol=1e-9)


# -- the thesis's numbers --------------------------------------------------------------


def test_grub_inertia_matches_the_thesis() -> None:
    q = np.zeros(1)
    assert load_model("grub").mass_matrix(q)[0, 0] == pytest.approx(0.047, abs=1e-6)
    with_3lb = load_model("grub", payload_kg=3 * LB_KG)  # at the link's CoM, as simulated
    assert with_3lb.mass_matrix(q)[0, 0] == pytest.approx(0.089, abs=1e-6)
    at_end = load_model("grub", payload_kg=3 * LB_KG, payload_location="end")
    assert at_end.mass_matrix(q)[0, 0] == pytest.approx(0.047 + 3 * LB_KG * 0.271**2, abs=1e-6)


@pytest.mark.parametrize("location, lever_m", [("com", 0.17568357), ("end", 0.271)])
def test_grub_payload_adds_gravity_torque_by_its_lever_arm(location: str, lever_m: float) -> None:
    bare = load_model("grub")
    loaded = load_model("grub", payload_kg=3 * LB_KG, payload_location=location)
    for angle in np.deg2rad([-80.0, -30.0, 0.0, 10.0, 45.0, 90.0]):
        q = np.array([angle])
        # inverted pendulum, 0 rad up: PE = m g r cos q, so G = -m g r sin q
        expected = -3 * LB_KG * G0 * lever_m * np.sin(angle)
        assert loaded.gravity(q)[0] - bare.gravity(q)[0] == pytest.approx(expected, abs=1e-9)


def test_king_louie_payload_gravity_follows_the_lever_arm_of_the_hand() -> None:
    bare = load_model("king-louie")
    kg = 3 * LB_KG
    loaded = load_model("king-louie", payload_kg=kg)
    body = loaded.body
    import pinocchio as pin

    rng = np.random.default_rng(6)
    for _ in range(5):
        q = rng.uniform(-1.0, 1.0, 4)
        tip = body.frame_position(q, "kl_hand_tip")
        pin.forwardKinematics(body.model, body.data, q)
        weight = np.array([0.0, 0.0, -kg * G0])
        for k, jname in enumerate(loaded.joint_names):
            o_mi = body.data.oMi[body.model.getJointId(jname)]
            axis = o_mi.rotation[:, 1] if k > 0 else o_mi.rotation[:, 0]
            torque_of_weight = axis @ np.cross(tip - o_mi.translation, weight)
            assert loaded.gravity(q)[k] - bare.gravity(q)[k] == pytest.approx(-torque_of_weight, abs=1e-9)


def test_baxter_payload_is_not_compensated_by_the_low_level() -> None:
    bare = load_model("baxter")
    loaded = load_model("baxter", payload_kg=2.0)
    q = np.deg2rad([10.0, -30.0, 5.0, 60.0, 0.0, 30.0, 0.0])
    assert np.allclose(bare.residual_gravity(q), 0.0, atol=1e-12)
    assert np.allclose(loaded.residual_gravity(q), loaded.gravity(q) - bare.gravity(q))
    assert abs(loaded.residual_gravity(q)[1]) > 5.0  # about 2 kg * g * 0.5 m on the shoulder


# -- the dynamics equations ----------------------------------------------------------


def test_baxter_xdot_is_eq_3_4() -> None:
    bax = load_model("baxter")
    p = bax.params
    for q, qd in random_configs(bax, 5, seed=7):
        q_des = q + 0.2
        m, c = bax.mass_matrix(q), bax.coriolis_matrix(q, qd)
        qdd = np.linalg.solve(m, np.diag(p.kp_nm_rad) @ (q_des - q) - (c + np.diag(p.kd_nms_rad)) @ qd)
        xd = bax.xdot(np.concatenate([qd, q]), q_des)
        assert np.allclose(xd[:7], qdd, atol=1e-8)
        assert np.allclose(xd[7:], qd)


@pytest.mark.parametrize("name", ["grub", "king-louie"])
def test_pneumatic_xdot_is_eq_3_10_to_3_13(name: str) -> None:
    arm = load_model(name, payload_kg=1.0)
    p = arm.params
    n = arm.n_joints
    rng = np.random.default_rng(8)
    for q, qd in random_configs(arm, 5, seed=9):
        pp, pm = rng.uniform(0, 138, n), rng.uniform(0, 138, n)
        u = rng.uniform(0, 138, 2 * n)
        m, c, g = arm.mass_matrix(q), arm.coriolis_matrix(q, qd), arm.gravity(q)
        tau = p.gamma_plus_nm_kpa * pp - p.gamma_minus_nm_kpa * pm - p.stiffness_nm_rad * q - p.damping_nms_rad * qd
        qdd = np.linalg.solve(m, tau - c @ qd - g)
        xd = arm.xdot(np.concatenate([qd, q, pp, pm]), u)
        assert np.allclose(xd[:n], qdd, atol=1e-8)
        assert np.allclose(xd[n : 2 * n], qd)
        assert np.allclose(xd[2 * n : 3 * n], p.alpha_plus_1_s * pp + p.beta_plus_1_s * u[:n])
        assert np.allclose(xd[3 * n :], p.alpha_minus_1_s * pm + p.beta_minus_1_s * u[n:])


def test_rest_state_is_an_equilibrium(model: plant.ArmModel) -> None:
    assert np.abs(model.xdot(model.rest_state(), model.rest_input())).max() < 1e-9


# -- variants and bad input ---------------------------------------------------------------


def test_models_are_independent_copies() -> None:
    a = load_model("king-louie")
    b = load_model("king-louie", payload_kg=1.0)
    q = np.full(4, 0.4)
    assert not np.allclose(a.gravity(q), b.gravity(q))
    assert load_model("king-louie").gravity(q) == pytest.approx(a.gravity(q))


def test_perturbed_model_scales_masses_and_leaves_the_original_alone() -> None:
    kl = load_model("king-louie")
    q = np.array([0.0, 0.5, 0.3, 0.2])
    g0 = kl.gravity(q)
    doubled = kl.perturbed(mass_scale=2.0, inertia_scale=2.0)
    assert np.allclose(doubled.gravity(q), 2 * g0)
    assert np.allclose(doubled.mass_matrix(q), 2 * kl.mass_matrix(q))
    assert np.allclose(kl.gravity(q), g0)


def test_with_params_replaces_and_validates() -> None:
    kl = load_model("king-louie")
    undamped = kl.with_params(damping_nms_rad=0.0)
    assert np.all(undamped.params.damping_nms_rad == 0.0)
    assert np.all(kl.params.damping_nms_rad > 0.0)
    with pytest.raises(ValueError, match="unknown"):
        kl.with_params(stifness=3.0)
    with pytest.raises(ValueError, match="negative"):
        kl.with_params(alpha_plus_1_s=1.0)


def test_unknown_plant_is_a_clear_error() -> None:
    with pytest.raises(plant.UnknownPlantError, match="'kinglouie'.*grub, king-louie, baxter"):
        load_model("kinglouie")
    with pytest.raises(ValueError):
        load_model(None)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "heavy", 10.0])
def test_bad_payload_is_a_clear_error(bad: object) -> None:
    with pytest.raises(ValueError, match="payload_kg"):
        load_model("king-louie", payload_kg=bad)  # type: ignore[arg-type]


def test_payload_location_is_for_the_grub_only() -> None:
    with pytest.raises(ValueError, match="grub only"):
        load_model("baxter", 1.0, payload_location="end")
    with pytest.raises(ValueError, match="payload_location"):
        load_model("grub", 1.0, payload_location="tip")


# -- the linear forms the controllers use ---------------------------------------------


def random_state_input(model: plant.ArmModel, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(0.7 * model.q_min_rad, 0.7 * model.q_max_rad)
    qd = rng.normal(0.0, 1.0, model.n_joints)
    if isinstance(model, PneumaticArm):
        x = np.concatenate([qd, q, rng.uniform(0, 138, 2 * model.n_joints)])
        u = rng.uniform(0, 138, 2 * model.n_joints)
    else:
        x, u = np.concatenate([qd, q]), q + rng.normal(0, 0.2, model.n_joints)
    return x, u


def test_state_matrices_reproduce_xdot(loaded_model: plant.ArmModel) -> None:
    """A(x) x + B(x) u + c(x) = f(x, u) (Eq 3.5, 3.13), so FS is exact at its own state."""
    for seed in range(5):
        x, u = random_state_input(loaded_model, seed)
        a, b, c = loaded_model.state_matrices(x)
        assert np.allclose(a @ x + b @ u + c, loaded_model.xdot(x, u), atol=1e-9)


def test_analytic_jacobians_match_finite_differences(loaded_model: plant.ArmModel) -> None:
    h = 1e-6
    for seed in range(3):
        x, u = random_state_input(loaded_model, seed)
        a, b = loaded_model.xdot_jacobians(x, u)
        a_fd = np.column_stack(
            [(loaded_model.xdot(x + h * e, u) - loaded_model.xdot(x - h * e, u)) / (2 * h) for e in np.eye(x.size)]
        )
        b_fd = np.column_stack(
            [(loaded_model.xdot(x, u + h * e) - loaded_model.xdot(x, u - h * e)) / (2 * h) for e in np.eye(u.size)]
        )
        scale = max(1.0, np.abs(a_fd).max())
        assert np.abs(a - a_fd).max() < 1e-5 * scale
        assert np.allclose(b, b_fd, atol=1e-6)


def test_mass_matrix_inverse_is_the_inverse(model: plant.ArmModel) -> None:
    for q, _ in random_configs(model, 5, seed=10):
        minv = model.body.mass_matrix_inverse(q)
        assert np.allclose(minv @ model.mass_matrix(q), np.eye(model.n_joints), atol=1e-10)
        assert np.array_equal(minv, minv.T)


def test_a_sub_arm_locks_the_other_joints() -> None:
    """Baxter's first three joints, as in the thesis's 3-link simulations."""
    full = load_model("baxter", payload_kg=1.0)
    sub = load_model("baxter", payload_kg=1.0, joints=("right_s0", "right_s1", "right_e0"))
    assert sub.n_joints == 3 and sub.n_states == 6
    assert np.array_equal(sub.params.kp_nm_rad, full.params.kp_nm_rad[:3])
    q = np.deg2rad([10.0, -20.0, 30.0])
    q_full = np.concatenate([q, np.zeros(4)])
    # same links, the distal ones rigid: the leading block of M and gravity agree
    assert np.allclose(sub.mass_matrix(q), full.mass_matrix(q_full)[:3, :3], atol=1e-12)
    assert np.allclose(sub.gravity(q), full.gravity(q_full)[:3], atol=1e-12)
    assert np.allclose(sub.residual_gravity(q), full.residual_gravity(q_full)[:3], atol=1e-12)
    with pytest.raises(ValueError, match="no joints"):
        load_model("baxter", joints=("right_s0", "left_s1"))
