"""A stand-in for the lab's robots: the rosbridge server they would run, over the simulator.

softarm drives the real arms through rosbridge (the ``roslibpy`` client, JSON over a
WebSocket). :class:`HardwareEmulator` serves that same protocol on 127.0.0.1, backed by
a :class:`~plant.simulator.SimulatedPlant` integrated in real time (1 kHz physics) in
its own thread, so the hardware bridge, its decoding and its fault handling can be
tested end to end without a robot and without ROS:

* it publishes the robot's sensor topics as the robot does: raw chamber pressures
  (``std_msgs/Float64MultiArray`` in raw sensor units, through the inverse of the
  config's calibration), the Grub's IMU (``sensor_msgs/Imu``), one
  ``geometry_msgs/PoseStamped`` per Vive tracker on King Louie (poses, not joint
  angles: the bridge must solve for the angles), Baxter's ``sensor_msgs/JointState``;
* it applies the desired pressures (``std_msgs/Float64MultiArray``, kPa, in the order
  of ``PlantInfo.input_names``) or Baxter's joint command through
  :meth:`SimulatedPlant.write`, as the valves / the robot's low level would, and keeps
  the last :data:`COMMAND_LOG_LENGTH` of them with their arrival times
  (:meth:`HardwareEmulator.commands_after`: what did the robot receive after time T);
* it watches the heartbeat (``std_msgs/UInt32``) as the robot's watchdog would: once
  heartbeats have started, one older than ``safety.heartbeat_timeout_s`` is reported
  (log, :meth:`HardwareEmulator.stats`) and puts the robot in its ``safety.safe_state``
  (the pneumatic arms vent, Baxter holds) until the heartbeat resumes;
* it injects faults on request (:meth:`HardwareEmulator.inject`, or a JSON string
  published on ``/emulator/fault``): drop a topic, freeze it, jump a pose or a joint
  angle, leak a chamber, delay messages, NaN values. The simulator has no leak hook; a leak is
  emulated by bleeding the chamber's commanded pressure by ``leak * p / beta`` every
  physics step, which is exactly an extra ``-leak * p`` in its pressure dynamics
  (Eq 3.12) as long as the bled command stays within the valve range.

Rates are honest rather than nominal: Python does not quite sustain JSON at the
boards' 1 kHz, so each sensor topic is published at its configured rate capped at
``max_publish_hz`` (one sample per message, the newest physics sample; see
:data:`DEFAULT_MAX_PUBLISH_HZ` for what was measured), and
:meth:`HardwareEmulator.stats` reports the rates actually achieved. Stamps are the
wall clock of the sample (the emulator's start time plus plant time), so a client on
the same machine can measure its latency; :meth:`HardwareEmulator.truth` gives the
simulator's true joint angles for a stamp.

The protocol subset (rosbridge v2, JSON only): ``advertise``, ``unadvertise``,
``publish``, ``subscribe`` (``throttle_rate`` honoured, ``queue_length`` accepted),
``unsubscribe``, ``call_service`` for ``/rosapi/topics``, ``/rosapi/topic_type`` and
``/rosapi/get_time``, ``set_level``; anything else (malformed JSON, an unknown op, a
publish on a topic the client did not advertise, a type mismatch, compression other
than ``none``, binary frames) is answered with an ``op: status`` message of level
``error`` and the connection goes on.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from plant.hardware.config import same_ros_type
from plant.hardware.kinematics import matrix_from_quat
from plant.interface import Command, InputKind
from plant.simulator import SimConfig, SimulatedPlant

if TYPE_CHECKING:
    from plant.hardware.config import HardwareConfig

__all__ = [
    "COMMAND_LOG_LENGTH",
    "DEFAULT_MAX_PUBLISH_HZ",
    "FAULT_TOPIC",
    "FAULT_KINDS",
    "EmulatorError",
    "HardwareEmulator",
    "default_config_path",
    "load_config",
]

LOGGER = logging.getLogger(__name__)

DEFAULT_MAX_PUBLISH_HZ = 500.0
"""Cap on each sensor topic's publish rate; the physics still runs at 1 kHz and each
message carries the newest physics sample. Measured on the 2-core development machine
with one roslibpy client in another process (King Louie: pressures plus four trackers
at 120 Hz): at 500 Hz the pressures arrive at 499-500 Hz for 28 % of a core; asking for
the boards' 1 kHz gives 985-998 Hz (ticks skipped when the loop runs late) for 36 %,
which is not quite sustained and leaves less for the console and the bridge sharing the
machine. ``max_publish_hz=1000`` (``--max-rate 1000``) asks for it anyway; the rates
achieved are in :meth:`HardwareEmulator.stats`."""

FAULT_TOPIC = "/emulator/fault"
"""The topic (``std_msgs/String``, JSON in ``data``) that injects faults at run time."""

FAULT_KINDS = ("drop", "freeze", "jump", "leak", "delay", "nan", "clear")
"""What :meth:`HardwareEmulator.inject` knows (``clear`` removes all faults)."""

SENSOR_ROLES = ("pressures", "imu", "trackers", "joint_states")
COMMAND_ROLES = ("desired_pressures", "joint_command", "heartbeat")
_HISTORY_S = 10.0  # how long truth() remembers the true joint angles
_STATUS_LEVELS = {"none": 0, "error": 1, "warning": 2, "info": 3}
_GRAVITY_M_S2 = 9.80665
_CLIENT_QUEUE = 1000  # messages waiting per client before the oldest is dropped

COMMAND_LOG_LENGTH = 4096
"""Commands :meth:`HardwareEmulator.commands_after` remembers (the newest; 13 s at 300 Hz)."""


class EmulatorError(RuntimeError):
    """The emulator cannot start (port in use, config that does not fit the plant)."""


# -- config access --------------------------------------------------------------------
EXAMPLES_DIR = Path(__file__).resolve().parent / "examples"


def default_config_path(plant: str) -> Path:
    """The shipped example hardware file of ``plant``: ``plant/hardware/examples/<plant>.toml``."""
    return EXAMPLES_DIR / f"{plant}.toml"


def load_config(path: str | Path) -> "HardwareConfig":
    """:func:`plant.hardware.config.load_hardware_config` (raises its
    ``HardwareConfigError``, a ValueError naming the file and the key)."""
    from plant.hardware.config import load_hardware_config

    return load_hardware_config(path)


@dataclass
class _TopicState:
    """One sensor topic the emulator publishes, and what it has published."""

    name: str
    role: str
    type: str
    configured_hz: float
    target_hz: float
    sensor: str | None = None  # tracker / IMU name for SensorKinematics
    frame_id: str = ""
    published: int = 0  # messages produced (whether or not anyone subscribes)
    sent: int = 0  # copies handed to subscribed clients
    skipped: int = 0  # ticks lost because the loop ran late
    first_s: float | None = None
    last_s: float | None = None
    last_msg: dict | None = None
    delayed: collections.deque = field(default_factory=collections.deque)  # (release time, text)
    drain_scheduled: bool = False

    def achieved_hz(self) -> float:
        if self.first_s is None or self.last_s is None or self.published < 2 or self.last_s <= self.first_s:
            return 0.0
        return (self.published - 1) / (self.last_s - self.first_s)


@dataclass
class _Sample:
    """What the sensors saw at one physics instant (the newest is published)."""

    stamp_ns: int  # wall clock of the measurement (start wall clock + plant time)
    t_s: float  # plant time of the measurement
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    p_kpa: np.ndarray  # [p+, p-], empty for Baxter


class _Client:
    """One WebSocket connection: its subscriptions, advertisements and send queue."""

    def __init__(self, ws: Any, number: int) -> None:
        self.ws = ws
        self.number = number
        self.subscriptions: dict[str, dict[str, dict]] = collections.defaultdict(dict)  # topic -> id -> sub
        self.advertised: dict[str, str] = {}  # topic -> type
        self.level = _STATUS_LEVELS["error"]  # rosbridge's default status level
        self.queue: collections.deque[str] = collections.deque()
        self.wakeup = asyncio.Event()
        self.dropped = 0

    def enqueue(self, text: str) -> None:
        if len(self.queue) >= _CLIENT_QUEUE:
            self.queue.popleft()
            self.dropped += 1
        self.queue.append(text)
        self.wakeup.set()


# -- message helpers ------------------------------------------------------------------
def _nan_like(value: Any) -> Any:
    """``value`` with every number replaced by NaN (strings and ints of headers kept)."""
    if isinstance(value, dict):
        return {k: (v if k in ("header", "layout", "name", "frame_id") else _nan_like(v)) for k, v in value.items()}
    if isinstance(value, list):
        return [_nan_like(v) for v in value]
    if isinstance(value, float):
        return math.nan
    return value


class HardwareEmulator:
    """A rosbridge server that behaves like one of the lab's robots (module docstring).

    Args:
        plant: "grub", "king-louie" or "baxter".
        config: the robot's hardware config (:func:`plant.hardware.config.load_hardware_config`):
            topic names, types and rates by role, the pressure calibration.
        port: TCP port on 127.0.0.1; 0 lets the OS pick (see :attr:`port` after start).
        seed: seed of the simulator's sensor noise.
        sim_config: how the simulated arm differs from the nominal one (sensor noise,
            latency, payload, initial angles); default: the nominal arm at rest, no noise.
        max_publish_hz: cap on every sensor topic's publish rate (:data:`DEFAULT_MAX_PUBLISH_HZ`).
        heartbeat_timeout_s: a heartbeat older than this is stale; default: the
            config's ``safety.heartbeat_timeout_s``.
        ros_version: header stamps as ROS 1 (``secs``, ``nsecs``, and ``seq``) or ROS 2
            (``sec``, ``nanosec``) write them.
        host: interface to listen on (loopback unless you know why not).

    Raises:
        EmulatorError: ``config`` is for another plant.
    """

    def __init__(
        self,
        plant: str,
        config: "HardwareConfig",
        port: int = 0,
        seed: int = 0,
        *,
        sim_config: SimConfig | None = None,
        max_publish_hz: float = DEFAULT_MAX_PUBLISH_HZ,
        heartbeat_timeout_s: float | None = None,
        ros_version: int = 1,
        host: str = "127.0.0.1",
    ) -> None:
        if not (max_publish_hz > 0 and math.isfinite(max_publish_hz)):
            raise ValueError(f"max_publish_hz must be positive and finite, got {max_publish_hz!r}")
        if config.plant != plant:
            raise EmulatorError(f"hardware config {config.path or ''} is for {config.plant!r}, not {plant!r}")
        if ros_version not in (1, 2):
            raise ValueError(f"ros_version must be 1 or 2, got {ros_version!r}")
        self.plant_name = plant
        self.config = config
        self.host = host
        self._requested_port = int(port)
        self.seed = int(seed)
        self.max_publish_hz = float(max_publish_hz)
        self.sim = SimulatedPlant.create(plant, config=sim_config or SimConfig(), seed=seed)
        self.info = self.sim.info
        self._pneumatic = self.info.input_kind is InputKind.PRESSURE
        if heartbeat_timeout_s is None:
            heartbeat_timeout_s = config.safety.heartbeat_timeout_s
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.safe_state = config.safety.safe_state or ("vent" if self._pneumatic else "hold")
        self._ros_version = int(ros_version)
        self._kinematics = None
        self._sensor_topics: dict[str, _TopicState] = {}
        self._command_topics: dict[str, tuple[str, str]] = {}  # topic -> (role, type)
        self._build_topics()

        self._lock = threading.Lock()  # guards the simulator, the leak terms and the samples
        self._stop = threading.Event()
        self._latest: _Sample | None = None
        self._history: collections.deque[tuple[int, np.ndarray]] = collections.deque(
            maxlen=int(_HISTORY_S / self.sim.dt_s)
        )
        self._leaks = np.zeros(self.info.n_inputs)  # leak coefficient per chamber, 1/s
        self._u_cmd = self.sim.u  # what the client asked for (the leak acts on top)
        self._physics_thread: threading.Thread | None = None
        self._loop_thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: Any = None
        self._port: int | None = None
        self._clients: set[_Client] = set()
        self._client_count = 0
        self._faults: list[dict] = []
        self._fault_ids = 0
        self._start_wall_ns = 0
        self._start_perf = 0.0
        self._overruns = 0
        self._errors_sent = 0
        self._commands = {"received": 0, "rejected": 0, "last_perf": None, "last_message": ""}
        # (arrival perf_counter, heartbeat value before it, input asked for or None, applied)
        self._command_log: collections.deque[tuple[float, int | None, tuple[float, ...] | None, bool]] = (
            collections.deque(maxlen=COMMAND_LOG_LENGTH))
        self._command_log_lock = threading.Lock()
        self._heartbeat = {"received": 0, "last_value": None, "last_perf": None, "stale": False,
                           "stale_events": 0, "out_of_order": 0}

    # -- topics -----------------------------------------------------------------------
    def _build_topics(self) -> None:
        """The sensor topics to publish and the command topics to consume, from the
        config's ``[topics]`` (trackers: one topic per sensor, keyed by its name)."""
        topics = self.config.topics
        cap = self.max_publish_hz
        for role in SENSOR_ROLES:
            spec = getattr(topics, role)
            if spec is None:
                continue
            entries = spec.items() if isinstance(spec, dict) else [("imu" if role == "imu" else None, spec)]
            for sensor, t in entries:
                # a PoseStamped is expressed in a frame (the URDF's base); an Imu in its own
                frame_id = {"trackers": "world", "imu": "imu", "joint_states": ""}.get(role, "")
                self._sensor_topics[t.name] = _TopicState(
                    name=t.name, role=role, type=t.type, configured_hz=float(t.rate_hz),
                    target_hz=min(float(t.rate_hz), cap), sensor=sensor, frame_id=frame_id,
                )
        for role in COMMAND_ROLES:
            t = getattr(topics, role)
            if t is not None:
                self._command_topics[t.name] = (role, t.type)
        self._command_topics[FAULT_TOPIC] = ("fault", "std_msgs/String")
        if any(t.role in ("trackers", "imu") for t in self._sensor_topics.values()):
            from plant.hardware.kinematics import SensorKinematics

            self._kinematics = SensorKinematics.for_plant(self.plant_name, self.config)

    def topic_names(self) -> dict[str, str]:
        """Every topic the emulator publishes or consumes, name -> message type."""
        names = {t.name: t.type for t in self._sensor_topics.values()}
        names.update({name: type_ for name, (_role, type_) in self._command_topics.items()})
        return names

    # -- lifecycle --------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The TCP port it listens on (after :meth:`start`)."""
        if self._port is None:
            raise EmulatorError("the emulator is not started")
        return self._port

    @property
    def url(self) -> str:
        """``ws://host:port``, what ``roslibpy.Ros(host, port)`` connects to."""
        return f"ws://{self.host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> "HardwareEmulator":
        """Start the physics thread and the server; returns once it listens.

        Raises:
            EmulatorError: the port is taken, or the server did not come up in time.
        """
        if self._loop_thread is not None or self._port is not None:
            raise EmulatorError("an emulator starts once (its plant time runs on); make a new one")
        self._stop.clear()
        self._start_wall_ns = time.time_ns()
        self._start_perf = time.perf_counter()
        self._record_sample()
        self._physics_thread = threading.Thread(target=self._physics, name="emulator-physics", daemon=True)
        self._physics_thread.start()
        ready = threading.Event()
        failure: list[BaseException] = []
        self._loop_thread = threading.Thread(
            target=self._run_loop, args=(ready, failure), name="emulator-rosbridge", daemon=True
        )
        self._loop_thread.start()
        if not ready.wait(timeout_s):
            self.stop()
            raise EmulatorError(f"the rosbridge server did not start within {timeout_s} s")
        if failure:
            self.stop()
            err = failure[0]
            if isinstance(err, OSError):
                raise EmulatorError(f"cannot listen on {self.host}:{self._requested_port}: {err.strerror or err}") from err
            raise EmulatorError(f"the rosbridge server failed to start: {err}") from err
        LOGGER.info("hardware emulator for %s listening on %s", self.plant_name, self.url)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop publishing, close every connection and the listening socket, stop the physics."""
        self._stop.set()
        loop = self._loop
        if loop is not None and self._loop_thread is not None and loop.is_running():
            fut = asyncio.run_coroutine_threadsafe(self._shutdown(), loop)
            try:
                fut.result(timeout_s)
            except Exception as err:  # noqa: BLE001 - shutting down: report, go on
                LOGGER.warning("emulator shutdown: %s", err)
            loop.call_soon_threadsafe(loop.stop)
        for thread in (self._loop_thread, self._physics_thread):
            if thread is not None:
                thread.join(timeout_s)
        self._loop_thread = self._physics_thread = None
        self._loop = None

    def __enter__(self) -> "HardwareEmulator":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- physics ----------------------------------------------------------------------
    def _physics(self) -> None:
        """Integrate the plant so that plant time follows the wall clock (1 ms steps;
        steps are batched when the thread wakes late, never skipped unless it fell more
        than a second behind, which is counted in ``overruns``)."""
        dt = self.sim.dt_s
        while not self._stop.is_set():
            elapsed = time.perf_counter() - self._start_perf
            with self._lock:
                behind = int(math.floor(elapsed / dt + 1e-9)) - int(round(self.sim.t_s / dt))
                if behind > int(1.0 / dt):  # starved for over a second: give up on catching up
                    self._overruns += 1
                    self._start_perf += (behind - 1) * dt
                    behind = 1
                for _ in range(behind):
                    self._step_once()
                if behind:
                    self._record_sample()
            next_t = self._start_perf + (math.floor(elapsed / dt) + 1) * dt
            delay = next_t - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)

    def _step_once(self) -> None:
        """One physics step; a leaking chamber's valve input is bled by ``leak * p / beta``,
        which is exactly an extra ``-leak * p`` in its first-order pressure dynamics
        (Eq 3.12) while the bled input stays within the valve's range (0 .. p_max)."""
        if self._pneumatic and np.any(self._leaks):
            n = self.info.n_joints
            p = self.sim.state[2 * n:]
            params = self.sim.true_model.params
            beta = np.concatenate([params.beta_plus_1_s, params.beta_minus_1_s])
            self.sim.write(Command(self._u_cmd - self._leaks * p / beta))
        self.sim.step()
        n = self.info.n_joints
        stamp = self._start_wall_ns + int(round(self.sim.t_s * 1e9))
        self._history.append((stamp, self.sim.state[n:2 * n]))

    def _record_sample(self) -> None:
        m = self.sim.read()
        p = np.concatenate([m.p_plus_kpa, m.p_minus_kpa])
        self._latest = _Sample(
            stamp_ns=self._start_wall_ns + int(round(m.t_s * 1e9)), t_s=m.t_s,
            q_rad=m.q_rad, qd_rad_s=m.qd_rad_s, p_kpa=p,
        )
        if not self._history:
            n = self.info.n_joints
            self._history.append((self._latest.stamp_ns, self.sim.state[n:2 * n]))

    def truth(self, stamp: int | float | dict) -> np.ndarray | None:
        """The simulator's true joint angles at a published sample's stamp.

        ``stamp`` is a header stamp (``{"secs", "nsecs"}`` or ``{"sec", "nanosec"}``),
        nanoseconds (int) or seconds (float) of the wall clock; the last 10 s are kept.
        Returns None for a stamp outside them. Meant for tests and for checking a
        bridge's decoding against the ground truth.
        """
        if isinstance(stamp, dict):
            secs = stamp.get("secs", stamp.get("sec", 0))
            nsecs = stamp.get("nsecs", stamp.get("nanosec", 0))
            stamp_ns = int(secs) * 1_000_000_000 + int(nsecs)
        elif isinstance(stamp, float):
            stamp_ns = int(round(stamp * 1e9))
        else:
            stamp_ns = int(stamp)
        with self._lock:
            history = list(self._history)
        stamps = [s for s, _ in history]
        i = bisect.bisect_left(stamps, stamp_ns)
        for j in (i, i - 1):  # the nearest step within half a step
            if 0 <= j < len(stamps) and abs(stamps[j] - stamp_ns) <= 500_000:
                return history[j][1].copy()
        return None

    def sim_u(self) -> np.ndarray:
        """The input the simulated valves apply now (desired pressures, kPa / q_des, rad)."""
        with self._lock:
            return self.sim.u

    def sim_state(self) -> np.ndarray:
        """The simulator's true state now: ``[qd, q, p+, p-]`` (Eq 3.14; Baxter ``[qd, q]``)."""
        with self._lock:
            return self.sim.state

    def last_command_perf(self) -> float | None:
        """``time.perf_counter()`` when the newest command arrived (None before one)."""
        return self._commands["last_perf"]

    def commands_after(self, perf_s: float, limit: int | None = 1) -> list[dict]:
        """The desired-pressure / joint-command messages that arrived after ``perf_s``
        (``time.perf_counter()``, the same system-wide monotonic clock in every process on
        Linux), oldest first, at most ``limit`` (None: all the log still holds, the newest
        :data:`COMMAND_LOG_LENGTH`). Each is ``{"perf_s", "heartbeat", "u", "applied"}``:
        its arrival time, the heartbeat value received just before it (the bridge sends
        one with every command, so it numbers the commands in the order sent), the input
        it asked for in the order of ``PlantInfo.input_names`` (None: not decodable, or
        refused undecoded while the heartbeat was stale) and whether the robot applied it.
        """
        with self._command_log_lock:
            log = list(self._command_log)
        first = len(log)
        while first > 0 and log[first - 1][0] > perf_s:  # arrivals are in order: scan back from the newest
            first -= 1
        picked = log[first:] if limit is None else log[first:first + int(limit)]
        return [{"perf_s": t, "heartbeat": hb, "u": None if u is None else list(u), "applied": ok}
                for t, hb, u, ok in picked]

    def _log_command(self, perf_s: float, u: np.ndarray | None, applied: bool) -> None:
        entry = (perf_s, self._heartbeat["last_value"], None if u is None else tuple(float(v) for v in u), applied)
        with self._command_log_lock:
            self._command_log.append(entry)

    # -- faults -----------------------------------------------------------------------
    def inject(self, fault: dict) -> dict:
        """Inject one fault; returns it as stored (with an ``id``).

        ``fault`` is a dict with ``"fault"`` one of :data:`FAULT_KINDS` and:

        * ``drop``: ``topic``; the topic stops publishing.
        * ``freeze``: ``topic``; the topic repeats its last message (fresh stamps).
        * ``jump``: ``topic`` (a pose topic), ``offset_m`` [dx, dy, dz]; or ``topic``
          (Baxter's joint states), ``joint`` (a joint name or index, default the first)
          and ``offset_rad`` (default 0.7, 40 deg): the next message carries the offset
          (with ``duration_s``: every message until then); the arm itself does not move.
        * ``leak``: ``chamber`` (an input name such as ``"grub_joint/p_des_plus"`` or
          an index into ``PlantInfo.input_names``), ``leak_1_s`` (default 2.0): the
          chamber loses ``leak_1_s * p`` kPa/s on top of its valve dynamics.
        * ``delay``: ``topic`` (or ``"*"`` for every sensor topic), ``delay_s``:
          its messages reach the clients that much later (a latency queue).
        * ``nan``: ``topic``; every number in its messages becomes NaN.
        * ``clear``: removes every fault (as :meth:`clear_faults`).

        Every fault but ``jump`` lasts ``duration_s`` seconds, or until cleared
        when it is absent or null.

        Raises:
            ValueError: an unknown fault, topic or chamber, or a bad parameter.
        """
        if not isinstance(fault, dict):
            raise ValueError(f"a fault is a JSON object, got {type(fault).__name__}")
        kind = fault.get("fault")
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; known: {', '.join(FAULT_KINDS)}")
        if kind == "clear":
            self.clear_faults()
            return {"fault": "clear"}
        duration = fault.get("duration_s")
        if duration is not None:
            duration = float(duration)
            if not (duration > 0 and math.isfinite(duration)):
                raise ValueError(f"duration_s must be positive, got {fault.get('duration_s')!r}")
        stored: dict[str, Any] = {"fault": kind, "duration_s": duration}
        if kind == "leak":
            if not self._pneumatic:
                raise ValueError(f"{self.plant_name} has no pressure chambers to leak")
            stored["chamber"] = self._chamber_index(fault.get("chamber"))
            rate = float(fault.get("leak_1_s", 2.0))
            if not (rate > 0 and math.isfinite(rate)):
                raise ValueError(f"leak_1_s must be positive, got {fault.get('leak_1_s')!r}")
            stored["leak_1_s"] = rate
        else:
            topic = fault.get("topic")
            if kind == "delay" and topic == "*":
                pass
            elif topic not in self._sensor_topics:
                raise ValueError(
                    f"{kind}: unknown sensor topic {topic!r}; known: {', '.join(sorted(self._sensor_topics))}"
                )
            stored["topic"] = topic
            if kind == "jump":
                role = self._sensor_topics[topic].role
                if role == "trackers":
                    offset = np.asarray(fault.get("offset_m", [0.1, 0.0, 0.0]), dtype=float).reshape(-1)
                    if offset.size != 3 or not np.all(np.isfinite(offset)):
                        raise ValueError(f"jump: offset_m must be 3 finite numbers, got {fault.get('offset_m')!r}")
                    stored["offset_m"] = offset.tolist()
                elif role == "joint_states":
                    stored["joint"] = self._joint_index(fault.get("joint", 0))
                    offset_rad = fault.get("offset_rad", 0.7)
                    if isinstance(offset_rad, bool) or not isinstance(offset_rad, (int, float)) \
                            or not math.isfinite(offset_rad):
                        raise ValueError(f"jump: offset_rad must be a finite number, got {offset_rad!r}")
                    stored["offset_rad"] = float(offset_rad)
                else:
                    raise ValueError(f"jump: {topic} is not a pose topic or a joint-state topic")
                stored["pending"] = True
            if kind == "delay":
                delay = float(fault.get("delay_s", 0.1))
                if not (0 < delay <= 10 and math.isfinite(delay)):
                    raise ValueError(f"delay: delay_s must be in (0, 10], got {fault.get('delay_s')!r}")
                stored["delay_s"] = delay
        now = time.perf_counter()
        with self._lock:
            self._fault_ids += 1
            stored["id"] = self._fault_ids
            stored["since_perf"] = now
            stored["until_perf"] = None if duration is None else now + duration
            self._faults.append(stored)
            self._update_leaks()
        LOGGER.info("fault injected: %s", {k: v for k, v in stored.items() if not k.endswith("_perf")})
        return {k: v for k, v in stored.items() if not k.endswith("_perf")}

    def clear_faults(self) -> None:
        """Remove every fault now (a leaking chamber stops leaking)."""
        with self._lock:
            self._faults.clear()
            self._update_leaks()

    def _joint_index(self, joint: Any) -> int:
        names = self.info.joint_names
        if isinstance(joint, int) and not isinstance(joint, bool) and 0 <= joint < len(names):
            return joint
        if isinstance(joint, str) and joint in names:
            return names.index(joint)
        raise ValueError(f"jump: unknown joint {joint!r}; give an index 0..{len(names) - 1} or one of {names}")

    def _chamber_index(self, chamber: Any) -> int:
        names = self.info.input_names
        if isinstance(chamber, bool):
            chamber = None
        if isinstance(chamber, int) and 0 <= chamber < len(names):
            return chamber
        if isinstance(chamber, str) and chamber in names:
            return names.index(chamber)
        raise ValueError(f"leak: unknown chamber {chamber!r}; give an index 0..{len(names) - 1} or one of {names}")

    def _active_faults(self, topic: str | None = None, kind: str | None = None) -> list[dict]:
        """Faults in force now (expired ones are removed); caller holds no lock."""
        now = time.perf_counter()
        with self._lock:
            expired = [f for f in self._faults if f["until_perf"] is not None and now >= f["until_perf"]]
            if expired:
                self._faults = [f for f in self._faults if f not in expired]
                self._update_leaks()
            return [
                f for f in self._faults
                if (kind is None or f["fault"] == kind) and (topic is None or f.get("topic") in (topic, "*"))
            ]

    def _update_leaks(self) -> None:
        """Recompute the leak coefficients from the faults (lock held)."""
        leaks = np.zeros(self.info.n_inputs)
        for f in self._faults:
            if f["fault"] == "leak":
                leaks[f["chamber"]] += f["leak_1_s"]
        had_leak = bool(np.any(self._leaks))
        self._leaks = leaks
        if had_leak and not np.any(leaks):
            self.sim.write(Command(self._u_cmd))  # the valves hold the client's command again

    # -- statistics -------------------------------------------------------------------
    def stats(self) -> dict:
        """What the emulator has done: per sensor topic the messages published and the
        rate achieved (against the configured and the capped target), the commands and
        heartbeats received and their ages, the physics' real-time tracking, the
        clients and the faults in force."""
        now = time.perf_counter()
        elapsed = now - self._start_perf if self._start_perf else 0.0
        topics = {
            t.name: {
                "role": t.role, "type": t.type, "configured_hz": t.configured_hz, "target_hz": t.target_hz,
                "published": t.published, "sent": t.sent, "skipped_ticks": t.skipped,
                "achieved_hz": round(t.achieved_hz(), 2),
            }
            for t in self._sensor_topics.values()
        }

        def age(perf: float | None) -> float | None:
            return None if perf is None else now - perf

        clients = list(self._clients)  # the loop thread adds and removes them
        with self._lock:
            t_sim = self.sim.t_s
            faults = [{k: v for k, v in f.items() if not k.endswith("_perf")} for f in self._faults]
        hb = self._heartbeat
        hb_age = age(hb["last_perf"])
        return {
            "plant": self.plant_name,
            "url": self.url if self._port is not None else None,
            "uptime_s": elapsed,
            "topics": topics,
            "commands": {
                "received": self._commands["received"], "rejected": self._commands["rejected"],
                "last_age_s": age(self._commands["last_perf"]), "last_message": self._commands["last_message"],
            },
            "heartbeat": {
                "received": hb["received"], "last_value": hb["last_value"], "age_s": hb_age,
                "timeout_s": self.heartbeat_timeout_s,
                "stale": hb["stale"], "safe_state": self.safe_state,
                "stale_events": hb["stale_events"], "out_of_order": hb["out_of_order"],
            },
            "physics": {
                "t_s": t_sim, "lag_s": max(0.0, elapsed - t_sim), "overruns": self._overruns,
                "dt_s": self.sim.dt_s,
            },
            "clients": len(clients),
            "client_messages_dropped": sum(c.dropped for c in clients),
            "errors_sent": self._errors_sent,
            "faults": faults,
        }

    def format_stats(self) -> str:
        """:meth:`stats` as a few lines for a terminal: rates per topic, commands, heartbeat."""
        s = self.stats()
        lines = [f"after {s['uptime_s']:.1f} s ({s['clients']} client(s), physics lag {s['physics']['lag_s'] * 1e3:.1f} ms):"]
        for name, t in s["topics"].items():
            lines.append(
                f"  {name}: {t['published']} published, {t['achieved_hz']:.1f} Hz "
                f"(target {t['target_hz']:g}, configured {t['configured_hz']:g}), {t['sent']} sent"
            )
        c, hb = s["commands"], s["heartbeat"]
        age = "-" if c["last_age_s"] is None else f"{c['last_age_s']:.3f} s ago"
        lines.append(f"  commands: {c['received']} received, {c['rejected']} rejected, last {age}")
        hb_age = "never" if hb["age_s"] is None else f"{hb['age_s']:.3f} s ago"
        lines.append(
            f"  heartbeat: {hb['received']} received, last {hb_age}, {'STALE' if hb['stale'] else 'fresh'} "
            f"({hb['stale_events']} stale event(s))"
        )
        if s["faults"]:
            lines.append(f"  faults: {s['faults']}")
        return "\n".join(lines)

    # -- the server -------------------------------------------------------------------
    def _run_loop(self, ready: threading.Event, failure: list) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._serve())
        except BaseException as err:  # noqa: BLE001 - reported to start()
            failure.append(err)
            ready.set()
            loop.close()
            return
        ready.set()
        try:
            loop.run_forever()
        finally:
            pending = asyncio.all_tasks(loop)
            for task in pending:
                task.cancel()
            if pending:
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.close()

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._server = await serve(
            self._handle_client, self.host, self._requested_port, compression=None,
            max_size=2**22, ping_interval=None,
        )
        self._port = self._server.sockets[0].getsockname()[1]
        self._tasks = [asyncio.create_task(self._publisher(t)) for t in self._sensor_topics.values()]
        self._tasks.append(asyncio.create_task(self._watch_heartbeat()))

    async def _shutdown(self) -> None:
        for task in getattr(self, "_tasks", []):
            task.cancel()
        if self._server is not None:
            self._server.close()  # closes the listening socket and every connection
            await self._server.wait_closed()

    async def _handle_client(self, ws: Any) -> None:
        self._client_count += 1
        client = _Client(ws, self._client_count)
        self._clients.add(client)
        writer = asyncio.create_task(self._client_writer(client))
        try:
            async for frame in ws:
                if isinstance(frame, bytes):
                    self._status(client, "error", "binary frames are not supported (JSON text only)")
                    continue
                self._dispatch(client, frame)
        except Exception as err:  # noqa: BLE001 - a connection dies, the server goes on
            LOGGER.info("client %d: connection closed: %s", client.number, err)
        finally:
            self._clients.discard(client)
            writer.cancel()

    async def _client_writer(self, client: _Client) -> None:
        while True:
            await client.wakeup.wait()
            client.wakeup.clear()
            while client.queue:
                await client.ws.send(client.queue.popleft())

    def _status(self, client: _Client, level: str, msg: str, id_: Any = None) -> None:
        """Send a rosbridge ``status`` message (if the client's level lets it through)."""
        if level == "error":
            self._errors_sent += 1
            LOGGER.info("client %d: %s", client.number, msg)
        if _STATUS_LEVELS[level] > client.level:
            return
        out = {"op": "status", "level": level, "msg": msg}
        if id_ is not None:
            out["id"] = id_
        client.enqueue(json.dumps(out))

    def _dispatch(self, client: _Client, text: str) -> None:
        try:
            message = json.loads(text)
        except ValueError as err:
            self._status(client, "error", f"malformed JSON: {err}")
            return
        if not isinstance(message, dict) or not isinstance(message.get("op"), str):
            self._status(client, "error", "a rosbridge message is a JSON object with a string 'op'")
            return
        op = message["op"]
        handler = self._ops.get(op)
        if handler is None:
            self._status(client, "error", f"unknown operation {op!r}", message.get("id"))
            return
        try:
            handler(self, client, message)
        except _ProtocolError as err:
            self._status(client, "error", f"{op}: {err}", message.get("id"))

    def _known_type(self, topic: str) -> str | None:
        types = self.topic_names()
        if topic in types:
            return types[topic]
        for other in self._clients:
            if topic in other.advertised:
                return other.advertised[topic]
        return None

    def _op_advertise(self, client: _Client, message: dict) -> None:
        topic, type_ = _need_str(message, "topic"), _need_str(message, "type")
        known = self._known_type(topic)
        if known is not None and not same_ros_type(known, type_):
            raise _ProtocolError(f"{topic} is of type {known}, not {type_}")
        if topic in self._sensor_topics:
            raise _ProtocolError(f"{topic} is published by the robot; it takes no other publisher")
        client.advertised[topic] = type_

    def _op_unadvertise(self, client: _Client, message: dict) -> None:
        topic = _need_str(message, "topic")
        if client.advertised.pop(topic, None) is None:
            self._status(client, "warning", f"unadvertise: {topic} was not advertised", message.get("id"))

    def _op_subscribe(self, client: _Client, message: dict) -> None:
        topic = _need_str(message, "topic")
        type_ = message.get("type")
        known = self._known_type(topic)
        if known is None and not type_:
            raise _ProtocolError(f"cannot infer the type of {topic}: give 'type'")
        if known is not None and type_ and not same_ros_type(known, type_):
            raise _ProtocolError(f"{topic} is of type {known}, not {type_}")
        compression = message.get("compression") or "none"
        if compression != "none":
            raise _ProtocolError(f"compression {compression!r} is not supported (only 'none')")
        throttle_ms = message.get("throttle_rate", 0) or 0
        if not isinstance(throttle_ms, (int, float)) or throttle_ms < 0:
            raise _ProtocolError(f"throttle_rate must be a number of ms >= 0, got {throttle_ms!r}")
        sub_id = message.get("id") or f"subscribe:{topic}"
        client.subscriptions[topic][sub_id] = {"throttle_s": throttle_ms / 1000.0, "last_sent": -math.inf}

    def _op_unsubscribe(self, client: _Client, message: dict) -> None:
        topic = _need_str(message, "topic")
        subs = client.subscriptions.get(topic)
        if not subs:
            self._status(client, "warning", f"unsubscribe: not subscribed to {topic}", message.get("id"))
            return
        sub_id = message.get("id")
        if sub_id is not None and sub_id in subs:
            del subs[sub_id]
        else:
            subs.clear()
        if not subs:
            client.subscriptions.pop(topic, None)

    def _op_publish(self, client: _Client, message: dict) -> None:
        topic = _need_str(message, "topic")
        msg = message.get("msg")
        if topic not in client.advertised:
            raise _ProtocolError(f"{topic} is not advertised by this client: advertise it first")
        if not isinstance(msg, dict):
            raise _ProtocolError("'msg' must be a JSON object")
        if topic in self._command_topics:
            self._consume(client, topic, msg, message.get("id"))
        self._deliver(topic, json.dumps({"op": "publish", "topic": topic, "msg": msg}), exclude=client)

    def _op_call_service(self, client: _Client, message: dict) -> None:
        service = _need_str(message, "service")
        args = message.get("args") or {}
        out = {"op": "service_response", "service": service, "result": True}
        if "id" in message:
            out["id"] = message["id"]
        if service == "/rosapi/topics":
            names = self.topic_names()
            out["values"] = {"topics": list(names), "types": list(names.values())}
        elif service == "/rosapi/topic_type":
            out["values"] = {"type": self._known_type(str(args.get("topic", ""))) or ""}
        elif service == "/rosapi/get_time":
            ns = time.time_ns()
            out["values"] = {"time": self._stamp_of(ns)}
        else:
            out["result"] = False
            out["values"] = f"service {service} does not exist on the emulator"
        client.enqueue(json.dumps(out))

    def _op_set_level(self, client: _Client, message: dict) -> None:
        level = message.get("level")
        if level not in _STATUS_LEVELS:
            raise _ProtocolError(f"level must be one of {', '.join(_STATUS_LEVELS)}, got {level!r}")
        client.level = _STATUS_LEVELS[level]

    _ops: dict[str, Callable[["HardwareEmulator", _Client, dict], None]] = {
        "advertise": _op_advertise,
        "unadvertise": _op_unadvertise,
        "subscribe": _op_subscribe,
        "unsubscribe": _op_unsubscribe,
        "publish": _op_publish,
        "call_service": _op_call_service,
        "set_level": _op_set_level,
    }

    # -- what the robot consumes ------------------------------------------------------
    def _consume(self, client: _Client, topic: str, msg: dict, id_: Any) -> None:
        role, _type = self._command_topics[topic]
        if role == "fault":
            try:
                fault = json.loads(msg.get("data", ""))
                self.inject(fault)
            except (ValueError, TypeError) as err:
                raise _ProtocolError(f"{FAULT_TOPIC}: {err}") from None
            return
        if role == "heartbeat":
            value = msg.get("data")
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise _ProtocolError(f"{topic}: heartbeat data must be a uint32, got {value!r}")
            hb = self._heartbeat
            if hb["last_value"] is not None and value <= hb["last_value"]:
                hb["out_of_order"] += 1
            hb["received"] += 1
            hb["last_value"] = value
            hb["last_perf"] = time.perf_counter()
            if hb["stale"]:
                LOGGER.warning("heartbeat on %s is back (value %d): commands are taken again", topic, value)
                hb["stale"] = False
            return
        arrived = time.perf_counter()
        self._commands["received"] += 1
        self._commands["last_perf"] = arrived
        if self._heartbeat["stale"]:
            self._commands["rejected"] += 1
            self._commands["last_message"] = "refused: heartbeat stale, robot in its safe state"
            self._log_command(arrived, None, False)
            raise _ProtocolError(
                f"{topic}: refused, the heartbeat is stale and the robot is in its safe state "
                f"({self.safe_state}); commands are taken again once the heartbeat resumes"
            )
        try:
            u = self._command_vector(role, topic, msg)
        except _ProtocolError:
            self._log_command(arrived, None, False)
            raise
        with self._lock:
            status = self.sim.write(Command(u))
            if status.ok:
                self._u_cmd = status.applied
        self._log_command(arrived, u, status.ok)
        self._commands["last_message"] = status.message
        if not status.ok:
            self._commands["rejected"] += 1
            raise _ProtocolError(f"{topic}: command rejected: {status.message}")
        if status.message:
            self._status(client, "warning", f"{topic}: {status.message}", id_)

    def _command_vector(self, role: str, topic: str, msg: dict) -> np.ndarray:
        """The plant input a command message asks for (order of ``PlantInfo.input_names``)."""
        names = self.info.input_names
        if "data" in msg:  # std_msgs/Float64MultiArray, in input order
            values = msg["data"]
        elif "command" in msg or "position" in msg:  # baxter_core_msgs/JointCommand or sensor_msgs/JointState
            values = msg.get("command", msg.get("position"))
            joint_names = msg.get("names", msg.get("name")) or []
            if "mode" in msg and msg["mode"] != 1:
                self._commands["rejected"] += 1
                raise _ProtocolError(f"{topic}: only POSITION_MODE (1) is emulated, got mode {msg['mode']!r}")
            if joint_names:  # like Baxter: the named joints change, the others keep their command
                if not isinstance(values, list) or len(joint_names) != len(values):
                    self._commands["rejected"] += 1
                    raise _ProtocolError(f"{topic}: names and values differ in length")
                unknown = [j for j in joint_names if j not in self.info.joint_names]
                if unknown:
                    self._commands["rejected"] += 1
                    raise _ProtocolError(f"{topic}: unknown joints {unknown}; known: {list(self.info.joint_names)}")
                current = dict(zip(self.info.joint_names, self._u_cmd.tolist()))
                current.update(zip(joint_names, values))
                values = [current[j] for j in self.info.joint_names]
        else:
            self._commands["rejected"] += 1
            raise _ProtocolError(f"{topic}: a {role} message needs 'data' (or 'command'/'position')")
        try:
            u = np.asarray(values, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            self._commands["rejected"] += 1
            raise _ProtocolError(f"{topic}: values are not numbers: {values!r}") from None
        if u.size != len(names):
            self._commands["rejected"] += 1
            raise _ProtocolError(f"{topic}: {u.size} values; {self.plant_name} takes {len(names)} ({', '.join(names)})")
        return u

    async def _watch_heartbeat(self) -> None:
        """The robot side's watchdog: once heartbeats have started, one older than
        ``heartbeat_timeout_s`` puts the robot in its safe state (the config's
        ``safety.safe_state``: "vent" writes 0 kPa to every chamber, "hold" keeps the
        last command) and commands are refused until the heartbeat resumes. Logged
        once per event, counted in :meth:`stats`. Before the first heartbeat the
        robot holds its rest input and takes commands (nothing to watch yet)."""
        period = min(0.01, self.heartbeat_timeout_s / 4)
        while True:
            await asyncio.sleep(period)
            hb = self._heartbeat
            if hb["last_perf"] is None or hb["stale"]:
                continue
            age = time.perf_counter() - hb["last_perf"]
            if age > self.heartbeat_timeout_s:
                hb["stale"] = True
                hb["stale_events"] += 1
                if self.safe_state == "vent":
                    with self._lock:
                        self._u_cmd = self.info.u_min.copy()
                        self.sim.write(Command(self._u_cmd))
                LOGGER.warning(
                    "heartbeat stale: last one %.3f s ago (timeout %.3f s); safe state: %s",
                    age, self.heartbeat_timeout_s, self.safe_state,
                )

    # -- what the robot publishes -----------------------------------------------------
    async def _publisher(self, topic: _TopicState) -> None:
        """Publish one sensor topic at its target rate, on absolute deadlines; ticks
        missed by more than a period are skipped (and counted), not bunched."""
        loop = asyncio.get_running_loop()
        period = 1.0 / topic.target_hz
        next_t = loop.time()
        while True:
            now = loop.time()
            if now < next_t:
                await asyncio.sleep(next_t - now)
            else:
                await asyncio.sleep(0)
            next_t += period
            late = loop.time() - next_t
            if late > period:
                missed = int(late / period)
                topic.skipped += missed
                next_t += missed * period
            try:
                self._publish_once(topic)
            except Exception:  # noqa: BLE001 - one bad sample must not stop the topic
                LOGGER.exception("publishing %s failed", topic.name)

    def _publish_once(self, topic: _TopicState) -> None:
        faults = self._active_faults(topic.name)
        kinds = {f["fault"] for f in faults}
        if "drop" in kinds:
            return
        sample = self._latest
        if "freeze" in kinds and topic.last_msg is not None:
            msg = json.loads(json.dumps(topic.last_msg))
            if "header" in msg:
                msg["header"] = self._header(sample.stamp_ns, topic)
        else:
            msg = self._message(topic, sample)
            topic.last_msg = msg
        for f in faults:
            if f["fault"] == "jump" and (f.get("pending") or f["duration_s"] is not None):
                msg = json.loads(json.dumps(msg))
                if "offset_rad" in f:  # a joint angle
                    msg["position"][f["joint"]] += f["offset_rad"]
                else:
                    pos = msg["pose"]["position"]
                    for axis, d in zip("xyz", f["offset_m"]):
                        pos[axis] += d
                if f.get("pending"):
                    f["pending"] = False
                    if f["duration_s"] is None:
                        with self._lock:
                            self._faults = [g for g in self._faults if g is not f]
        if "nan" in kinds:
            msg = _nan_like(msg)
        now = time.perf_counter()
        topic.published += 1
        if topic.first_s is None:
            topic.first_s = now
        topic.last_s = now
        if not any(topic.name in c.subscriptions for c in self._clients):
            return
        text = json.dumps({"op": "publish", "topic": topic.name, "msg": msg})
        delays = [f["delay_s"] for f in faults if f["fault"] == "delay"]
        if not delays and not topic.delayed:
            self._deliver(topic.name, text, None, topic)
            return
        # a latency queue: first in, first out, so when a delay ends the fresh
        # messages wait behind the delayed ones instead of overtaking them
        loop = asyncio.get_running_loop()
        topic.delayed.append((loop.time() + max(delays, default=0.0), text))
        self._schedule_drain(topic)

    def _schedule_drain(self, topic: _TopicState) -> None:
        if topic.delayed and not topic.drain_scheduled:
            topic.drain_scheduled = True
            asyncio.get_running_loop().call_at(topic.delayed[0][0], self._drain, topic)

    def _drain(self, topic: _TopicState) -> None:
        """Send the delayed messages whose time has come, in order."""
        topic.drain_scheduled = False
        now = asyncio.get_running_loop().time()
        while topic.delayed and topic.delayed[0][0] <= now:
            self._deliver(topic.name, topic.delayed.popleft()[1], None, topic)
        self._schedule_drain(topic)

    def _deliver(self, name: str, text: str, exclude: _Client | None = None, topic: _TopicState | None = None) -> None:
        now = time.perf_counter()
        for client in list(self._clients):
            if client is exclude:
                continue
            subs = client.subscriptions.get(name)
            if not subs:
                continue
            due = [s for s in subs.values() if now - s["last_sent"] >= s["throttle_s"]]
            if not due:
                continue
            for s in due:
                s["last_sent"] = now
            client.enqueue(text)
            if topic is not None:
                topic.sent += 1

    def _stamp_of(self, stamp_ns: int) -> dict:
        secs, nsecs = divmod(int(stamp_ns), 1_000_000_000)
        return {"sec": secs, "nanosec": nsecs} if self._ros_version == 2 else {"secs": secs, "nsecs": nsecs}

    def _header(self, stamp_ns: int, topic: _TopicState) -> dict:
        header: dict[str, Any] = {"stamp": self._stamp_of(stamp_ns), "frame_id": topic.frame_id}
        if self._ros_version != 2:
            header["seq"] = topic.published
        return header

    def _message(self, topic: _TopicState, sample: _Sample) -> dict:
        """The ROS message a sensor topic carries for one sample (as a JSON dict)."""
        if topic.role == "pressures":
            raw = np.asarray(self.config.raw_from_kpa(sample.p_kpa), dtype=float)
            return {
                "layout": {"dim": [{"label": "chambers", "size": int(raw.size), "stride": int(raw.size)}],
                           "data_offset": 0},
                "data": [float(v) for v in raw],
            }
        if topic.role == "joint_states":
            return {
                "header": self._header(sample.stamp_ns, topic),
                "name": list(self.info.joint_names),
                "position": [float(v) for v in sample.q_rad],
                "velocity": [float(v) for v in sample.qd_rad_s],
                "effort": [],
            }
        poses = self._kinematics.poses(sample.q_rad)
        if topic.sensor not in poses:
            raise EmulatorError(f"{topic.name}: SensorKinematics knows no sensor {topic.sensor!r} ({sorted(poses)})")
        position, quat = (np.asarray(v, dtype=float) for v in poses[topic.sensor])
        if topic.role == "trackers":
            return {
                "header": self._header(sample.stamp_ns, topic),
                "pose": {
                    "position": dict(zip("xyz", (float(v) for v in position))),
                    "orientation": dict(zip("xyzw", (float(v) for v in quat))),
                },
            }
        # imu: orientation from the kinematics; angular velocity = R^T (dR/dq qd) in the
        # sensor frame; linear acceleration quasi-static (gravity only, link accelerations
        # left out): what an accelerometer at rest reads, +g up.
        rot = matrix_from_quat(quat)
        omega = np.zeros(3)
        eps = 1e-6
        for j, qd in enumerate(sample.qd_rad_s):
            if qd == 0.0:
                continue
            q2 = np.array(sample.q_rad, dtype=float)
            q2[j] += eps
            rot2 = matrix_from_quat(np.asarray(self._kinematics.poses(q2)[topic.sensor][1], dtype=float))
            skew = rot.T @ (rot2 - rot) / eps
            omega += qd * np.array([skew[2, 1] - skew[1, 2], skew[0, 2] - skew[2, 0], skew[1, 0] - skew[0, 1]]) / 2
        accel = rot.T @ np.array([0.0, 0.0, _GRAVITY_M_S2])
        return {
            "header": self._header(sample.stamp_ns, topic),
            "orientation": dict(zip("xyzw", (float(v) for v in quat))),
            "orientation_covariance": [0.0] * 9,
            "angular_velocity": dict(zip("xyz", (float(v) for v in omega))),
            "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": dict(zip("xyz", (float(v) for v in accel))),
            "linear_acceleration_covariance": [0.0] * 9,
        }


class _ProtocolError(ValueError):
    """A client message the emulator refuses; answered with a status error."""


def _need_str(message: dict, key: str) -> str:
    value = message.get(key)
    if not isinstance(value, str) or not value:
        raise _ProtocolError(f"needs a string {key!r}")
    return value


