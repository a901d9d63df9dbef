"""The real arm behind the plant interface: :class:`HardwarePlant`, over rosbridge.

``HardwarePlant(config)`` connects to the robot's rosbridge server with
``roslibpy`` (its default Twisted transport), checks that every topic of the
hardware file is there with the type the file says, subscribes to the sensors
and advertises the commands. From then on, as :class:`~plant.simulator.SimulatedPlant`
does, it is read and written, and :class:`console.runtime.Runtime` drives it
unchanged through a plant factory:

- sensors, decoded in roslibpy's thread as they arrive: the raw chamber pressures
  (``config.pressures_kpa``), the Grub's IMU or King Louie's Vive trackers (joint
  angles backed out by :meth:`SensorKinematics.joint_angles` with the zero
  calibration), Baxter's ``sensor_msgs/JointState``; joint velocities by a
  :class:`VelocityFilter` (Baxter: the velocities it reports);
- :meth:`read` returns the newest decoded sample as a :class:`Measurement` whose
  ``t_s`` is the plant's own clock (below); it never raises: a lost, stale,
  frozen, NaN or jumping sensor is a fault in ``Measurement.faults`` (and the
  last finite angles are held, with zero velocity for a joint without a fresh one).
  After a jump, read() reports the jumped sample as it came (flagged SENSOR_JUMP:
  the sensors said so), but nothing the watchdog refused is ever held: see the
  safe state below;
- :meth:`write` publishes the desired pressures (clamped to the input limits and
  ``[0, safety.max_pressure_kpa]``, and changing at most
  ``safety.max_pressure_rate_kpa_s`` on the wall clock) or Baxter's
  ``JointCommand`` (POSITION_MODE), and the heartbeat counter, +1 per write;
- :meth:`write_safe_state` (the operator's e-stop, :mod:`console.runtime`) publishes
  the safe state at once with its heartbeat, past the rate limiter: every chamber
  0 kPa, Baxter's q_des held. While it holds, every call (and :meth:`keepalive`)
  sends the same safe state; the next valid :meth:`write` releases it, rate-limited
  from what the chambers hold then (they refill at ``max_pressure_rate_kpa_s``);
- the watchdog (:mod:`plant.hardware.watchdog`) is fed every message as it arrives
  and checked at every read and write. The moment it latches, the configured safe
  state goes out (``vent``: every chamber 0 kPa, not rate-limited; ``hold``: Baxter's
  q_des at the position it last accepted, the pressures last sent on a pneumatic
  arm): at once from roslibpy's thread for a NaN, a
  jump or a pressure fault, at the next read or write for a stale or frozen topic
  (the console reads every 1 ms physics step and writes every control period).
  From then on every write sends the safe state instead of the command, until
  :meth:`clear_fault` succeeds, which it does only once the cause is gone. The hold
  position is the newest sample taken while the watchdog was not latched: the sample
  that latches it (a 40 deg jump, a NaN) and every one after it are never held. If the
  console's loop itself stalls, the robot's heartbeat watchdog
  (``safety.heartbeat_timeout_s``) takes over; :meth:`keepalive` is for a loop that
  does not write every control period (open loop, paused).
- :meth:`hardware_status` / :meth:`format_status`: connection, the watchdog's state
  and reason, per-topic message rates, ages and latencies (receive time minus the
  header stamp, with the robot's clock offset from ``/rosapi/get_time`` removed).

Clock: the console's loop calls :meth:`step` once per ``dt_s`` of wall-clock time
to keep a simulator in real time. Here there is nothing to integrate: ``step()``
only advances the plant's clock ``t_s`` by ``dt_s`` (no physics), so plant time
follows the wall clock as the console keeps it, and the controller's tick times,
the goal scripts and the recordings all run on it. :meth:`reset` sets that clock
back to 0 and forgets the filters' history; it never moves the robot.

Start-up fails clearly or not at all: no server within
``rosbridge.connect_timeout_s``, a topic the robot does not have, a topic of
another type, no first message on a sensor topic within the timeout: each raises
:class:`HardwareError` naming the topic and what was expected, after closing the
connection. :meth:`close` (or ``with``) unsubscribes and disconnects.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any, Callable

import numpy as np

from plant.catalog import load_model
from plant.hardware.config import HardwareConfig, same_ros_type
from plant.hardware.kinematics import SensorKinematics, VelocityFilter, ZeroCalibration, matrix_from_quat
from plant.hardware.watchdog import Cause, Watchdog, WatchdogLimits
from plant.interface import Command, Fault, InputKind, Measurement, PlantInfo, WriteStatus

__all__ = ["HardwareError", "HardwarePlant", "fault_of"]

LOGGER = logging.getLogger(__name__)

_VELOCITY_CUTOFF_HZ = 20.0
# a change of the drive this large means the arm moves (the watchdog's freeze check)
_DRIVE_KPA = 0.5  # of a joint's pressure difference p+ - p-
_DRIVE_RAD = math.radians(0.5)  # of Baxter's q_des


class HardwareError(RuntimeError):
    """The robot cannot be reached or does not look like its hardware file says."""


_FAULT_OF_KIND = {
    "stale": Fault.STALE_SENSOR,
    "frozen": Fault.STALE_SENSOR,
    "disconnected": Fault.STALE_SENSOR,
    "nan": Fault.SENSOR_NAN,
    "jump": Fault.SENSOR_JUMP,
    "pressure": Fault.PRESSURE_FAULT,
}


def fault_of(cause: Cause) -> Fault:
    """The :class:`Fault` flag a watchdog cause shows as."""
    return _FAULT_OF_KIND[cause.kind]


def _stamp_s(msg: dict) -> float | None:
    stamp = (msg.get("header") or {}).get("stamp")
    if not isinstance(stamp, dict):
        return None
    try:
        secs = stamp.get("secs", stamp.get("sec"))
        nsecs = stamp.get("nsecs", stamp.get("nanosec", 0))
        return float(secs) + float(nsecs) * 1e-9
    except (TypeError, ValueError):
        return None


class HardwarePlant:
    """A real arm (or :class:`~plant.hardware.emulator.HardwareEmulator`) behind the
    plant interface (module docstring).

    Args:
        config: the robot's hardware file (:func:`plant.hardware.config.load_hardware_config`).
        calibration: the zero calibration of the IMU / trackers (None: nominal mounts).
        dt_s: how far :meth:`step` advances the plant clock (the console's physics step).
        connect: connect now (False: build the plant offline; :meth:`connect` later).
        max_position_error_m: a watchdog limit that the hardware file does not (yet) carry
            (:class:`WatchdogLimits`).
        pressure_error_kpa: likewise.
        pressure_error_s: likewise.
        check_freeze: flag pose topics that repeat exactly (needs sensor noise).
        clock: the wall clock, seconds (``time.time``; stamps are compared with it).

    Raises:
        HardwareError: at start-up (see the module docstring).
        CalibrationMismatchError: a calibration of other sensors.
    """

    def __init__(
        self,
        config: HardwareConfig,
        *,
        calibration: ZeroCalibration | None = None,
        dt_s: float = 0.001,
        connect: bool = True,
        max_position_error_m: float = 0.05,
        pressure_error_kpa: float = 15.0,
        pressure_error_s: float = 0.2,
        check_freeze: bool = True,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be positive and finite, got {dt_s!r}")
        self.config = config
        self._clock = clock
        self._dt_s = float(dt_s)
        self.model = load_model(config.plant)
        m = self.model
        self._pneumatic = m.input_kind is InputKind.PRESSURE
        n = m.n_joints
        topics = config.topics
        rate_topic = topics.pressures if self._pneumatic else topics.joint_states
        self.info = PlantInfo(
            name=m.name, joint_names=m.joint_names, q_min_rad=m.q_min_rad, q_max_rad=m.q_max_rad,
            input_kind=m.input_kind, input_names=m.input_names, u_min=m.u_min, u_max=m.u_max,
            urdf_path=m.viewer_urdf_path, max_payload_kg=m.max_payload_kg, rate_hz=float(rate_topic.rate_hz),
            payload_frame=m.payload_mount.frame,
            payload_offset_m=tuple(float(v) for v in m.payload_mount.offset_m),
            extra={"hardware": True, "hardware_file": str(config.path) if config.path else None},
        )
        self._kin: SensorKinematics | None = None
        if config.plant != "baxter":
            self._kin = SensorKinematics.for_plant(config.plant, config)
            if calibration is not None:
                calibration.check(config.plant, self._kin.sensor_names)
        self.calibration = calibration
        self.safe_state = config.safety.safe_state or ("vent" if self._pneumatic else "hold")
        # the pressure limits the bridge enforces on top of the input limits
        self._u_lo = np.asarray(m.u_min, dtype=float).copy()
        self._u_hi = np.asarray(m.u_max, dtype=float).copy()
        if self._pneumatic:
            self._u_lo = np.maximum(self._u_lo, 0.0)
            if config.safety.max_pressure_kpa is not None:
                self._u_hi = np.minimum(self._u_hi, config.safety.max_pressure_kpa)
        self._max_rate = config.safety.max_pressure_rate_kpa_s if self._pneumatic else None
        # sensor topics: name -> (role, sensor name, type, check_freeze)
        self._sensors: dict[str, tuple[str, str | None, str, bool]] = {}
        if self._pneumatic:
            self._sensors[topics.pressures.name] = ("pressures", None, topics.pressures.type, False)
        if topics.imu is not None:
            self._sensors[topics.imu.name] = ("imu", "imu", topics.imu.type, True)
        for sensor, t in (topics.trackers or {}).items():
            # the reference tracker sits on the base: it does not move, so it repeats
            # itself whenever the Vive is noise-free, and a frozen one changes no angle
            base = self._kin is not None and sensor == self._kin.sensor_names[0]
            self._sensors[t.name] = ("trackers", sensor, t.type, not base)
        if topics.joint_states is not None:
            self._sensors[topics.joint_states.name] = ("joint_states", None, topics.joint_states.type, True)
        sensor_topics = [topics.pressures if self._pneumatic else None, topics.imu, topics.joint_states,
                         *(topics.trackers or {}).values()]
        self._receive_hz = {t.name: t.receive_hz for t in sensor_topics if t is not None and t.receive_hz}
        cmd = topics.desired_pressures if self._pneumatic else topics.joint_command
        self._commands = {cmd.name: cmd.type, topics.heartbeat.name: topics.heartbeat.type}
        self._cmd_topic_name = cmd.name
        self._cmd_rate_hz = float(cmd.rate_hz)
        self._hb_topic_name = topics.heartbeat.name
        self.limits = WatchdogLimits(
            stale_s=config.safety.stale_s, max_joint_jump_deg=config.safety.max_joint_jump_deg,
            max_position_error_m=max_position_error_m, pressure_error_kpa=pressure_error_kpa,
            pressure_error_s=pressure_error_s, check_freeze=check_freeze,
        )
        alpha = beta = None
        if self._pneumatic:
            p = m.params
            alpha = np.concatenate([p.alpha_plus_1_s, p.alpha_minus_1_s])
            beta = np.concatenate([p.beta_plus_1_s, p.beta_minus_1_s])
        self._lock = threading.RLock()
        self.watchdog = Watchdog(
            self.limits, {name: s[3] for name, s in self._sensors.items()}, m.joint_names, self._clock(),
            chamber_names=m.input_names if self._pneumatic else (), alpha_1_s=alpha, beta_1_s=beta,
            p_max_kpa=float(self._u_hi.max()) if self._pneumatic else math.inf,
            command_timeout_s=config.safety.heartbeat_timeout_s,
        )
        # newest decoded values
        self._poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._pose_stamps: dict[str, float] = {}
        self._q = np.full(n, np.nan)  # newest angles (NaN: unknown)
        self._q_good = np.zeros(n)  # last finite angle per joint (what read() reports)
        self._q_accepted = np.zeros(n)  # newest angles taken while the watchdog was not latched (the hold)
        self._qd = np.zeros(n)
        self._q_t: float | None = None  # local time of the newest angles
        self._p = np.zeros(2 * n if self._pneumatic else 0)
        self._p_seen = False
        self._unsolved: set[str] = set()  # trackers with a pose newer than the angles
        self._unsolved_since = 0.0
        self._frame_s = 1.0 / self._angle_rate_hz()  # the sensors' sample period
        self._vel = VelocityFilter(self._frame_s, min(_VELOCITY_CUTOFF_HZ, 0.4 / self._frame_s))
        self._vel_t: float | None = None
        # commands
        self._u = np.asarray(m.rest_input(), dtype=float).copy()  # what the robot was last sent
        self._u_sent_wall: float | None = self._clock()  # rate limiting starts from the rest input
        self._hold_q: np.ndarray | None = None  # the "hold" safe state, taken once per safe-state episode
        self._safe_held = False  # write_safe_state holds the plant until the next valid write
        self._heartbeat = 0
        self._pending = Fault.NONE
        self.t_s = 0.0
        self._steps = 0
        self._clock_offset_s = 0.0  # local clock minus the robot's, from /rosapi/get_time
        self._ros: Any = None
        self._subs: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._connected_once = False
        self._closed = False
        self.writes = 0
        self.safe_writes = 0
        self.last_write_perf: float | None = None
        self._safe_sent_s: float | None = None  # when the safe state first went out after a latch
        if connect:
            self.connect()

    def _angle_rate_hz(self) -> float:
        t = self.config.topics
        if t.imu is not None:
            return float(t.imu.rate_hz)
        if t.trackers:
            return float(min(x.rate_hz for x in t.trackers.values()))
        return float(t.joint_states.rate_hz)

    # -- connection ------------------------------------------------------------------
    @property
    def url(self) -> str:
        rb = self.config.rosbridge
        return f"ws://{rb.host}:{rb.port}"

    @property
    def connected(self) -> bool:
        return bool(self._ros is not None and self._ros.is_connected)

    def connect(self) -> None:
        """Connect, check the topics, subscribe, advertise, wait for the first samples.

        Raises:
            HardwareError: naming the topic and what was expected; the connection is
                closed first, so nothing stays half-connected.
        """
        import roslibpy

        rb = self.config.rosbridge
        timeout = float(rb.connect_timeout_s)
        ros = roslibpy.Ros(rb.host, rb.port)
        self._ros = ros
        try:
            try:
                ros.run(timeout=timeout)
            except Exception as err:  # RosTimeoutError, or a refused connection
                raise HardwareError(
                    f"no rosbridge server at {self.url}: nothing answered within {timeout:g} s "
                    f"(rosbridge.connect_timeout_s; is rosbridge_server running there?) [{err}]"
                ) from None
            try:
                topics = ros.get_topics()
            except Exception as err:  # noqa: BLE001 - a server without rosapi
                raise HardwareError(f"{self.url}: cannot list the topics through /rosapi/topics: {err}") from None
            wanted = {name: (s[0], s[2]) for name, s in self._sensors.items()}
            wanted.update({name: ("command", t) for name, t in self._commands.items()})
            for name, (role, type_) in wanted.items():
                if name not in topics:
                    raise HardwareError(
                        f"{self.url}: topic {name} ({role}, {type_}) is missing; the robot has "
                        f"{len(topics)} topics{': ' + ', '.join(sorted(topics)[:12]) if topics else ''}"
                    )
                try:
                    actual = ros.get_topic_type(name)
                except Exception as err:  # noqa: BLE001
                    raise HardwareError(f"{self.url}: cannot read the type of {name}: {err}") from None
                if not same_ros_type(str(actual), type_):
                    raise HardwareError(
                        f"{self.url}: topic {name} is of type {actual or '(unknown)'}, but the hardware file "
                        f"expects {type_} ({role})"
                    )
            self._sync_clock(ros)
            for name, (role, sensor, type_, _f) in self._sensors.items():
                hz = self._receive_hz.get(name)  # rosbridge's throttle_rate, ms between messages
                topic = roslibpy.Topic(ros, name, type_, queue_length=1,
                                       throttle_rate=0 if hz is None else max(1, int(round(1000.0 / hz))))
                topic.subscribe(self._callback(name, role, sensor))
                self._subs.append(topic)
            for name, type_ in self._commands.items():
                topic = roslibpy.Topic(ros, name, type_, queue_size=1)
                topic.advertise()
                self._pubs[name] = topic
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                with self._lock:
                    missing = [n for n, s in self.watchdog.topic_status(self._clock()).items() if s["messages"] == 0]
                    if not missing and not np.all(np.isfinite(self._q)):
                        missing = ["(finite joint angles from the sensors)"]
                if not missing:
                    break
                time.sleep(0.005)
            else:
                raise HardwareError(
                    f"{self.url}: no message within {timeout:g} s on {', '.join(missing)} "
                    "(the topic exists but nothing publishes on it)"
                )
        except BaseException:
            self._disconnect()
            raise
        ros.on("close", lambda *_: self._on_connection(False))
        ros.on("ready", lambda *_: self._on_connection(True))
        self._connected_once = True
        with self._lock:
            now = self._clock()
            self.watchdog.rearm(now)
            self._q_accepted = self._q_good.copy()  # what came up while the topics did is trusted now
            self._u_sent_wall = now
            if self._pneumatic:
                self._u = np.clip(self._p.copy(), self._u_lo, self._u_hi)  # rate limiting starts from here
        LOGGER.info("hardware %s connected at %s", self.info.name, self.url)

    def _sync_clock(self, ros: Any) -> None:
        """The offset of the local clock from the robot's (its stamps), by /rosapi/get_time."""
        try:
            t0 = self._clock()
            robot = ros.get_time()
            t1 = self._clock()
            robot_s = float(robot.secs) + float(robot.nsecs) * 1e-9
            self._clock_offset_s = 0.5 * (t0 + t1) - robot_s
        except Exception as err:  # noqa: BLE001 - without it, the stamps are taken as local
            LOGGER.warning("%s: no /rosapi/get_time (%s); taking the stamps as local time", self.url, err)
            self._clock_offset_s = 0.0

    def _on_connection(self, up: bool) -> None:
        if self._closed:
            return
        with self._lock:
            self.watchdog.connection(up, self._clock())
        if not up:
            LOGGER.error("hardware %s: lost the rosbridge connection to %s", self.info.name, self.url)

    def _disconnect(self) -> None:
        ros, self._ros = self._ros, None
        if ros is None:
            return
        # the server drops a client's subscriptions and advertisements with its connection;
        # only forget the callbacks here (an unsubscribe racing the close fails in Twisted)
        for topic in self._subs:
            ros.off(topic.name)
        self._subs, self._pubs = [], {}
        try:
            from twisted.internet import reactor

            reactor.callFromThread(ros.factory.stopTrying)  # no reconnection attempts
        except Exception:  # noqa: BLE001
            pass
        try:
            if ros.is_connected:
                ros.close(timeout=2.0)
        except Exception as err:  # noqa: BLE001
            LOGGER.warning("closing %s: %s", self.url, err)

    def close(self) -> None:
        """Unsubscribe, unadvertise and disconnect (idempotent). The robot's heartbeat
        watchdog puts it in its safe state once the heartbeats stop."""
        self._closed = True
        self._disconnect()

    def __enter__(self) -> "HardwarePlant":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sensors (roslibpy's thread) -----------------------------------------------
    def _callback(self, name: str, role: str, sensor: str | None) -> Callable[[dict], None]:
        def on_message(msg: dict) -> None:
            try:
                self._on_message(name, role, sensor, msg)
            except Exception:  # noqa: BLE001 - a malformed message must not kill the subscription
                LOGGER.exception("%s: cannot decode a message", name)
                with self._lock:
                    self.watchdog.message(name, self._clock(), [math.nan])
                    self._act_on_latch(self._clock())

        return on_message

    def _on_message(self, name: str, role: str, sensor: str | None, msg: dict) -> None:
        with self._lock:
            self._decode(name, role, sensor, msg)
            self._act_on_latch(self._clock())

    def _act_on_latch(self, now: float) -> None:
        """The moment the watchdog latches (a NaN, a jump, found as the message comes in;
        a stale topic, found at a read or a write), send the safe state at once, without
        waiting for the next write (lock held)."""
        if self._pubs and self._safe_sent_s is None and self.watchdog.latched:
            self._safe_sent_s = now
            self.safe_writes += 1
            self._publish(self._safe_command(), now)

    def _decode(self, name: str, role: str, sensor: str | None, msg: dict) -> None:
        recv = self._clock()
        stamp = _stamp_s(msg)
        stamp_local = None if stamp is None else stamp + self._clock_offset_s
        t = stamp_local if stamp_local is not None else recv
        with self._lock:
            if role == "pressures":
                raw = np.asarray(msg.get("data", []), dtype=float)
                self.watchdog.message(name, recv, raw)
                p = self.config.pressures_kpa(raw)
                if np.isfinite(p).all():
                    self._p = p
                    self._p_seen = True
                    self.watchdog.pressures(recv, p)
                    n = self.info.n_joints
                    self.watchdog.drive(recv, p[:n] - p[n:], _DRIVE_KPA)
                return
            if role == "trackers":
                pos, ori = msg["pose"]["position"], msg["pose"]["orientation"]
                position = np.array([pos["x"], pos["y"], pos["z"]], dtype=float)
                quat = np.array([ori["x"], ori["y"], ori["z"], ori["w"]], dtype=float)
                self.watchdog.message(name, recv, np.concatenate([position, quat]), stamp_local)
                self._poses[sensor] = (position, quat)
                self._pose_stamps[sensor] = t - self._clock_offset_s
                # the trackers publish one by one: solve once per frame, when each has a new
                # pose (consistent angles, a quarter of the work), or one tracker period after
                # the first new pose (a slow or lost tracker does not hold the others back)
                if not self._unsolved:
                    self._unsolved_since = recv
                self._unsolved.add(sensor)
                if len(self._unsolved) == len(self._kin.sensor_names) or recv - self._unsolved_since >= self._frame_s:
                    self._unsolved.clear()
                    self._angles_from_poses(t)
                return
            if role == "imu":
                ori = msg["orientation"]
                quat = np.array([ori["x"], ori["y"], ori["z"], ori["w"]], dtype=float)
                self.watchdog.message(name, recv, quat, stamp_local)
                self._poses["imu"] = (np.zeros(3), quat)
                self._pose_stamps["imu"] = t - self._clock_offset_s
                self._angles_from_poses(t)
                return
            # joint_states: by joint name, others ignored
            names = list(msg.get("name") or [])
            pos = list(msg.get("position") or [])
            vel = list(msg.get("velocity") or [])
            index = {j: i for i, j in enumerate(names)}
            q = np.array([float(pos[index[j]]) if j in index and index[j] < len(pos) else math.nan
                          for j in self.info.joint_names])
            qd = np.array([float(vel[index[j]]) if j in index and index[j] < len(vel) else math.nan
                           for j in self.info.joint_names])
            self.watchdog.message(name, recv, q, stamp_local)
            self._set_angles(t, q, qd if np.isfinite(qd).all() else None)

    def _angles_from_poses(self, t: float) -> None:
        assert self._kin is not None
        q = self._kin.joint_angles(self._poses, self.calibration)
        complete = len(self._poses) == len(self._kin.sensor_names)
        if complete and len(self._kin.sensor_names) > 1 and np.isfinite(q).all():
            self.watchdog.position_error(t, self._position_errors(q))
        self._set_angles(t, q, None)

    def _position_errors(self, q: np.ndarray) -> dict[str, float]:
        """Each tracker's distance from where ``q`` puts it, relative to the reference tracker."""
        assert self._kin is not None
        predicted = self._kin.poses(q)
        ref = self._kin.sensor_names[0]
        r_meas = matrix_from_quat(self._poses[ref][1])
        r_pred = matrix_from_quat(predicted[ref][1])
        if self.calibration is not None:
            r_meas = r_meas @ self.calibration.rotation(ref).T
        out = {}
        for s in self._kin.sensor_names[1:]:
            meas = r_meas.T @ (self._poses[s][0] - self._poses[ref][0])
            pred = r_pred.T @ (predicted[s][0] - predicted[ref][0])
            out[s] = float(np.linalg.norm(meas - pred))
        return out

    def _set_angles(self, t: float, q: np.ndarray, qd: np.ndarray | None) -> None:
        self.watchdog.joint_angles(t, q)
        good = np.isfinite(q)
        self._q = q
        self._q_good = np.where(good, q, self._q_good)
        if not self.watchdog.latched:  # the sample that latched it (a jump, a NaN) and later ones: never held
            self._q_accepted = np.where(good, q, self._q_accepted)
        self._q_t = t
        if qd is not None:
            self._qd = np.where(good, qd, 0.0)
            return
        # one filter update per sample period (trackers arrive one by one)
        if self._vel_t is None or t - self._vel_t >= 0.5 * self._vel.dt_s or not np.all(good):
            v = self._vel.update(t, q)
            self._vel_t = t
            self._qd = np.where(np.isfinite(v), v, 0.0)

    @property
    def sensor_stamps_s(self) -> dict[str, float]:
        """The robot-clock stamp (s) of each IMU / tracker pose behind the newest angles."""
        with self._lock:
            return dict(self._pose_stamps)

    @property
    def sample_stamp_s(self) -> float | None:
        """The robot-clock stamp (s) of the sensor message behind the newest angles."""
        with self._lock:
            return None if self._q_t is None else self._q_t - self._clock_offset_s

    # -- the plant interface ----------------------------------------------------------
    def read(self) -> Measurement:
        """The newest sensor sample at plant time ``t_s``; never raises. A joint without a
        finite angle holds its last finite one (zero velocity); the faults say why. A jumped
        sample is reported as it came, flagged SENSOR_JUMP (the hold never takes it)."""
        with self._lock:
            now = self._clock()
            if self.watchdog.check(now):
                self._act_on_latch(now)
            faults = self._pending | self._watchdog_faults()
            self._pending = Fault.NONE
            n = self.info.n_joints
            q = self._q_good.copy()
            qd = np.where(np.isfinite(self._q), self._qd, 0.0)
            pp, pm = (self._p[:n].copy(), self._p[n:].copy()) if self._pneumatic else (np.zeros(0), np.zeros(0))
            return Measurement(t_s=self.t_s, q_rad=q, qd_rad_s=qd, p_plus_kpa=pp, p_minus_kpa=pm, faults=faults)

    def _watchdog_faults(self) -> Fault:
        f = Fault.NONE
        for c in self.watchdog.latched_causes:
            f |= fault_of(c)
        return f

    def write(self, command: Command) -> WriteStatus:
        """Publish ``command`` (clamped, rate-limited) and a heartbeat; while the watchdog
        is latched, the safe state instead. Never raises: a command of the wrong size or
        with NaN/inf is rejected (the previous one is sent again). A valid command releases
        :meth:`write_safe_state`'s hold; its rate limit starts from the chambers' pressures."""
        with self._lock:
            now = self._clock()
            latched = self.watchdog.check(now)
            ok, message, faults = True, "", Fault.NONE
            try:
                u = np.asarray(command.u, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                u = None
                message = f"command is not numeric: {command.u!r}"
            if u is not None and u.size != self.info.n_inputs:
                message = f"command has {u.size} values; {self.info.name} takes {self.info.n_inputs}"
                u = None
            if u is not None and not np.all(np.isfinite(u)):
                bad = [self.info.input_names[i] for i in np.flatnonzero(~np.isfinite(u))]
                message = f"command has non-finite values for {', '.join(bad)}"
                u = None
            if u is None:
                ok, faults = False, Fault.REJECTED_COMMAND
                u = self._u.copy()
            if latched:
                target = self._safe_command()
                ok = False
                message = f"watchdog latched ({self.watchdog.reason}): safe state {self.safe_state} sent"
                self.safe_writes += 1
                if self._safe_sent_s is None:
                    self._safe_sent_s = now
            else:
                if ok or not self._safe_held:  # a rejected command keeps the e-stop's safe state
                    self._hold_q = None
                    if self._safe_held and self._pneumatic and self._p_seen:
                        self._u = np.clip(self._p.copy(), self._u_lo, self._u_hi)  # refill from what they hold
                    self._safe_held = False
                self._safe_sent_s = None
                target = np.clip(u, self._u_lo, self._u_hi)
                if not np.array_equal(target, u) and ok:
                    faults |= Fault.CLAMPED_COMMAND
                    message = "command clamped to the input / safety limits"
                if (self._pneumatic and self._p_seen and self._u_sent_wall is not None
                        and now - self._u_sent_wall > self.config.safety.heartbeat_timeout_s):
                    self._u = np.clip(self._p.copy(), self._u_lo, self._u_hi)  # what the chambers hold now
                if self._max_rate is not None and self._u_sent_wall is not None:
                    step = self._max_rate * min(max(now - self._u_sent_wall, 0.0), 0.02)
                    limited = np.clip(target, self._u - step, self._u + step)
                    if not np.array_equal(limited, target):
                        faults |= Fault.CLAMPED_COMMAND
                        message = message or f"command rate-limited to {self._max_rate:g} kPa/s"
                    target = limited
            self._pending |= faults
            self._publish(target, now)
            return WriteStatus(ok=ok, applied=target.copy(), faults=faults, message=message)

    def write_safe_state(self) -> WriteStatus:
        """Publish the safe state now with its heartbeat, past the rate limiter: every
        chamber 0 kPa (whatever ``safety.safe_state`` says for the watchdog), Baxter's q_des
        held at the newest position taken while the watchdog was not latched. The hold is
        taken once: until the next valid :meth:`write`, every call (and :meth:`keepalive`)
        sends the same safe state. Never raises."""
        with self._lock:
            now = self._clock()
            if self.watchdog.check(now) and self._safe_sent_s is None:
                self._safe_sent_s = now
            self._safe_held = True
            target = self._safe_command(vent=self._pneumatic)
            self.safe_writes += 1
            self._publish(target, now)
            kind = "vent" if self._pneumatic else "hold"
            return WriteStatus(ok=True, applied=target.copy(), message=f"safe state sent ({kind})")

    @property
    def write_period_s(self) -> float:
        """The command topic's period (``rate_hz`` of desired_pressures / joint_command)."""
        return 1.0 / self._cmd_rate_hz

    @property
    def heartbeat(self) -> int:
        """The heartbeat value sent with the newest command (+1 per command, mod 2**32): the
        robot sees it just before that command, so it numbers the commands in the order sent."""
        return self._heartbeat

    def keepalive(self) -> bool:
        """Send the held command again (and a heartbeat) when no write came for
        :attr:`write_period_s`; True if it did. For a loop that does not write every
        control period (open loop, paused): without it the robot's heartbeat watchdog
        (``safety.heartbeat_timeout_s``) puts it in its safe state. While the watchdog
        is latched, or :meth:`write_safe_state` holds, what goes out is the safe state."""
        with self._lock:
            if self._u_sent_wall is not None and self._clock() - self._u_sent_wall < self.write_period_s:
                return False
            if self._safe_held:
                self.write_safe_state()
            else:
                self.write(Command(self._u.copy()))
            return True

    def _safe_command(self, vent: bool | None = None) -> np.ndarray:
        """The safe state (lock held): 0 kPa on every chamber when ``vent`` (default:
        ``safety.safe_state`` says so), else a hold taken once until released: Baxter's
        q_des at the newest angles the watchdog accepted, a pneumatic arm's pressures last sent."""
        if vent is None:
            vent = self.safe_state == "vent"
        if vent:
            return np.zeros(self.info.n_inputs)
        if self._hold_q is None:
            held = self._u if self._pneumatic else self._q_accepted
            self._hold_q = np.clip(held.copy(), self._u_lo, self._u_hi)
        return self._hold_q.copy()

    def _publish(self, u: np.ndarray, now: float) -> None:
        self._u = u.copy()
        self._u_sent_wall = now
        self._heartbeat = (self._heartbeat + 1) % 2**32
        self.writes += 1
        if self._pneumatic:
            self.watchdog.command_sent(now, u)
        else:
            self.watchdog.drive(now, u, _DRIVE_RAD)
        if not self._pubs:
            return
        values = [float(v) for v in u]
        if self._pneumatic:
            msg = {"layout": {"dim": [{"label": "chambers", "size": len(values), "stride": len(values)}],
                              "data_offset": 0}, "data": values}
        else:
            msg = {"mode": 1, "command": values, "names": list(self.info.joint_names)}
        import roslibpy

        self.last_write_perf = time.perf_counter()
        # the heartbeat first: a robot that timed out takes commands again once it has one
        self._pubs[self._hb_topic_name].publish(roslibpy.Message({"data": self._heartbeat}))
        self._pubs[self._cmd_topic_name].publish(roslibpy.Message(msg))

    # -- faults -----------------------------------------------------------------------
    @property
    def fault_latched(self) -> bool:
        with self._lock:
            return self.watchdog.check(self._clock())

    def clear_fault(self) -> tuple[bool, str]:
        """Release the latched safe state: ``(True, "")``, or ``(False, why)`` while a
        cause persists. Control resumes at the next write, rate-limited from the safe
        state (0 kPa), so the chambers refill at ``max_pressure_rate_kpa_s``."""
        with self._lock:
            ok, why = self.watchdog.clear(self._clock())
            if ok:
                self._safe_sent_s = None
                if not self._safe_held:  # the e-stop's hold stays where it is
                    self._hold_q = None
                LOGGER.info("hardware %s: watchdog fault cleared", self.info.name)
            return ok, why

    def hardware_status(self) -> dict:
        """For the console: connection, watchdog state and reason, per-topic rates, ages
        and latencies (receive minus stamp), the commands sent."""
        with self._lock:
            now = self._clock()
            latched = self.watchdog.check(now)
            return {
                "plant": self.info.name,
                "url": self.url,
                "connected": self.connected,
                "fault": latched,
                "reason": self.watchdog.reason,
                "causes": [
                    {"kind": c.kind, "what": c.what, "detail": c.detail, "since_s": c.since_s,
                     "fault": fault_of(c).name} for c in self.watchdog.latched_causes
                ],
                "persisting": [c.text() for c in self.watchdog.causes(now)],
                "latched_at_s": self.watchdog.latched_at_s,
                "safe_state": self.safe_state,
                "safe_state_sent_at_s": self._safe_sent_s,
                "topics": self.watchdog.topic_status(now),
                "clock_offset_ms": round(self._clock_offset_s * 1e3, 3),
                "commands": {"writes": self.writes, "safe_writes": self.safe_writes, "heartbeat": self._heartbeat,
                             "last": [float(v) for v in self._u]},
                "fault_events": self.watchdog.events,
                "limits": {"stale_s": self.limits.stale_s, "max_joint_jump_deg": self.limits.max_joint_jump_deg,
                           "max_position_error_m": self.limits.max_position_error_m,
                           "pressure_error_kpa": self.limits.pressure_error_kpa},
            }

    def format_status(self) -> str:
        """:meth:`hardware_status` as a few lines for a terminal or a notification."""
        s = self.hardware_status()
        lines = [f"{s['plant']} at {s['url']}: {'connected' if s['connected'] else 'NOT CONNECTED'}, "
                 + (f"FAULT ({s['safe_state']}): {s['reason']}" if s["fault"] else "ok")]
        for name, t in s["topics"].items():
            lat = t["latency_ms"]
            lines.append(f"  {name}: {t['rate_hz']:.0f} Hz, age {t['age_ms']} ms"
                         + (f", latency p50 {lat['p50']} ms max {lat['max']} ms" if lat else ""))
        return "\n".join(lines)

    # -- what the console's loop uses of a simulator ----------------------------------
    @property
    def dt_s(self) -> float:
        return self._dt_s

    def step(self) -> None:
        """Advance the plant clock by ``dt_s``. No physics: the robot moves on its own;
        the console calls this once per ``dt_s`` of wall-clock time."""
        self._steps += 1
        self.t_s = self._steps * self._dt_s

    def advance(self, duration_s: float) -> None:
        """``round(duration_s / dt_s)`` clock steps (no waiting, no physics)."""
        for _ in range(int(round(duration_s / self._dt_s))):
            self.step()

    @property
    def u(self) -> np.ndarray:
        """The input last sent to the robot."""
        with self._lock:
            return self._u.copy()

    @property
    def payload_kg(self) -> float:
        return 0.0

    def rest_input(self) -> np.ndarray:
        """The model's input that holds the arm at rest at q = 0."""
        return np.asarray(self.model.rest_input(), dtype=float)

    def set_payload(self, payload_kg: float) -> None:
        """Only 0 is accepted: a real arm's payload is attached by hand."""
        if payload_kg != 0:
            raise ValueError("a real arm's payload is attached by hand")

    def reset(self) -> None:
        """Plant clock back to 0, filters and watchdog samples forgotten (the latch
        stays). Never moves the robot."""
        with self._lock:
            self._steps = 0
            self.t_s = 0.0
            self._vel.reset()
            self._vel_t = None
            self._qd = np.zeros(self.info.n_joints)
            self.watchdog.reset(self._clock())
            self._pending = Fault.NONE
