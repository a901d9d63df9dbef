"""Sensor kinematics of the hardware bridge (plant/hardware/kinematics.py).

Joint angles backed out of the Grub's IMU and King Louie's Vive trackers
(thesis Sec 2.1.1), the zero-pose calibration of the mounts, and the joint
velocity filter.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pinocchio as pin
import pytest

from plant.hardware.kinematics import (
    CalibrationMismatchError,
    Mount,
    SensorKinematics,
    VelocityFilter,
    ZeroCalibration,
    matrix_from_quat,
    quat_from_matrix,
)

DEG = math.pi / 180.0


def _limits(kin: SensorKinematics) -> tuple[np.ndarray, np.ndarray]:
    from plant import load_model

    body = load_model(kin.plant).body
    return body.q_min_rad, body.q_max_rad


def _rotate(pose, r_left=None, r_right=None):
    """The pose with its orientation R replaced by r_left R r_right."""
    pos, quat = pose
    r = matrix_from_quat(quat)
    if r_left is not None:
        r = r_left @ r
        pos = r_left @ pos
    if r_right is not None:
        r = r @ r_right
    return pos, quat_from_matrix(r)


def _odd_mounts(kin: SensorKinematics, rng: np.random.Generator) -> list[Mount]:
    """The same sensors on the same links, at arbitrary positions and rotations."""
    return [
        Mount(m.name, m.link, tuple(rng.uniform(-0.1, 0.1, 3)), tuple(rng.uniform(-math.pi, math.pi, 3)))
        for m in kin.mounts
    ]


@pytest.fixture(scope="module")
def grub() -> SensorKinematics:
    return SensorKinematics.for_plant("grub")


@pytest.fixture(scope="module")
def kl() -> SensorKinematics:
    return SensorKinematics.for_plant("king-louie")


# -- what the kinematics is ---------------------------------------------------------------
def test_attributes(grub, kl):
    assert grub.plant == "grub" and grub.joint_names == ("grub_joint",)
    assert grub.imu and grub.tracker_names == () and grub.sensor_names == ("imu",)
    assert kl.joint_names == ("kl_shoulder_abduction", "kl_shoulder_flexion", "kl_elbow", "kl_wrist")
    assert not kl.imu and kl.tracker_names == ("torso", "upper_arm", "forearm", "hand")
    baxter = SensorKinematics.for_plant("baxter")
    assert baxter.tracker_names == () and not baxter.imu and len(baxter.joint_names) == 7
    assert baxter.poses(np.zeros(7)) == {}
    with pytest.raises(ValueError, match="JointState"):
        baxter.joint_angles({})


def test_poses_follow_the_urdf(kl, grub):
    # at q = 0 King Louie hangs straight down: the hand tracker sits 0.10 + 0.30 +
    # 0.28 m below the shoulder plus its 0.07 m along the hand, 0.05 m out (+x)
    pos, quat = kl.poses(np.zeros(4))["hand"]
    np.testing.assert_allclose(pos, [0.05, 0.0, -0.75], atol=1e-12)
    # the tracker's z (rpy pitch +90 deg) points out of the link, along world +x
    np.testing.assert_allclose(matrix_from_quat(quat)[:, 2], [1.0, 0.0, 0.0], atol=1e-12)
    # the Grub tilted +90 deg about y: the link (z) lies along world +x
    pos, quat = grub.poses(np.array([math.pi / 2]))["imu"]
    np.testing.assert_allclose(pos, [0.20, 0.0, -0.09], atol=1e-12)
    assert pos.shape == (3,) and quat.shape == (4,) and quat[3] >= 0
    with pytest.raises(ValueError, match="shape"):
        kl.poses(np.zeros(3))


# -- round trip ---------------------------------------------------------------------------
@pytest.mark.parametrize("plant", ["grub", "king-louie"])
@pytest.mark.parametrize("odd_mounts", [False, True])
def test_round_trip_is_exact(plant, odd_mounts):
    rng = np.random.default_rng(7)
    kin = SensorKinematics.for_plant(plant)
    if odd_mounts:
        kin = SensorKinematics(plant, kin.joint_names, kin.urdf_path, _odd_mounts(kin, rng))
    lo, hi = _limits(kin)
    for _ in range(300):
        q = rng.uniform(lo, hi)
        np.testing.assert_allclose(kin.joint_angles(kin.poses(q)), q, atol=1e-9, rtol=0)
    for q in (lo, hi):  # the limits themselves (flexion reaches 135 deg)
        np.testing.assert_allclose(kin.joint_angles(kin.poses(q)), q, atol=1e-9, rtol=0)


def test_tracker_world_frame_and_imu_heading_do_not_matter(kl, grub):
    """Vive reports in its own frame; an IMU's heading is arbitrary."""
    rng = np.random.default_rng(3)
    lo, hi = _limits(kl)
    vive = pin.exp3(rng.normal(size=3))
    for _ in range(50):
        q = rng.uniform(lo, hi)
        poses = {n: _rotate(p, r_left=vive) for n, p in kl.poses(q).items()}
        np.testing.assert_allclose(kl.joint_angles(poses), q, atol=1e-9, rtol=0)
    for yaw in (0.7, -2.5, math.pi):
        q = np.array([0.6])
        poses = {n: _rotate(p, r_left=pin.exp3(np.array([0.0, 0.0, yaw]))) for n, p in grub.poses(q).items()}
        np.testing.assert_allclose(grub.joint_angles(poses), q, atol=1e-9, rtol=0)


def test_elbow_and_wrist_ignore_the_torso(kl):
    q = np.array([0.3, 0.8, -0.5, 0.4])
    poses = kl.poses(q)
    poses["torso"] = _rotate(poses["torso"], r_right=pin.exp3(np.array([0.2, -0.1, 0.3])))
    got = kl.joint_angles(poses)
    np.testing.assert_allclose(got[2:], q[2:], atol=1e-9, rtol=0)
    assert np.max(np.abs(got[:2] - q[:2])) > 0.05  # the shoulder does depend on it


def test_missing_or_nan_sensor_gives_nan_for_its_joints(kl, grub):
    q = np.array([0.3, 0.8, -0.5, 0.4])
    poses = kl.poses(q)
    del poses["forearm"]
    got = kl.joint_angles(poses)
    np.testing.assert_allclose(got[:2], q[:2], atol=1e-9)
    assert np.isnan(got[2]) and np.isnan(got[3])
    poses = kl.poses(q)
    poses["torso"] = (poses["torso"][0], np.array([np.nan, 0.0, 0.0, 1.0]))
    got = kl.joint_angles(poses)
    assert np.all(np.isnan(got[:2])) and np.allclose(got[2:], q[2:], atol=1e-9)
    assert np.isnan(grub.joint_angles({"imu": (np.zeros(3), np.zeros(4))})[0])  # zero quaternion


def test_unobservable_sensor_sets_are_refused(kl):
    no_forearm = [m for m in kl.mounts if m.name != "forearm"]  # upper arm -> hand: 2 joints, parallel axes
    with pytest.raises(ValueError, match="parallel"):
        SensorKinematics("king-louie", kl.joint_names, kl.urdf_path, no_forearm)
    no_torso = [m for m in kl.mounts if m.name != "torso"]
    with pytest.raises(ValueError, match="tracker above it"):
        SensorKinematics("king-louie", kl.joint_names, kl.urdf_path, no_torso)
    with pytest.raises(ValueError, match="lacks"):
        SensorKinematics("king-louie", kl.joint_names, kl.urdf_path, [Mount("torso", "kl_torso"), Mount("x", "nope")])
    no_hand = [m for m in kl.mounts if m.name != "hand"]
    with pytest.raises(ValueError, match="kl_wrist"):
        SensorKinematics("king-louie", kl.joint_names, kl.urdf_path, no_hand)


# -- noise --------------------------------------------------------------------------------
SIGMA_ROT = 0.5 * DEG  # per axis of each tracker's orientation (rotation vector), 1 sigma
SIGMA_POS = 1e-3  # m, per axis


def _noisy(poses, rng):
    return {
        n: (p + rng.normal(0.0, SIGMA_POS, 3), quat_from_matrix(matrix_from_quat(q) @ pin.exp3(rng.normal(0.0, SIGMA_ROT, 3))))
        for n, (p, q) in poses.items()
    }


@pytest.mark.parametrize("plant, n_sensors", [("grub", 1), ("king-louie", 2)])
def test_angle_error_under_tracker_noise(plant, n_sensors):
    """1 mm / 0.5 deg per axis of noise on every sensor.

    Each joint angle is the measured rotation projected on the joint's axis,
    so it sees the noise of its sensors about that axis: one IMU for the Grub,
    two trackers for every King Louie joint, hence an RMS error of
    sqrt(n) * 0.5 deg, with no amplification by the shoulder's two-axis
    decomposition (its axes are orthogonal). Measured over 4000 random poses
    within the joint limits (seed 11): RMS 0.50 deg (Grub) and 0.70-0.72 deg
    (each King Louie joint); largest error 1.8 deg (Grub) and 2.8 deg (King
    Louie), about 4 sigma as a Gaussian's extreme in 4000 draws. The test
    asserts the RMS within 10 % of sqrt(n) * 0.5 deg and the largest error
    below 5 sigma (2.5 / 3.5 deg). Positions do not enter the angles.
    """
    rng = np.random.default_rng(11)
    kin = SensorKinematics.for_plant(plant)
    lo, hi = _limits(kin)
    errs = []
    for _ in range(4000):
        q = rng.uniform(lo, hi)
        errs.append(kin.joint_angles(_noisy(kin.poses(q), rng)) - q)
    err_deg = np.abs(np.array(errs)) / DEG
    rms = np.sqrt(np.mean(err_deg**2, axis=0))
    expected = math.sqrt(n_sensors) * 0.5
    np.testing.assert_allclose(rms, expected, rtol=0.10)
    assert np.max(err_deg) < 5 * expected


# -- zero calibration -----------------------------------------------------------------------
def test_calibration_removes_tracker_mount_errors(kl):
    rng = np.random.default_rng(5)
    lo, hi = _limits(kl)
    # every tracker but the torso (which defines the base) mounted 3-8 deg off
    errors = {n: pin.exp3(rng.normal(size=3) / math.sqrt(3) * rng.uniform(3, 8) * DEG) for n in kl.tracker_names[1:]}
    errors["torso"] = np.eye(3)
    vive = pin.exp3(rng.normal(size=3))

    def measured(q):
        return {n: _rotate(p, r_left=vive, r_right=errors[n]) for n, p in kl.poses(q).items()}

    q = rng.uniform(lo, hi)
    assert np.max(np.abs(kl.joint_angles(measured(q)) - q)) > 2 * DEG  # uncalibrated: off
    cal = kl.calibrate_zero(measured(np.zeros(4)))
    np.testing.assert_allclose(kl.joint_angles(measured(np.zeros(4)), cal), 0.0, atol=1e-9)
    for _ in range(100):
        q = rng.uniform(lo, hi)
        np.testing.assert_allclose(kl.joint_angles(measured(q), cal), q, atol=1e-9, rtol=0)
    # a perfect mount calibrates to the identity
    ident = kl.calibrate_zero(kl.poses(np.zeros(4)))
    for n in kl.tracker_names:
        np.testing.assert_allclose(ident.rotation(n), np.eye(3), atol=1e-12)


def test_calibration_removes_imu_tilt(grub):
    rng = np.random.default_rng(6)
    lo, hi = _limits(grub)
    # an IMU pitched 4 deg about the joint axis and rolled 3 deg: a tilt of the mount
    tilt = pin.exp3(np.array([3.0, 4.0, 0.0]) * DEG)

    def measured(q, err):
        return {n: _rotate(p, r_left=pin.exp3(np.array([0.0, 0.0, 1.1])), r_right=err) for n, p in grub.poses(q).items()}

    assert abs(grub.joint_angles(measured(np.array([0.5]), tilt))[0] - 0.5) > 3 * DEG
    cal = grub.calibrate_zero(measured(np.zeros(1), tilt))
    for _ in range(100):
        q = rng.uniform(lo, hi)
        np.testing.assert_allclose(grub.joint_angles(measured(q, tilt), cal), q, atol=1e-9, rtol=0)
    # a twist about the link axis (vertical at q = 0) is invisible at zero; its
    # effect is of second order: under 0.05 deg over the range for a 2 deg twist
    twist = pin.exp3(np.array([0.0, 0.0, 2.0]) * DEG) @ tilt
    cal = grub.calibrate_zero(measured(np.zeros(1), twist))
    qs = np.linspace(lo[0], hi[0], 41)
    worst = max(abs(grub.joint_angles(measured(np.array([q]), twist), cal)[0] - q) for q in qs)
    assert worst < 0.05 * DEG


def test_calibration_save_load_and_mismatch(kl, grub, tmp_path):
    cal = kl.calibrate_zero(kl.poses(np.zeros(4)))
    path = tmp_path / "kl_zero.json"
    cal.save(path)
    back = kl.load_calibration(path)
    assert back.plant == "king-louie" and back.sensor_names == kl.tracker_names
    for n in kl.tracker_names:
        np.testing.assert_allclose(back.corrections[n], cal.corrections[n], atol=1e-15)
    with pytest.raises(CalibrationMismatchError, match="king-louie.*not 'grub'"):
        grub.load_calibration(path)
    with pytest.raises(CalibrationMismatchError, match="not 'grub'"):
        grub.joint_angles(grub.poses(np.zeros(1)), back)
    renamed = [Mount("chest" if m.name == "torso" else m.name, m.link, m.position_m, m.rpy_rad) for m in kl.mounts]
    other = SensorKinematics("king-louie", kl.joint_names, kl.urdf_path, renamed)
    with pytest.raises(CalibrationMismatchError, match="sensors"):
        other.load_calibration(path)
    raw = json.loads(path.read_text())
    raw["corrections_xyzw"]["hand"] = [0.0, 0.0, 0.0, 2.0]
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="unit quaternion"):
        ZeroCalibration.load(path)
    path.write_text('{"kind": "something else"}')
    with pytest.raises(ValueError, match="not a softarm zero-calibration"):
        ZeroCalibration.load(path)
    with pytest.raises(ValueError, match="no pose of sensor 'hand'"):
        kl.calibrate_zero({n: p for n, p in kl.poses(np.zeros(4)).items() if n != "hand"})


# -- velocity filter ------------------------------------------------------------------------
def test_velocity_filter_on_a_sine_with_jitter():
    """1 Hz, 1 rad sine sampled at about 1 kHz (0.5-1.5 ms apart), 20 Hz cutoff.

    A first-order low-pass H = 1/(1 + tau s) errs by |1 - H(j w)| of the
    velocity amplitude on a sine (its lag); the finite difference adds up to
    half a sample of delay (w dt_max / 2). After 5 tau of settling the error
    must stay under the sum of the two, and the filter must lag (not be a raw
    difference: its error exceeds half the bound).
    """
    rng = np.random.default_rng(2)
    f_hz, amp, fc = 1.0, 1.0, 20.0
    w = 2 * math.pi * f_hz
    filt = VelocityFilter(dt_s=1e-3, cutoff_hz=fc)
    tau = filt.tau_s
    bound = amp * w * (w * tau / math.sqrt(1 + (w * tau) ** 2) + w * 1.5e-3 / 2)
    t, errs = 0.0, []
    while t < 3.0:
        qd = filt.update(t, np.array([amp * math.sin(w * t)]))
        if t > 5 * tau:
            errs.append(abs(qd[0] - amp * w * math.cos(w * t)))
        t += rng.uniform(0.5e-3, 1.5e-3)
    assert max(errs) < bound
    assert max(errs) > 0.5 * bound


def test_velocity_filter_irregular_times_on_a_ramp():
    """A finite difference is exact on a ramp, whatever the sample times."""
    rng = np.random.default_rng(4)
    slope = np.array([0.7, -2.0])
    filt = VelocityFilter(dt_s=1e-3, cutoff_hz=30.0)
    t = 0.0
    assert np.all(np.isnan(filt.update(t, slope * t)))  # one sample has no derivative
    for _ in range(200):
        t += rng.choice([0.2e-3, 1e-3, 7e-3, 50e-3])
        np.testing.assert_allclose(filt.update(t, slope * t), slope, rtol=1e-9)
    # a repeated or older time stamp changes nothing
    np.testing.assert_allclose(filt.update(t, np.array([5.0, 5.0])), slope, rtol=1e-9)
    np.testing.assert_allclose(filt.update(t - 1.0, np.array([5.0, 5.0])), slope, rtol=1e-9)


def test_velocity_filter_nan_and_recovery():
    slope = np.array([1.0, 3.0])
    filt = VelocityFilter(dt_s=1e-3, cutoff_hz=10.0)
    for k in range(10):
        qd = filt.update(k * 1e-3, slope * k * 1e-3)
    np.testing.assert_allclose(qd, slope)
    qd = filt.update(10e-3, np.array([np.nan, 3.0 * 10e-3]))
    assert np.isnan(qd[0]) and qd[1] == pytest.approx(3.0)
    qd = filt.update(11e-3, slope * 11e-3)  # first finite sample after NaN: no derivative yet
    assert np.isnan(qd[0]) and qd[1] == pytest.approx(3.0)
    qd = filt.update(12e-3, slope * 12e-3)  # recovered
    np.testing.assert_allclose(qd, slope)
    assert np.all(np.isnan(filt.update(float("nan"), slope)))  # a NaN time resets everything
    assert np.all(np.isnan(filt.update(20e-3, slope * 20e-3)))
    np.testing.assert_allclose(filt.update(21e-3, slope * 21e-3), slope)
    with pytest.raises(ValueError, match="shape"):
        filt.update(22e-3, np.zeros(3))


def test_velocity_filter_arguments():
    with pytest.raises(ValueError, match="Nyquist"):
        VelocityFilter(dt_s=1e-3, cutoff_hz=600.0)
    with pytest.raises(ValueError, match="dt_s"):
        VelocityFilter(dt_s=0.0, cutoff_hz=10.0)
    with pytest.raises(ValueError, match="cutoff"):
        VelocityFilter(dt_s=1e-3, cutoff_hz=float("nan"))
