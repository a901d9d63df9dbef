"""The one plant interface shared by the simulator and the hardware bridge.

In the spirit of ros2_control's hardware interface: a plant is read and
written, never called back. ``read()`` returns a :class:`Measurement`,
``write()`` takes a :class:`Command` and returns a :class:`WriteStatus`
instead of raising, so the control loop never dies of a bad command;
``write_safe_state()`` is the one way to put a plant in its safe state at once
(the e-stop's command, past every rate limiter). A plant also describes itself
with a :class:`PlantInfo` (joint names, limits, input limits, the URDF for the
viewer).

Units are SI with pressures in kPa gauge; names carry units where a value
crosses a boundary.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Fault",
    "InputKind",
    "Measurement",
    "Command",
    "WriteStatus",
    "PlantInfo",
    "Plant",
]


class Fault(enum.Flag):
    """Fault flags a plant reports with each measurement."""

    NONE = 0
    REJECTED_COMMAND = enum.auto()  # last command had NaN/inf; previous one kept
    CLAMPED_COMMAND = enum.auto()   # last command was outside the input limits
    STALE_SENSOR = enum.auto()      # sensor data older than allowed (hardware)
    SENSOR_NAN = enum.auto()        # a sensor produced NaN (hardware)
    PRESSURE_SATURATED = enum.auto()  # a chamber sits at its saturation pressure
    SENSOR_JUMP = enum.auto()       # a sensor moved implausibly between samples (hardware)
    PRESSURE_FAULT = enum.auto()    # a chamber does not follow its commands: a leak, a valve (hardware)


class InputKind(str, enum.Enum):
    """What the plant's input vector means."""

    PRESSURE = "pressure"  # u = [p_des_plus, p_des_minus] in kPa (Eq 3.15)
    JOINT_ANGLE = "joint_angle"  # u = q_des in rad (Eq 3.7)


@dataclass(frozen=True)
class Measurement:
    """One sample of the plant's sensors.

    Attributes:
        t_s: plant time of the sample, seconds.
        q_rad: joint angles, shape (n,).
        qd_rad_s: joint velocities, shape (n,).
        p_plus_kpa, p_minus_kpa: chamber pressures, shape (n,); empty arrays
            for plants without chambers (Baxter).
        faults: fault flags raised since the previous read.
    """

    t_s: float
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    p_plus_kpa: np.ndarray
    p_minus_kpa: np.ndarray
    faults: Fault = Fault.NONE

    @property
    def x(self) -> np.ndarray:
        """The thesis's state vector: [qd, q] (Eq 3.6) or [qd, q, p+, p-] (Eq 3.14)."""
        return np.concatenate([self.qd_rad_s, self.q_rad, self.p_plus_kpa, self.p_minus_kpa])


@dataclass(frozen=True)
class Command:
    """An input for the plant: ``u`` as in Eq 3.7 (q_des, rad) or Eq 3.15
    ([p_des_plus, p_des_minus], kPa), shape (n_inputs,)."""

    u: np.ndarray


@dataclass(frozen=True)
class WriteStatus:
    """What became of a written command.

    ``applied`` is the input the plant actually holds now (clamped to the input
    limits, or the previous input when the command was rejected).
    """

    ok: bool
    applied: np.ndarray
    faults: Fault = Fault.NONE
    message: str = ""


@dataclass(frozen=True)
class PlantInfo:
    """A plant's description of itself.

    Attributes:
        name: plant name ("grub", "king-louie", "baxter").
        joint_names: URDF names of the controlled joints, in state order.
        q_min_rad, q_max_rad: joint limits, shape (n,).
        input_kind: what ``Command.u`` means.
        input_names: one label per element of ``u``.
        u_min, u_max: input limits, shape (n_inputs,), in the input's unit.
        urdf_path: URDF file for the viewer (may describe more joints than are
            controlled, e.g. all of Baxter; the others stay at zero).
        max_payload_kg: largest payload the plant accepts.
        rate_hz: the physics rate of a simulated plant, or the sensor rate.
        payload_frame: the URDF frame (link or joint) a payload attaches to, and
        payload_offset_m: where in that frame (the viewer draws the payload there).
    """

    name: str
    joint_names: tuple[str, ...]
    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    input_kind: InputKind
    input_names: tuple[str, ...]
    u_min: np.ndarray
    u_max: np.ndarray
    urdf_path: Path
    max_payload_kg: float
    rate_hz: float
    payload_frame: str | None = None
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    extra: dict = field(default_factory=dict)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)


@runtime_checkable
class Plant(Protocol):
    """What the console's control loop drives: a simulator or real hardware."""

    info: PlantInfo

    def read(self) -> Measurement:
        """The latest measurement. Never raises; problems show in ``faults``."""
        ...

    def write(self, command: Command) -> WriteStatus:
        """Hold ``command`` until the next write. Never raises; a NaN/inf command
        is rejected (the previous input is kept) and an out-of-range one is
        clamped to ``info.u_min .. info.u_max``."""
        ...

    def write_safe_state(self) -> WriteStatus:
        """Write the plant's safe state now, past every rate limiter: 0 kPa on every
        chamber of a pneumatic arm; Baxter: q_des held at the last measured position from
        before any sample the watchdog refused (clipped to the input limits). The hold is
        taken once: calls repeated while the e-stop holds write the same safe state, and
        the next :meth:`write` of a valid command releases it (a rejected one keeps the
        safe state). Never raises; ``applied`` is the safe input."""
        ...
