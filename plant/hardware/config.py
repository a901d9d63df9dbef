"""The hardware file of one robot: how softarm reaches it over ROS.

The lab's arms run ROS (thesis Sec 2.1.1, Fig 2.4): the embedded boards
publish the chamber pressures at about 1 kHz, a low-level node runs a PID
loop per chamber (also about 1 kHz) and takes the desired pressures, "at the
rate the controller is operating"; the Grub's joint angle comes from an IMU
on its link, King Louie's from HTC Vive trackers on its links. Baxter
(Sec 2.1.2; the thesis runs a low-gain joint impedance controller on it) is
reached through its ROS SDK: it publishes ``sensor_msgs/JointState`` and
takes ``baxter_core_msgs/JointCommand``.
softarm talks to all of them through rosbridge (a WebSocket).

One TOML file per robot says which topics carry what, how raw pressure
readings become kPa, which raw channel is which chamber, where each sensor
is mounted on the arm's URDF links and the safety limits the bridge enforces.
``plant/hardware/examples/`` has a commented file per plant. Read one with
:func:`load_hardware_config`, which checks everything against the plant's
model (joint names, chamber count, pressure limit, URDF links) and raises
:class:`HardwareConfigError` naming the file, the key and what is wrong.

Chamber order is the plant's input order (:attr:`plant.PlantInfo.input_names`):
``[p+ of each joint..., p- of each joint...]``. The desired pressures are
published in kPa in that order; the measured ones arrive as raw readings on
``raw_channels`` channels, mapped to chambers by ``[mapping]`` and to kPa by
``[calibration]`` (:meth:`HardwareConfig.pressures_kpa`).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from plant.names import PLANT_NAMES

__all__ = [
    "same_ros_type",
    "ChamberPair",
    "ChamberMapping",
    "HardwareConfig",
    "HardwareConfigError",
    "PressureCalibration",
    "Rosbridge",
    "Safety",
    "SensorMount",
    "Topic",
    "Topics",
    "TOPIC_TYPES",
    "example_path",
    "load_hardware_config",
    "parse_hardware_config",
]


def same_ros_type(a: str, b: str) -> bool:
    """Whether two message type names name one type: ROS 1 and ROS 2 spell them differently
    (``std_msgs/String``, ``std_msgs/msg/String``)."""
    return a.replace("/msg/", "/") == b.replace("/msg/", "/")

PSI_KPA = 6.894757  # one psi, kPa (the examples' calibrations are in psi per raw unit times this)

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]

# The message types softarm can read or write, per topic role.
TOPIC_TYPES: dict[str, tuple[str, ...]] = {
    "pressures": ("std_msgs/Float64MultiArray", "std_msgs/Float32MultiArray"),
    "desired_pressures": ("std_msgs/Float64MultiArray", "std_msgs/Float32MultiArray"),
    "imu": ("sensor_msgs/Imu",),
    "trackers": ("geometry_msgs/PoseStamped",),
    "joint_states": ("sensor_msgs/JointState",),
    "joint_command": ("baxter_core_msgs/JointCommand",),
    "heartbeat": ("std_msgs/UInt32",),
}
# Which roles each plant needs (and accepts: a role another plant uses is refused).
_ROLES = {
    "grub": ("pressures", "desired_pressures", "imu", "heartbeat"),
    "king-louie": ("pressures", "desired_pressures", "trackers", "heartbeat"),
    "baxter": ("joint_states", "joint_command", "heartbeat"),
}
_ROS_NAME = re.compile(r"^/?[A-Za-z_~][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")
_ROS_TYPE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*/[A-Za-z_][A-Za-z0-9_]*$")


class HardwareConfigError(ValueError):
    """A hardware file that cannot be used.

    Attributes:
        path: the file (None for a config built in Python).
        problems: ``(key path, what is wrong)`` for each problem found, the
            key path dotted as in the file (``topics.imu.rate_hz``,
            ``calibration.gain_kpa_per_raw[3]``).
        key: the first problem's key path.
    """

    def __init__(self, path: Path | None, problems: list[tuple[str, str]]) -> None:
        self.path = path
        self.problems = problems
        self.key = problems[0][0] if problems else ""
        where = f"{path}: " if path is not None else ""
        lines = [f"{k or '(top level)'}: {msg}" for k, msg in problems]
        head = f"{where}invalid hardware file" if len(lines) > 1 else f"{where}{lines[0]}"
        super().__init__(head if len(lines) == 1 else head + "\n  " + "\n  ".join(lines))


def _problem(key: str, what: str) -> PydanticCustomError:
    """A validation error that carries the key path it is about."""
    return PydanticCustomError("hardware", "{what}", {"key": key, "what": what})


class _Strict(BaseModel):
    # strict: TOML has types, so "9090" for a port is a mistake, not a port;
    # extra="forbid": a misspelt key must not silently fall back to a default.
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)


class Rosbridge(_Strict):
    """Where the rosbridge WebSocket server runs (``ws://host:port``)."""

    host: str = Field("127.0.0.1", min_length=1, description="host name or address of the rosbridge server")
    port: int = Field(9090, ge=1, le=65535, description="its TCP port (rosbridge's default 9090)")
    connect_timeout_s: Positive = Field(5.0, description="give up connecting after this long, s")


class Topic(_Strict):
    """One ROS topic: its name, message type and expected rate."""

    name: str = Field(description="ROS topic name, e.g. /grub/pressures")
    type: str = Field(description="ROS message type, e.g. std_msgs/Float64MultiArray")
    rate_hz: Positive = Field(description="the rate it is published at, Hz (sensors: the expected rate)")
    receive_hz: Positive | None = Field(
        None, description="sensors: ask rosbridge for at most this rate (its throttle_rate; the robot's side "
        "drops the rest), Hz; default: every message")

    @model_validator(mode="after")
    def _names(self) -> "Topic":
        if not _ROS_NAME.match(self.name):
            raise _problem("name", f"not a ROS topic name: {self.name!r}")
        if not _ROS_TYPE.match(self.type):
            raise _problem("type", f"not a ROS message type (package/Message): {self.type!r}")
        return self


class Topics(_Strict):
    """The topics, by role. Which roles a plant needs: see ``_ROLES``."""

    pressures: Topic | None = Field(None, description="sensor: raw chamber pressures, one value per raw channel")
    desired_pressures: Topic | None = Field(None, description="command: desired chamber pressures, kPa, input order")
    imu: Topic | None = Field(None, description="sensor: the Grub's link IMU (sensor_msgs/Imu)")
    trackers: dict[str, Topic] | None = Field(
        None, description="sensors: one geometry_msgs/PoseStamped topic per Vive tracker, by sensor name"
    )
    joint_states: Topic | None = Field(None, description="sensor: Baxter's sensor_msgs/JointState")
    joint_command: Topic | None = Field(None, description="command: Baxter's baxter_core_msgs/JointCommand")
    heartbeat: Topic | None = Field(None, description="softarm's heartbeat (std_msgs/UInt32), at the control rate")


class PressureCalibration(_Strict):
    """Per-chamber linear sensor calibration: ``kPa = gain * raw + offset``,
    one entry per chamber in the plant's input order."""

    gain_kpa_per_raw: list[Finite] = Field(description="kPa per raw unit (e.g. per volt), per chamber")
    offset_kpa: list[Finite] = Field(description="kPa at a raw reading of 0, per chamber")


class ChamberPair(_Strict):
    """The raw channels of one joint's two chambers."""

    plus: int = Field(ge=0, description="raw channel of the chamber whose pressure drives q positive")
    minus: int = Field(ge=0, description="raw channel of the antagonist chamber")


class ChamberMapping(_Strict):
    """Which raw pressure channel is which chamber."""

    raw_channels: int = Field(ge=1, description="how many values each pressure message carries")
    chambers: dict[str, ChamberPair] = Field(description="per joint (URDF name), its chambers' raw channels")


class SensorMount(_Strict):
    """An IMU or tracker, fixed to a URDF link (see plant.hardware.kinematics)."""

    name: str = Field(min_length=1, description='"imu" (Grub) or the tracker\'s name (King Louie)')
    link: str = Field(min_length=1, description="URDF link it is fixed to")
    position_m: Vec3 = Field(description="its origin in the link frame, m")
    rpy_rad: Vec3 = Field(description="its orientation in the link frame (URDF roll, pitch, yaw), rad")


class Safety(_Strict):
    """What the bridge enforces, on top of the plant's own input limits."""

    stale_s: Positive = Field(0.05, description="a sensor older than this raises STALE_SENSOR, s")
    max_joint_jump_deg: Positive = Field(
        20.0, description="a joint angle that moves more than this between samples is a glitch, deg"
    )
    safe_state: Literal["vent", "hold"] | None = Field(
        None, description='on a fault: "vent" the chambers (pneumatic default) or "hold" the last command (Baxter)'
    )
    max_pressure_kpa: Positive | None = Field(None, description="desired pressures are clamped to this, kPa (<= u_max)")
    max_pressure_rate_kpa_s: Positive | None = Field(
        None, description="desired pressures change at most this fast, kPa/s (pneumatic default 1000)"
    )
    heartbeat_timeout_s: Positive = Field(
        0.1, description="the robot side goes to its safe state after this long without a heartbeat, s"
    )


class HardwareConfig(_Strict):
    """Everything softarm needs to drive one robot over ROS. Build it with
    :func:`load_hardware_config`; the plant-dependent defaults are filled in
    (pneumatic: ``safe_state = "vent"``, ``max_pressure_kpa = u_max``,
    ``max_pressure_rate_kpa_s = 1000``; Baxter: ``safe_state = "hold"``)."""

    plant: Literal[PLANT_NAMES] = Field(description="which plant this robot is")
    rosbridge: Rosbridge = Field(default_factory=Rosbridge)
    topics: Topics
    calibration: PressureCalibration | None = None
    mapping: ChamberMapping | None = None
    sensors: list[SensorMount] = Field(default_factory=list)
    safety: Safety = Field(default_factory=Safety)

    _raw_index: np.ndarray = PrivateAttr()
    _path: Path | None = PrivateAttr(default=None)

    @model_validator(mode="before")
    @classmethod
    def _plant_defaults(cls, data: Any) -> Any:
        if not isinstance(data, dict) or data.get("plant") not in _ROLES:
            return data
        safety = data.get("safety", {})
        if not isinstance(safety, dict):
            return data
        safety = dict(safety)
        if data["plant"] == "baxter":
            safety.setdefault("safe_state", "hold")
        else:
            from plant.catalog import load_model

            safety.setdefault("safe_state", "vent")
            safety.setdefault("max_pressure_kpa", float(load_model(data["plant"]).u_max.max()))
            safety.setdefault("max_pressure_rate_kpa_s", 1000.0)
        return {**data, "safety": safety}

    @model_validator(mode="after")
    def _against_the_plant(self) -> "HardwareConfig":
        from plant.catalog import load_model

        model = load_model(self.plant)
        joints = model.joint_names
        n = model.n_joints
        pneumatic = self.plant != "baxter"
        # topics
        for role in TOPIC_TYPES:
            topic = getattr(self.topics, role)
            if role not in _ROLES[self.plant]:
                if topic is not None:
                    raise _problem(f"topics.{role}", f"{self.plant} has no {role} topic")
                continue
            if topic is None:
                raise _problem(f"topics.{role}", f"missing: {self.plant} needs a {role} topic")
            for name, t in (topic.items() if isinstance(topic, dict) else [("", topic)]):
                if t.type not in TOPIC_TYPES[role]:
                    key = f"topics.{role}.{name}.type" if name else f"topics.{role}.type"
                    raise _problem(key, f"{t.type!r} is not a {role} message; use {' or '.join(TOPIC_TYPES[role])}")
        # sensors
        names = [s.name for s in self.sensors]
        if len(set(names)) != len(names):
            raise _problem("sensors", f"sensor names repeat: {names}")
        if self.plant == "grub" and names != ["imu"]:
            raise _problem("sensors", f'the Grub has exactly one sensor, named "imu"; got {names}')
        if self.plant == "king-louie":
            if len(names) < 2 or "imu" in names:
                raise _problem("sensors", f"King Louie needs link trackers (at least two, none named imu); got {names}")
            tracker_topics = self.topics.trackers or {}
            for name in names:
                if name not in tracker_topics:
                    raise _problem(f"topics.trackers.{name}", f"missing: tracker {name!r} needs a pose topic")
            for name in tracker_topics:
                if name not in names:
                    raise _problem(f"topics.trackers.{name}", f"no [[sensors]] entry named {name!r}")
        if self.plant == "baxter" and names:
            raise _problem("sensors", "Baxter reports its joint angles; it has no sensor mounts")
        if names:
            import pinocchio as pin

            from plant.hardware.kinematics import SensorKinematics

            urdf = pin.buildModelFromUrdf(str(model.urdf_path))
            for i, s in enumerate(self.sensors):
                if not urdf.existBodyName(s.link):
                    raise _problem(f"sensors[{i}].link", f"{model.urdf_path.name} has no link {s.link!r}")

            try:
                SensorKinematics.for_plant(self.plant, self)
            except ValueError as e:
                raise _problem("sensors", str(e)) from None
        # pressures
        if not pneumatic:
            for key in ("calibration", "mapping"):
                if getattr(self, key) is not None:
                    raise _problem(key, "Baxter has no chambers")
            for key in ("max_pressure_kpa", "max_pressure_rate_kpa_s"):
                if getattr(self.safety, key) is not None:
                    raise _problem(f"safety.{key}", "Baxter has no chambers")
            if self.safety.safe_state == "vent":
                raise _problem("safety.safe_state", 'Baxter has no chambers to vent; use "hold"')
            self._raw_index = np.zeros(0, dtype=int)
            return self
        if self.calibration is None:
            raise _problem("calibration", f"missing: {self.plant}'s pressure sensors need a calibration")
        if self.mapping is None:
            raise _problem("mapping", f"missing: which raw channel is which of {self.plant}'s chambers")
        for key in ("gain_kpa_per_raw", "offset_kpa"):
            values = getattr(self.calibration, key)
            if len(values) != 2 * n:
                raise _problem(
                    f"calibration.{key}", f"needs one value per chamber ({2 * n}: {', '.join(model.input_names)}), got {len(values)}"
                )
        for i, g in enumerate(self.calibration.gain_kpa_per_raw):
            if g == 0.0:
                raise _problem(f"calibration.gain_kpa_per_raw[{i}]", "a gain of 0 makes the sensor read a constant")
        chambers = self.mapping.chambers
        unknown = [j for j in chambers if j not in joints]
        if unknown:
            raise _problem(f"mapping.chambers.{unknown[0]}", f"not a joint of {self.plant} (joints: {', '.join(joints)})")
        missing = [j for j in joints if j not in chambers]
        if missing:
            raise _problem(f"mapping.chambers.{missing[0]}", "missing: every joint needs its two chambers' raw channels")
        index = [chambers[j].plus for j in joints] + [chambers[j].minus for j in joints]
        keys = [f"mapping.chambers.{j}.plus" for j in joints] + [f"mapping.chambers.{j}.minus" for j in joints]
        seen: dict[int, str] = {}
        for key, ch in zip(keys, index):
            if ch >= self.mapping.raw_channels:
                raise _problem(key, f"raw channel {ch} is outside 0..{self.mapping.raw_channels - 1} (raw_channels)")
            if ch in seen:
                raise _problem(key, f"raw channel {ch} is already {seen[ch]}")
            seen[ch] = key
        u_max = float(model.u_max.max())
        if self.safety.max_pressure_kpa is not None and self.safety.max_pressure_kpa > u_max + 1e-9:
            raise _problem("safety.max_pressure_kpa", f"{self.safety.max_pressure_kpa:g} kPa exceeds {self.plant}'s u_max of {u_max:g} kPa")
        self._raw_index = np.array(index, dtype=int)
        return self

    # -- derived ----------------------------------------------------------------------------
    @property
    def path(self) -> Path | None:
        """The file it was loaded from (None when built in Python)."""
        return self._path

    @property
    def n_chambers(self) -> int:
        return len(self._raw_index)

    @property
    def raw_index(self) -> np.ndarray:
        """The raw channel of each chamber, (n_chambers,), input order."""
        return self._raw_index.copy()

    @property
    def sensor_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.sensors)

    def pressures_kpa(self, raw: np.ndarray) -> np.ndarray:
        """Chamber pressures (kPa, input order) from one raw pressure message
        (``raw_channels`` values): ``gain[c] * raw[raw_index[c]] + offset[c]``.
        A NaN reading stays NaN (the bridge flags it).

        Raises:
            ValueError: a plant without chambers, or a message of the wrong length.
        """
        self._need_chambers()
        raw = np.asarray(raw, dtype=float)
        assert self.mapping is not None and self.calibration is not None
        if raw.shape != (self.mapping.raw_channels,):
            raise ValueError(f"a pressure message has {self.mapping.raw_channels} values, got shape {raw.shape}")
        gain = np.asarray(self.calibration.gain_kpa_per_raw)
        offset = np.asarray(self.calibration.offset_kpa)
        return gain * raw[self._raw_index] + offset

    def raw_from_kpa(self, kpa: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`pressures_kpa`: the raw message (``raw_channels``
        values) that reads as chamber pressures ``kpa`` (input order); channels
        no chamber maps to read 0 (what the emulator publishes)."""
        self._need_chambers()
        kpa = np.asarray(kpa, dtype=float)
        if kpa.shape != (self.n_chambers,):
            raise ValueError(f"one pressure per chamber ({self.n_chambers}), got shape {kpa.shape}")
        assert self.mapping is not None and self.calibration is not None
        gain = np.asarray(self.calibration.gain_kpa_per_raw)
        offset = np.asarray(self.calibration.offset_kpa)
        raw = np.zeros(self.mapping.raw_channels)
        raw[self._raw_index] = (kpa - offset) / gain
        return raw

    def _need_chambers(self) -> None:
        if self.plant == "baxter":
            raise ValueError("baxter has no pressure chambers")


def _key_path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _problems(err: ValidationError) -> list[tuple[str, str]]:
    """(key path, message) of each error, with the key named as in the file."""
    out = []
    for e in err.errors(include_url=False):
        key = _key_path(tuple(e["loc"]))
        if e["type"] == "hardware":
            sub = e["ctx"]["key"]
            key = f"{key}.{sub}" if key else sub
            msg = e["ctx"]["what"]
        elif e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing":
            msg = "missing"
        else:
            msg = f"{e['msg']} (got {e['input']!r})" if not isinstance(e["input"], dict) else e["msg"]
        out.append((key, msg))
    return out


def parse_hardware_config(data: dict[str, Any], path: Path | None = None) -> HardwareConfig:
    """A :class:`HardwareConfig` from the parsed TOML ``data``.

    Raises:
        HardwareConfigError: naming ``path``, the key and what is wrong.
    """
    try:
        cfg = HardwareConfig.model_validate(data)
    except ValidationError as e:
        raise HardwareConfigError(path, _problems(e)) from None
    cfg._path = path
    return cfg


def example_path(plant: str) -> Path:
    """The shipped, commented example hardware file of ``plant``."""
    from importlib import resources

    path = Path(str(resources.files("plant.hardware") / "examples" / f"{plant}.toml"))
    if not path.is_file():
        raise FileNotFoundError(f"no example hardware file for {plant!r}")
    return path


def load_hardware_config(path: str | Path) -> HardwareConfig:
    """Read and check the hardware file ``path`` (TOML).

    Raises:
        HardwareConfigError: unreadable file, TOML syntax error, an unknown or
            misspelt key, a wrong type, NaN or inf, a negative rate or time, a
            missing topic, a calibration or mapping that does not match the
            plant's chambers, a sensor on a link the URDF lacks (a ValueError).
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise HardwareConfigError(path, [("", f"cannot read: {e}")]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise HardwareConfigError(path, [("", f"not valid TOML: {e}")]) from None
    return parse_hardware_config(data, path)

