"""Sensor kinematics: joint angles from IMU / tracker orientations, and back.

The soft arms have no joint encoders. The Grub's joint angle comes from an
IMU on its link; King Louie's joint angles are "backed out" of HTC Vive
trackers placed on its links (thesis Sec 2.1.1: "Trackers were placed on
links of King Louie's arms and used to back out each joint angle"). This
module does both directions through the arm's URDF (Pinocchio), mapping
joints by name:

- :meth:`SensorKinematics.poses`: joint angles -> the pose of every sensor
  (what the hardware emulator publishes, and what a test perturbs);
- :meth:`SensorKinematics.joint_angles`: sensor orientations -> joint angles
  (what the hardware bridge feeds the controller);
- :meth:`SensorKinematics.calibrate_zero`: the zero-pose calibration of the
  sensor mounts (:class:`ZeroCalibration`, saved as JSON);
- :class:`VelocityFilter`: joint velocities by a filtered finite difference
  (the sensors give angles only).

How the angles are backed out. Each sensor ``s`` sits on a URDF link ``L``
at a fixed mount ``N_s`` (a pose in the link frame, from the hardware file),
so its world orientation is ``R_s = R_L(q) R_mount``. The sensors are
ordered along the chain; each one, with the nearest sensor above it (or, for
the Grub's IMU, the world), brackets a segment of one or two joints:

- two trackers around one joint (King Louie's elbow: upper arm -> forearm;
  wrist: forearm -> hand): the relative rotation ``R_s1^T R_s2``, with the
  mounts and the URDF's fixed joint placements removed, is a rotation about
  the joint axis; its angle is the twist of that rotation about the axis
  (swing-twist decomposition), so the torso does not enter the elbow at all;
- two trackers around two joints (the shoulder: torso -> upper arm): the
  relative rotation ``P_1 R(a_1, q_1) P_2 R(a_2, q_2)`` is decomposed along the
  abduction axis, then the flexion axis: ``q_1`` is the rotation about
  ``a_1`` that carries the flexion axis where the measurement puts it
  (Paden-Kahan subproblem 1), then ``q_2`` is the twist of what is left;
- an IMU and the world around one joint (the Grub): only the direction of
  gravity in the IMU frame is used, ``q`` being the rotation about the joint
  axis that carries the measured "up" onto the world's (subproblem 1 again).
  An IMU's heading (yaw) drifts or is arbitrary; its tilt is what it
  measures well, and a horizontal joint axis needs nothing else.

All three are exact on noise-free poses (the tests round-trip random angles
to 1e-9 rad). On noisy poses each is a projection of the measured rotation
onto the joint's one degree of freedom, so a joint sees the noise of its
sensors about its axis: with 0.5 deg (1 sigma, per axis) of orientation noise
on every sensor, the RMS angle error is 0.5 deg for the Grub (one IMU) and
0.7 deg = sqrt(2) * 0.5 deg for each King Louie joint (two trackers), the
shoulder's decomposition adding nothing (its two axes are orthogonal; see
tests/test_hardware_kinematics.py). Positions are not used to
back out angles: the joint angles are rotations, which the orientations
determine without the link lengths (of a fabric arm that bends a little);
:meth:`SensorKinematics.poses` returns positions for the emulator and the
viewer.

The thesis found King Louie's joints 1 and 2 (the shoulder) coupled in the
Vive estimate, without finding the cause, and ran its final experiments on
joints 2-4 only (Sec 4.2.3). One cause that produces exactly such a coupling
is an upper-arm tracker rotated on its link: the shoulder's two-axis
decomposition then reads an abduction that changes with flexion (5 deg at
zero, 3.5 deg at 45 deg of flexion, for a tracker turned 5 deg). That one
:meth:`SensorKinematics.calibrate_zero` removes.

Conventions: quaternions are ``(x, y, z, w)`` (ROS ``geometry_msgs``),
rotations as in the URDF (``rpy`` = roll, pitch, yaw about fixed x, y, z),
world z up (gravity along -z, as in both URDFs).
"""

from __future__ import annotations

import datetime as _dt
import json
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
import pinocchio as pin

if TYPE_CHECKING:  # config imports this module when it checks mounts: no cycle at run time
    from plant.hardware.config import HardwareConfig

__all__ = [
    "CalibrationMismatchError",
    "DEFAULT_MOUNTS",
    "Mount",
    "SensorKinematics",
    "VelocityFilter",
    "ZeroCalibration",
    "matrix_from_quat",
    "quat_from_matrix",
]

Pose = tuple[np.ndarray, np.ndarray]  # position (3,) m, quaternion (x, y, z, w)


# -- rotations -----------------------------------------------------------------
def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` of a rotation matrix, with ``w >= 0``."""
    q = pin.Quaternion(np.asarray(r, dtype=float))
    xyzw = np.array(q.coeffs(), dtype=float)  # Eigen stores x, y, z, w
    xyzw /= math.sqrt(float(xyzw @ xyzw))
    return -xyzw if xyzw[3] < 0 else xyzw


def matrix_from_quat(xyzw: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a quaternion ``(x, y, z, w)``; normalizes it (a
    measured quaternion is rarely of unit norm to the last digit). NaN matrix
    for a non-finite or (near) zero quaternion."""
    x, y, z, w = (float(v) for v in xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-9:
        return np.full((3, 3), np.nan)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _twist_angle(r: np.ndarray, axis: np.ndarray) -> float:
    """Angle of the twist of rotation ``r`` about unit ``axis`` (swing-twist
    decomposition ``r = swing * twist``), in (-pi, pi]. Exact for a rotation
    about ``axis``; for any other, its rotation about the axis alone."""
    xyzw = quat_from_matrix(r)
    return _wrap(2.0 * math.atan2(float(axis @ xyzw[:3]), float(xyzw[3])))


def _rotation_angle_between(v_from: np.ndarray, v_to: np.ndarray, axis: np.ndarray) -> float:
    """Paden-Kahan subproblem 1: the angle ``t`` of the rotation about unit
    ``axis`` that carries ``v_from`` to ``v_to`` (both projected on the plane
    normal to the axis; exact when such a rotation exists)."""
    a = axis
    f = v_from - a * (a @ v_from)
    t = v_to - a * (a @ v_to)
    # a . (f x t), written out (np.cross costs ten times more for two 3-vectors)
    triple = (a[0] * (f[1] * t[2] - f[2] * t[1]) + a[1] * (f[2] * t[0] - f[0] * t[2])
              + a[2] * (f[0] * t[1] - f[1] * t[0]))
    return math.atan2(float(triple), float(f @ t))


def _wrap(angle: float) -> float:
    """``angle`` wrapped into (-pi, pi]."""
    w = math.remainder(angle, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def _minimal_rotation(v_from: np.ndarray, v_to: np.ndarray) -> np.ndarray:
    """The smallest rotation carrying unit ``v_from`` onto unit ``v_to``."""
    v_from = v_from / np.linalg.norm(v_from)
    v_to = v_to / np.linalg.norm(v_to)
    return np.array(pin.Quaternion.FromTwoVectors(v_from, v_to).matrix())


# -- mounts --------------------------------------------------------------------
@dataclass(frozen=True)
class Mount:
    """Where a sensor sits: a pose in the frame of URDF link ``link``.

    Attributes:
        name: the sensor's name ("imu", or a tracker: "torso", "upper_arm", ...).
        link: URDF link name.
        position_m: the sensor origin in the link frame, m.
        rpy_rad: the sensor frame's orientation in the link frame (URDF roll,
            pitch, yaw about the link's fixed x, y, z axes), rad.
    """

    name: str
    link: str
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @functools.cached_property
    def placement(self) -> pin.SE3:
        """The sensor frame in the link frame (computed once: the mount is frozen)."""
        rot = pin.rpy.rpyToMatrix(*(float(v) for v in self.rpy_rad))
        return pin.SE3(rot, np.asarray(self.position_m, dtype=float))


# The mounts the shipped example hardware files describe (plant/hardware/examples/):
# the same numbers, so that ``for_plant(name)`` without a config matches them.
DEFAULT_MOUNTS: dict[str, tuple[Mount, ...]] = {
    # the IMU board on the surface of the Grub's link (radius 0.09 m, URDF),
    # 0.20 m up the link, its x axis along the link's x: assumed.
    "grub": (Mount("imu", "grub_link", (0.09, 0.0, 0.20), (0.0, 0.0, 0.0)),),
    # Vive trackers on the outer (+x) surface of each link, their z axis (the
    # tracker's base normal) pointing out of the surface; positions on the
    # URDF's cylinder radii at mid-link: assumed.
    "king-louie": (
        Mount("torso", "kl_torso", (0.15, -0.22, -0.10), (0.0, math.pi / 2, 0.0)),
        Mount("upper_arm", "kl_upper_arm", (0.075, 0.0, -0.15), (0.0, math.pi / 2, 0.0)),
        Mount("forearm", "kl_forearm", (0.06, 0.0, -0.14), (0.0, math.pi / 2, 0.0)),
        Mount("hand", "kl_hand", (0.05, 0.0, -0.07), (0.0, math.pi / 2, 0.0)),
    ),
    "baxter": (),  # Baxter reports its joint angles (sensor_msgs/JointState)
}


# -- calibration ---------------------------------------------------------------
class CalibrationMismatchError(ValueError):
    """A zero calibration made for another plant or another set of sensors."""


@dataclass(frozen=True)
class ZeroCalibration:
    """The zero-pose calibration of the sensor mounts.

    ``corrections[name]`` is a rotation ``C_s`` (quaternion ``x, y, z, w``) in
    the sensor's own frame: :meth:`SensorKinematics.joint_angles` uses
    ``R_s C_s^T`` for the measured orientation ``R_s``, which undoes a mount
    rotation error ``E`` (the true mount ``N_s E`` for the configured ``N_s``)
    when ``C_s = E``. Made by :meth:`SensorKinematics.calibrate_zero`.

    Attributes:
        plant: the plant it was made on.
        sensor_names: the sensors, in the kinematics' order.
        corrections: one quaternion per sensor.
        created_utc: when it was made (ISO 8601), for the operator.
    """

    plant: str
    sensor_names: tuple[str, ...]
    corrections: Mapping[str, tuple[float, float, float, float]]
    created_utc: str = ""

    def rotation(self, name: str) -> np.ndarray:
        return matrix_from_quat(self.corrections[name])

    def check(self, plant: str, sensor_names: Sequence[str]) -> None:
        """Raise :class:`CalibrationMismatchError` unless made for ``plant``
        with exactly the sensors ``sensor_names``."""
        if self.plant != plant:
            raise CalibrationMismatchError(f"zero calibration is for plant {self.plant!r}, not {plant!r}")
        if tuple(self.sensor_names) != tuple(sensor_names):
            raise CalibrationMismatchError(
                f"zero calibration of {plant!r} is for sensors {list(self.sensor_names)}, "
                f"but the configured sensors are {list(sensor_names)}"
            )

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": "softarm-zero-calibration",
            "version": 1,
            "plant": self.plant,
            "sensor_names": list(self.sensor_names),
            "corrections_xyzw": {n: [float(v) for v in self.corrections[n]] for n in self.sensor_names},
            "created_utc": self.created_utc,
        }

    def save(self, path: str | Path) -> None:
        """Write the calibration as JSON."""
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n")

    @classmethod
    def load(
        cls, path: str | Path, plant: str | None = None, sensor_names: Sequence[str] | None = None
    ) -> "ZeroCalibration":
        """Read a calibration written by :meth:`save`.

        Args:
            plant: when given, the calibration must be for this plant.
            sensor_names: when given, the calibration must be for exactly these sensors.

        Raises:
            CalibrationMismatchError: another plant or sensor set (a ValueError).
            ValueError: not a softarm zero-calibration file, or malformed.
        """
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON ({e})") from None
        if not isinstance(raw, dict) or raw.get("kind") != "softarm-zero-calibration":
            raise ValueError(f"{path}: not a softarm zero-calibration file")
        try:
            names = tuple(str(n) for n in raw["sensor_names"])
            corr = {}
            for n in names:
                q = tuple(float(v) for v in raw["corrections_xyzw"][n])
                if len(q) != 4 or not all(math.isfinite(v) for v in q) or abs(np.linalg.norm(q) - 1.0) > 1e-6:
                    raise ValueError(f"correction of {n!r} is not a unit quaternion: {q}")
                corr[n] = q
            cal = cls(str(raw["plant"]), names, corr, str(raw.get("created_utc", "")))
        except (KeyError, TypeError) as e:
            raise ValueError(f"{path}: malformed zero calibration ({e!r})") from None
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        if plant is not None or sensor_names is not None:
            try:
                cal.check(plant if plant is not None else cal.plant, sensor_names if sensor_names is not None else names)
            except CalibrationMismatchError as e:
                raise CalibrationMismatchError(f"{path}: {e}") from None
        return cal


# -- the kinematics ------------------------------------------------------------
@dataclass(frozen=True)
class _Segment:
    """The joints between a sensor and the nearest sensor above it."""

    parent: str | None  # None: the world (gravity) for an IMU
    child: str
    joints: tuple[int, ...]  # indices into joint_names, root to tip (1 or 2)
    placements: tuple[np.ndarray, ...]  # fixed rotation P_j before each joint
    axes: tuple[np.ndarray, ...]  # unit axis a_j of each joint, in its own frame


class SensorKinematics:
    """Sensor poses from joint angles and joint angles from sensor poses.

    Build with :meth:`for_plant`. Attributes:
        plant: plant name.
        joint_names: URDF names of the plant's joints, in state order.
        tracker_names: the link trackers (King Louie), in chain order; empty
            for the Grub and Baxter.
        imu: whether the joint angles come from an IMU (the Grub).
        mounts: the sensor mounts, in chain order.

    Like :class:`~plant.rigid_body.RigidBody`, an instance owns Pinocchio
    scratch data: give each thread its own.
    """

    def __init__(self, plant: str, joint_names: tuple[str, ...], urdf_path: Path | None, mounts: Sequence[Mount]):
        self.plant = plant
        self.joint_names = tuple(joint_names)
        self.urdf_path = urdf_path
        names = [m.name for m in mounts]
        if len(set(names)) != len(names):
            raise ValueError(f"{plant}: sensor names repeat: {names}")
        self.imu = any(m.name == "imu" for m in mounts)
        if self.imu and len(mounts) != 1:
            raise ValueError(f"{plant}: an IMU is the only sensor of a plant that has one, got {names}")
        self._model: pin.Model | None = None
        self._segments: tuple[_Segment, ...] = ()
        if not mounts:
            self.mounts: tuple[Mount, ...] = ()
            self.tracker_names: tuple[str, ...] = ()
            return
        if urdf_path is None:
            raise ValueError(f"{plant}: sensors need a URDF")
        self._model = pin.buildModelFromUrdf(str(urdf_path))
        self._data = self._model.createData()
        self._init_chain(list(mounts))
        self.tracker_names = () if self.imu else tuple(m.name for m in self.mounts)

    # -- construction ---------------------------------------------------------
    @classmethod
    def for_plant(cls, name: str, config: "HardwareConfig | None" = None) -> "SensorKinematics":
        """The sensor kinematics of plant ``name`` ("grub", "king-louie",
        "baxter"), with the mounts of ``config`` (its ``sensors``) or, without
        one, :data:`DEFAULT_MOUNTS` (those of the shipped example files).

        Raises:
            UnknownPlantError: an unknown plant name (a ValueError).
            ValueError: ``config`` is for another plant; a sensor on a link the
                URDF lacks; sensors that leave a joint unobserved or bracket
                more than two joints.
        """
        from plant.catalog import load_model  # the models' URDFs and joint names

        model = load_model(name)
        if config is not None:
            if config.plant != name:
                raise ValueError(f"hardware config is for plant {config.plant!r}, not {name!r}")
            mounts = tuple(
                Mount(s.name, s.link, tuple(s.position_m), tuple(s.rpy_rad)) for s in config.sensors
            )
        else:
            mounts = DEFAULT_MOUNTS[name]
        return cls(name, model.joint_names, Path(model.urdf_path) if mounts else None, mounts)

    def _init_chain(self, mounts: list[Mount]) -> None:
        model = self._model
        assert model is not None
        jid_of = {}
        for k, jn in enumerate(self.joint_names):
            if not model.existJointName(jn):
                raise ValueError(f"{self.plant}: the URDF has no joint {jn!r}")
            jid = model.getJointId(jn)
            if model.joints[jid].nq != 1:
                raise ValueError(f"{self.plant}: joint {jn!r} is not a 1-DoF joint")
            jid_of[jid] = k
        extra = [n for n in model.names[1:] if model.getJointId(n) not in jid_of]
        if extra:
            raise ValueError(f"{self.plant}: URDF joints {extra} are not among the plant's joints")
        # q index of each plant joint in Pinocchio's (tree) order, by name
        self._q_index = np.array([model.joints[model.getJointId(jn)].idx_q for jn in self.joint_names])

        def path(jid: int) -> list[int]:  # joint ids from the root to jid, inclusive
            out = []
            while jid != 0:
                out.append(jid)
                jid = model.parents[jid]
            return out[::-1]

        info = []
        for m in mounts:
            if not model.existBodyName(m.link):
                raise ValueError(f"{self.plant}: sensor {m.name!r} is on link {m.link!r}, which the URDF lacks")
            fid = model.getBodyId(m.link)
            frame = model.frames[fid]
            info.append((m, fid, frame.parentJoint, path(frame.parentJoint)))
        info.sort(key=lambda t: len(t[3]))  # root to tip
        self.mounts = tuple(t[0] for t in info)
        self._frame_ids = {t[0].name: t[1] for t in info}
        # orientation of each sensor in its parent joint's frame: F (link frame) * N (mount)
        self._sensor_in_joint = {
            t[0].name: (model.frames[t[1]].placement * t[0].placement) for t in info
        }
        q0 = pin.neutral(model)
        segments = []
        covered: list[int] = []
        for i, (m, _fid, _pj, jpath) in enumerate(info):
            # the nearest sensor above this one: the deepest whose joint path is a prefix
            parent = None
            ppath: list[int] = []
            for pm, _pf, _ppj, pp in info[:i]:
                if jpath[: len(pp)] == pp and len(pp) >= len(ppath):
                    parent, ppath = pm.name, pp
            if self.imu:
                parent, ppath = None, []
            joints = jpath[len(ppath):]
            if not joints:
                if parent is None and not self.imu and i == 0:
                    continue  # the reference tracker (King Louie's torso): it defines the base
                raise ValueError(
                    f"{self.plant}: sensor {m.name!r} on {m.link!r} has no joint between it and "
                    f"{parent or 'the world'}"
                )
            if parent is None and not self.imu:
                raise ValueError(
                    f"{self.plant}: tracker {m.name!r} has no tracker above it; trackers measure "
                    "relative rotations, so the base link needs one"
                )
            if len(joints) > 2 or (parent is None and len(joints) != 1):
                raise ValueError(
                    f"{self.plant}: {len(joints)} joints {[model.names[j] for j in joints]} between "
                    f"{parent or 'the world'} and {m.name!r}; a sensor pair resolves at most two "
                    "(an IMU one)"
                )
            placements, axes = [], []
            for j in joints:
                p = model.jointPlacements[j].rotation.copy()
                q1 = q0.copy()
                q1[model.joints[j].idx_q] = 1.0  # rotate this joint by 1 rad to read its axis
                pin.forwardKinematics(model, self._data, q1)
                rot = model.jointPlacements[j].rotation.T @ self._data.liMi[j].rotation  # R(a, 1 rad)
                axes.append(pin.log3(rot))  # = a * 1 rad
                placements.append(p)
            seg = _Segment(parent, m.name, tuple(jid_of[j] for j in joints), tuple(placements), tuple(axes))
            if len(joints) == 2 and np.linalg.norm(np.cross(seg.axes[0], seg.placements[1] @ seg.axes[1])) < 0.1:
                raise ValueError(
                    f"{self.plant}: joints {[self.joint_names[k] for k in seg.joints]} have (nearly) "
                    f"parallel axes; one sensor pair cannot tell them apart"
                )
            if parent is None and np.linalg.norm(np.cross(seg.axes[0], seg.placements[0].T @ np.array([0.0, 0.0, 1.0]))) < 0.1:
                raise ValueError(f"{self.plant}: an IMU cannot measure a joint about the vertical")
            segments.append(seg)
            covered.extend(seg.joints)
        missing = [self.joint_names[k] for k in range(len(self.joint_names)) if k not in covered]
        if missing:
            raise ValueError(f"{self.plant}: no sensors bracket joints {missing}")
        self._segments = tuple(segments)

    @property
    def sensor_names(self) -> tuple[str, ...]:
        """Every sensor, in chain order (the IMU, or the trackers)."""
        return tuple(m.name for m in self.mounts)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    # -- forward --------------------------------------------------------------
    def poses(self, q_rad: np.ndarray) -> dict[str, Pose]:
        """World pose of every sensor at joint angles ``q_rad`` (state order):
        ``{name: (position (3,) m, quaternion (x, y, z, w))}``; ``{}`` for
        Baxter. The world is the URDF's base frame (King Louie: the torso)."""
        q_rad = np.asarray(q_rad, dtype=float)
        if q_rad.shape != (self.n_joints,):
            raise ValueError(f"q_rad must have shape ({self.n_joints},), got {q_rad.shape}")
        if self._model is None:
            return {}
        qp = pin.neutral(self._model)
        qp[self._q_index] = q_rad
        pin.framesForwardKinematics(self._model, self._data, qp)
        out = {}
        for m in self.mounts:
            pose = self._data.oMf[self._frame_ids[m.name]] * m.placement
            out[m.name] = (pose.translation.copy(), quat_from_matrix(pose.rotation))
        return out

    # -- inverse --------------------------------------------------------------
    def joint_angles(self, poses: Mapping[str, Pose], calibration: ZeroCalibration | None = None) -> np.ndarray:
        """Joint angles (rad, state order) backed out of sensor orientations.

        Args:
            poses: ``{sensor: (position, quaternion (x, y, z, w))}`` in one
                common frame (the Vive's, for trackers: only relative
                rotations enter; the gravity-aligned world, for an IMU: only
                its tilt enters). Positions are not used.
            calibration: a :class:`ZeroCalibration` of these sensors.

        Returns (n_joints,) angles; a joint whose sensors are missing from
        ``poses`` or non-finite is NaN (the others are still computed).

        Raises:
            ValueError: Baxter (its angles come from sensor_msgs/JointState).
            CalibrationMismatchError: a calibration of other sensors.
        """
        if self._model is None:
            raise ValueError(f"{self.plant} reports its joint angles directly (sensor_msgs/JointState)")
        if calibration is not None:
            calibration.check(self.plant, self.sensor_names)
        q = np.full(self.n_joints, np.nan)
        rot: dict[str, np.ndarray] = {}
        for m in self.mounts:
            if m.name not in poses:
                continue
            r = matrix_from_quat(poses[m.name][1])
            if not np.isfinite(r).all():
                continue
            if calibration is not None:
                r = r @ calibration.rotation(m.name).T
            # orientation of the parent joint's frame (the mount and the link frame removed)
            rot[m.name] = r @ self._sensor_in_joint[m.name].rotation.T
        up = np.array([0.0, 0.0, 1.0])
        for seg in self._segments:
            if seg.child not in rot or (seg.parent is not None and seg.parent not in rot):
                continue
            if seg.parent is None:  # IMU: R_joint = R(a, q) P^T ... only gravity
                # world up in the child joint frame must equal R(a, q)^T P^T up
                v_child = rot[seg.child].T @ up
                q[seg.joints[0]] = _rotation_angle_between(v_child, seg.placements[0].T @ up, seg.axes[0])
                continue
            rel = rot[seg.parent].T @ rot[seg.child]  # = P_1 R(a_1, q_1) [P_2 R(a_2, q_2)]
            a = seg.placements[0].T @ rel
            if len(seg.joints) == 1:
                q[seg.joints[0]] = _twist_angle(a, seg.axes[0])
                continue
            a1, a2 = seg.axes
            p2 = seg.placements[1]
            q1 = _rotation_angle_between(p2 @ a2, a @ a2, a1)  # R(a_1, q_1) P_2 a_2 = A a_2
            r2 = p2.T @ pin.exp3(-q1 * a1) @ a  # = R(a_2, q_2)
            q[seg.joints[0]] = q1
            q[seg.joints[1]] = _twist_angle(r2, a2)
        return q

    # -- calibration ------------------------------------------------------------
    def calibrate_zero(self, poses_at_zero: Mapping[str, Pose]) -> ZeroCalibration:
        """The zero-pose calibration: with the arm held at q = 0, find the
        mount rotation errors so that :meth:`joint_angles` gives 0 there.

        - Trackers: the first (King Louie's torso) defines the base; at one
          pose its mount error cannot be told from the Vive frame, so it is
          taken as exact. Every other tracker's correction is
          ``C_s = N_s^T V^T R_s`` with ``N_s`` its nominal orientation at q = 0
          and ``V = R_torso N_torso^T`` the Vive frame: this removes any
          rotation error of that tracker's mount exactly, at every q.
        - IMU: only gravity is measured, so the correction is the smallest
          rotation that carries the measured "up" onto the nominal one. It
          removes a tilt of the mount exactly; a twist of the IMU about the
          link's vertical axis at q = 0 cannot be seen at that pose (its
          effect on the angle is of second order: 0.02 deg at 45 deg for a
          2 deg twist).

        Pass the average of a few seconds of poses: the calibration is only as
        good as the poses it is given.

        Raises:
            ValueError: Baxter; a sensor missing from, or non-finite in, the poses.
        """
        if self._model is None:
            raise ValueError(f"{self.plant} has no sensor mounts to calibrate")
        nominal = self.poses(np.zeros(self.n_joints))
        meas = {}
        for name in self.sensor_names:
            if name not in poses_at_zero:
                raise ValueError(f"calibrate_zero: no pose of sensor {name!r}")
            r = matrix_from_quat(poses_at_zero[name][1])
            if not np.isfinite(r).all():
                raise ValueError(f"calibrate_zero: the pose of {name!r} is not finite")
            meas[name] = r
        corrections = {}
        if self.imu:
            name = self.sensor_names[0]
            n = matrix_from_quat(nominal[name][1])
            up = np.array([0.0, 0.0, 1.0])
            c = _minimal_rotation(meas[name].T @ up, n.T @ up)  # C u_meas = u_nominal
            corrections[name] = tuple(quat_from_matrix(c))
        else:
            ref = self.sensor_names[0]
            v = meas[ref] @ matrix_from_quat(nominal[ref][1]).T
            for name in self.sensor_names:
                c = matrix_from_quat(nominal[name][1]).T @ v.T @ meas[name]
                corrections[name] = tuple(quat_from_matrix(c))
        stamp = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        return ZeroCalibration(self.plant, self.sensor_names, corrections, stamp)

    def load_calibration(self, path: str | Path) -> ZeroCalibration:
        """:meth:`ZeroCalibration.load`, refusing one made for other sensors."""
        return ZeroCalibration.load(path, plant=self.plant, sensor_names=self.sensor_names)


# -- velocities ------------------------------------------------------------------
class VelocityFilter:
    """Joint velocities from sampled angles: a low-passed finite difference.

    Each sample gives the raw difference ``v = (q_k - q_{k-1}) / (t_k - t_{k-1})``,
    which a first-order low-pass of cutoff ``f_c`` (time constant
    ``tau = 1 / (2 pi f_c)``) smooths:
    ``qd_k = qd_{k-1} + (1 - exp(-dt_k / tau)) (v - qd_{k-1})``. The exact
    discretization in ``dt_k`` makes it correct for irregular sample times
    (ROS messages arrive with jitter): a long gap weighs its difference more.
    For a sine of frequency ``f`` its output lags by ``atan(f / f_c)`` (plus
    half a sample), so its error is at most ``|1 - H(j 2 pi f)|`` times the
    velocity's amplitude, ``H(s) = 1 / (1 + tau s)`` (5 % for a 1 Hz motion
    under a 20 Hz cutoff): choose ``f_c`` a few times above the fastest motion
    to be tracked, and as low as the sensor noise demands (the noise of the
    raw difference grows as 1/dt, the filter passes a share ~f_c dt of it).

    NaN handling: a joint whose sample is NaN (a lost tracker) returns NaN and
    forgets its history; once two finite samples follow, its velocity is their
    raw difference, filtered from then on. The first sample of every joint
    returns NaN for the same reason (one sample has no derivative). A sample
    whose time does not advance returns the previous velocities unchanged.

    Args:
        dt_s: the nominal sample period, s (the cutoff must lie below its
            Nyquist frequency ``0.5 / dt_s``).
        cutoff_hz: the low-pass cutoff, Hz.
    """

    def __init__(self, dt_s: float, cutoff_hz: float) -> None:
        dt_s, cutoff_hz = float(dt_s), float(cutoff_hz)
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
        if not (math.isfinite(cutoff_hz) and 0.0 < cutoff_hz < 0.5 / dt_s):
            raise ValueError(f"cutoff_hz must lie in (0, {0.5 / dt_s:g}) (Nyquist of dt_s={dt_s:g}), got {cutoff_hz}")
        self.dt_s = dt_s
        self.cutoff_hz = cutoff_hz
        self.tau_s = 1.0 / (2.0 * math.pi * cutoff_hz)
        self.reset()

    def reset(self) -> None:
        """Forget every sample."""
        self._t: float | None = None
        self._q: np.ndarray | None = None  # last finite sample per joint (NaN: none)
        self._qd: np.ndarray | None = None  # filter state per joint (NaN: not seeded)

    def update(self, t_s: float, q: np.ndarray) -> np.ndarray:
        """Feed the sample ``q`` (n,) taken at time ``t_s``; returns the
        filtered velocities (n,), NaN where unknown (see the class doc)."""
        q = np.atleast_1d(np.asarray(q, dtype=float)).copy()
        t_s = float(t_s)
        if self._q is None:
            self._q = np.full(q.shape, np.nan)
            self._qd = np.full(q.shape, np.nan)
        elif q.shape != self._q.shape:
            raise ValueError(f"q must keep the shape {self._q.shape}, got {q.shape}")
        assert self._qd is not None
        if not math.isfinite(t_s):
            self.reset()
            return np.full(q.shape, np.nan)
        if self._t is not None and t_s <= self._t:
            return self._qd.copy()
        dt = math.inf if self._t is None else t_s - self._t
        raw = (q - self._q) / dt  # NaN where this or the previous sample is NaN
        seeded = np.isfinite(self._qd)
        fresh = np.isfinite(raw) & ~seeded
        going = np.isfinite(raw) & seeded
        k = -math.expm1(-dt / self.tau_s)
        self._qd[going] += k * (raw[going] - self._qd[going])
        self._qd[fresh] = raw[fresh]
        self._qd[~np.isfinite(raw)] = np.nan
        self._q = q  # NaN entries forget their history
        self._t = t_s
        return self._qd.copy()
