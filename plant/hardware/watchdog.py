"""The hardware bridge's watchdog: pure logic, no ROS, no clock of its own.

:class:`Watchdog` is fed every sensor message as it arrives (its receive time,
its header stamp on the local clock where it has one, its numbers) and the
quantities the bridge derives from them (joint angles, the tracker position
residual, measured against expected chamber pressures), and is asked
:meth:`Watchdog.check` at every control write. It decides whether the sensors
can be trusted; the bridge (:class:`plant.hardware.plant.HardwarePlant`)
commands the configured safe state while it says no.

Causes (each with the topic or joint it is about):

- ``stale``: a sensor topic's newest data are older than ``stale_s`` (by the
  receive time, or by the header stamp: a delayed topic whose messages still
  arrive at the rate is stale too), or nothing has come since it started;
- ``frozen``: a pose / IMU / joint-state topic repeats exactly the same numbers
  for longer than ``stale_s`` while something says the arm moves: another pose
  topic changed, or the drive did (:meth:`Watchdog.drive`: the chambers'
  pressure differences, Baxter's q_des). A tracker that lost tracking repeats
  its last pose with fresh stamps; real poses carry noise. An arm whose every
  sensor repeats (at an exact rest, as a noise-free emulator holds it) is not
  frozen, nor is one whose chambers vent evenly. Pressure topics are not
  checked themselves (quantized ADC counts do repeat at rest);
- ``nan``: a message carried NaN / inf, or the joint angles backed out of it are;
- ``jump``: a joint angle moved more than ``max_joint_jump_deg`` between two
  samples, or a tracker is further than ``max_position_error_m`` from where
  the joint angles put it (a position glitch leaves the orientations, and so
  the angles, untouched);
- ``pressure``: a chamber's measured pressure stays more than
  ``pressure_error_kpa`` off the first-order chamber model driven by the
  commands sent (Eq 3.12) for ``pressure_error_s``: a leak, a stuck valve
  (checked only while commands flow; the model restarts from the measured
  pressures at the first command after a pause; a robot that vented itself on
  a late heartbeat shows here too). "Off the model" means off
  every value the model took over the last ``stale_s``: a measurement may lag
  the commands by that much (the command's and the sample's way through the
  bridge, a stalled sender) before the stale check calls it a fault, and a
  lagging but healthy chamber must not read as a leak;
- ``disconnected``: the bridge lost its rosbridge connection.

Any cause LATCHES the watchdog (the first one is its ``reason``); it stays
latched until :meth:`Watchdog.clear` is called while no cause persists
(refused with the reason otherwise). All times are seconds on one monotonic
clock the caller passes in, so the tests drive it with a fake clock.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

__all__ = ["Cause", "Watchdog", "WatchdogLimits", "CAUSE_KINDS"]

CAUSE_KINDS = ("stale", "frozen", "nan", "jump", "pressure", "disconnected")
_RATE_WINDOW_S = 1.0  # message rates over the last second
_LATENCY_SAMPLES = 200  # latencies kept per topic


@dataclass(frozen=True)
class WatchdogLimits:
    """What the watchdog tolerates (from the hardware file's ``[safety]``)."""

    stale_s: float = 0.05
    max_joint_jump_deg: float = 20.0
    max_position_error_m: float = 0.05
    pressure_error_kpa: float = 15.0
    pressure_error_s: float = 0.2
    check_freeze: bool = True

    def __post_init__(self) -> None:
        for name in ("stale_s", "max_joint_jump_deg", "max_position_error_m", "pressure_error_kpa", "pressure_error_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"WatchdogLimits.{name} must be positive and finite, got {v!r}")


@dataclass(frozen=True)
class Cause:
    """One reason not to trust the sensors: ``kind`` (:data:`CAUSE_KINDS`),
    ``what`` (topic, joint or chamber), ``detail`` (for the operator) and
    ``since_s`` (when the limit was crossed, on the watchdog's clock)."""

    kind: str
    what: str
    detail: str
    since_s: float

    def text(self) -> str:
        return f"{self.kind} {self.what}: {self.detail}"


class _Band:
    """The chamber model's values over the last ``window_s`` (the newest ``capacity``
    at most: 512, over 0.6 s of commands and pressures at their rates), and the one
    just before the window, so that the band covers all of it: per chamber its lowest
    and highest value (:meth:`bounds`). A ring of preallocated rows, no allocation."""

    capacity = 512

    def __init__(self, window_s: float) -> None:
        self.window_s = float(window_s)
        self._t = np.full(self.capacity, -np.inf)
        self._v: np.ndarray | None = None
        self._next = 0

    def clear(self) -> None:
        self._t.fill(-np.inf)
        self._next = 0

    def add(self, t_s: float, values: np.ndarray) -> None:
        if self._v is None or self._v.shape[1] != values.shape[0]:
            self._v = np.zeros((self.capacity, values.shape[0]))
        i = self._next % self.capacity
        self._t[i] = t_s
        self._v[i] = values
        self._next += 1
        self._newest = t_s

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        assert self._v is not None and self._next > 0
        t = self._t
        inside = t > self._newest - self.window_s
        before = t[~inside & np.isfinite(t)]
        if before.size:  # the value at the window's start: the newest one before it
            inside |= t == before.max()
        rows = self._v[inside]
        return rows.min(axis=0), rows.max(axis=0)


def _changed(v: np.ndarray, last: np.ndarray, both_finite: bool) -> bool:
    """Whether ``v`` differs from ``last`` by more than round-off (``np.allclose`` with
    rtol 1e-7, atol 1e-9, NaN equal to NaN), at a fraction of its cost."""
    if both_finite:
        return bool((np.abs(v - last) > 1e-9 + 1e-7 * np.abs(last)).any())
    with np.errstate(invalid="ignore"):
        moved = bool((np.abs(v - last) > 1e-9 + 1e-7 * np.abs(last)).any())
    return moved or bool((np.isnan(v) != np.isnan(last)).any())


@dataclass
class _Topic:
    name: str
    freeze: bool  # check for repeated numbers
    start_s: float
    last_recv_s: float | None = None
    last_stamp_s: float | None = None  # the newest stamp, on the local clock
    last_values: np.ndarray | None = None
    same_since_s: float | None = None  # receive time of the first of a run of identical messages
    changed_s: float | None = None  # receive time of the newest message whose numbers changed
    nan: bool = False
    last_finite: bool = True
    count: int = 0
    max_gap_s: float = 0.0  # the longest wait between two messages since the start (what stale_s is held against)
    recv_times: collections.deque = field(default_factory=collections.deque)  # the last _RATE_WINDOW_S
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=_LATENCY_SAMPLES))

    def age_s(self, now_s: float) -> float:
        """Age of the newest data: by receive time, and by stamp where there is one."""
        if self.last_recv_s is None:
            return now_s - self.start_s
        age = now_s - self.last_recv_s
        if self.last_stamp_s is not None:
            age = max(age, now_s - self.last_stamp_s)
        return age

    def rate_hz(self, now_s: float) -> float:
        times = self.recv_times
        while times and times[0] < now_s - _RATE_WINDOW_S:
            times.popleft()
        if len(times) < 2:
            return 0.0
        span = max(now_s - times[0], times[-1] - times[0])
        return (len(times) - 1) / span if span > 0 else 0.0


class Watchdog:
    """See the module docstring.

    Args:
        limits: the thresholds.
        topics: the sensor topics to watch, ``{name: check_freeze}``.
        joint_names: the plant's joints (for the jump check's messages).
        now_s: the clock at start: a topic with no message ``stale_s`` after it is stale.
        chamber_names: the pneumatic plants' chambers, input order (pressure check).
        alpha_1_s: the chambers' first-order model (Eq 3.12), alpha per chamber.
        beta_1_s: its beta, per chamber.
        p_max_kpa: the model's pressures are clipped to [0, p_max_kpa].
        command_timeout_s: the pressure check runs only while commands come at least
            this often (the robot's heartbeat timeout: after it, the robot vents itself).
    """

    def __init__(
        self,
        limits: WatchdogLimits,
        topics: dict[str, bool],
        joint_names: Sequence[str],
        now_s: float,
        *,
        chamber_names: Sequence[str] = (),
        alpha_1_s: Sequence[float] | None = None,
        beta_1_s: Sequence[float] | None = None,
        p_max_kpa: float = math.inf,
        command_timeout_s: float = 0.1,
    ) -> None:
        self.command_timeout_s = float(command_timeout_s)
        self.limits = limits
        self.joint_names = tuple(joint_names)
        self.chamber_names = tuple(chamber_names)
        self._jump_rad = math.radians(limits.max_joint_jump_deg)
        self._topics = {
            name: _Topic(name, bool(freeze) and limits.check_freeze, now_s) for name, freeze in topics.items()
        }
        n_c = len(self.chamber_names)
        self._alpha = np.asarray(alpha_1_s if alpha_1_s is not None else np.full(n_c, -4.0), dtype=float)
        self._beta = np.asarray(beta_1_s if beta_1_s is not None else np.full(n_c, 4.0), dtype=float)
        self._p_max = float(p_max_kpa)
        self._connected = True
        self.reset(now_s)

    # -- state ------------------------------------------------------------------------
    def reset(self, now_s: float) -> None:
        """Forget the samples (not the latch): the next sample starts the jump and
        pressure checks afresh; topics count as stale from ``now_s`` if nothing comes."""
        self._q_prev: np.ndarray | None = None
        self._jump: Cause | None = None
        self._q_nan: Cause | None = None
        self._position: Cause | None = None
        self._p_model: np.ndarray | None = None
        self._p_model_t: float | None = None
        self._p_band = _Band(self.limits.stale_s)
        self._u_sent: np.ndarray | None = None
        self._u_sent_t: float | None = None
        self._drive_ref: np.ndarray | None = None
        self._drive_changed_s: float | None = None
        self._p_last: np.ndarray | None = None
        self._p_off_since: np.ndarray | None = None
        self._p_worst: tuple[float, int] = (0.0, -1)
        if not hasattr(self, "_latched"):
            self._latched: list[Cause] = []
            self._latched_at_s: float | None = None
            self.events = 0
            self.clears = 0
        for t in self._topics.values():
            if t.last_recv_s is None:
                t.start_s = now_s

    def rearm(self, now_s: float) -> None:
        """Forget the samples AND the latch: only for the bridge's start-up, once the
        first message of every topic is in (the causes seen while the topics came up
        one by one are not faults)."""
        self._latched = []
        self._latched_at_s = None
        for t in self._topics.values():
            t.max_gap_s = 0.0  # the topics' start-up is not their steady state
        self.reset(now_s)

    # -- feeding ----------------------------------------------------------------------
    def message(
        self, topic: str, recv_s: float, values: Iterable[float] | np.ndarray, stamp_s: float | None = None
    ) -> None:
        """A message of ``topic`` arrived at ``recv_s`` carrying ``values`` (the numbers
        the bridge uses), stamped ``stamp_s`` on the local clock (None: no header)."""
        t = self._topics[topic]
        v = np.asarray(values, dtype=float).reshape(-1)
        t.count += 1
        t.recv_times.append(recv_s)
        while t.recv_times[0] < recv_s - _RATE_WINDOW_S:
            t.recv_times.popleft()
        if stamp_s is not None and math.isfinite(stamp_s):
            t.latencies.append(recv_s - stamp_s)
            t.last_stamp_s = stamp_s if t.last_stamp_s is None else max(t.last_stamp_s, stamp_s)
        finite = bool(np.isfinite(v).all())
        t.nan = not finite
        if t.nan:
            self._latch(Cause("nan", topic, "non-finite values in the message", recv_s))
        last = t.last_values
        if last is not None and last.shape == v.shape and bool((v == last).all()):
            if t.same_since_s is None:
                t.same_since_s = t.last_recv_s
        else:
            t.same_since_s = None
            if last is not None and last.shape == v.shape and _changed(v, last, finite and t.last_finite):
                t.changed_s = recv_s  # more than round-off: the arm (or the sensor noise) moves
        t.last_values = v
        t.last_finite = finite
        if t.last_recv_s is not None:
            t.max_gap_s = max(t.max_gap_s, recv_s - t.last_recv_s)
        t.last_recv_s = recv_s

    def joint_angles(self, t_s: float, q: np.ndarray) -> None:
        """New joint angles (rad) backed out at ``t_s``: the NaN and jump checks."""
        q = np.asarray(q, dtype=float)
        bad = ~np.isfinite(q)
        if bad.any():
            joints = ", ".join(self.joint_names[i] for i in np.flatnonzero(bad))
            self._q_nan = Cause("nan", joints, "joint angle not finite (sensor lost or NaN)", t_s)
            self._latch(self._q_nan)
        else:
            self._q_nan = None
        if self._q_prev is not None:
            dq = np.abs(q - self._q_prev)
            dq[~np.isfinite(dq)] = 0.0
            k = int(np.argmax(dq)) if dq.size else 0
            if dq.size and dq[k] > self._jump_rad:
                self._jump = Cause(
                    "jump", self.joint_names[k],
                    f"moved {math.degrees(dq[k]):.1f} deg between two samples "
                    f"(limit {self.limits.max_joint_jump_deg:g} deg)", t_s,
                )
                self._latch(self._jump)
            else:
                self._jump = None
        # keep the last finite angle of each joint as the reference
        if self._q_prev is None:
            self._q_prev = q.copy()
        else:
            self._q_prev = np.where(bad, self._q_prev, q)

    def position_error(self, t_s: float, errors_m: dict[str, float]) -> None:
        """How far each tracker is from where the joint angles put it (m)."""
        worst = max(errors_m.items(), key=lambda kv: kv[1] if math.isfinite(kv[1]) else -1.0, default=None)
        if worst is not None and math.isfinite(worst[1]) and worst[1] > self.limits.max_position_error_m:
            self._position = Cause(
                "jump", worst[0],
                f"tracker {worst[1] * 100:.1f} cm from where the joint angles put it "
                f"(limit {self.limits.max_position_error_m * 100:g} cm)", t_s,
            )
            self._latch(self._position)
        else:
            self._position = None

    def command_sent(self, t_s: float, u_kpa: np.ndarray) -> None:
        """The desired pressures just sent (the pressure check's model input). The first
        command, or the first after ``command_timeout_s`` without one (the robot may have
        vented on its own by then: its heartbeat watchdog), seeds the chamber model with
        the newest measured pressures."""
        if self._u_sent_t is None or t_s - self._u_sent_t > self.command_timeout_s:
            self._p_model = None if self._p_last is None else self._p_last.copy()
            self._p_model_t = t_s
            self._p_band.clear()
            self._remember_model(t_s)
            self._p_off_since = None if self._p_last is None else np.full(self._p_last.shape, np.inf)
        else:
            self._advance_model(t_s)
        self._u_sent = np.asarray(u_kpa, dtype=float).copy()
        self._u_sent_t = t_s

    def pressures(self, t_s: float, p_kpa: np.ndarray) -> None:
        """Measured chamber pressures (kPa, input order) at ``t_s``."""
        p = np.asarray(p_kpa, dtype=float)
        if not np.isfinite(p).all():
            return  # the message check latched already
        self._p_last = p.copy()
        if self._u_sent_t is None or t_s - self._u_sent_t > self.command_timeout_s:
            # no command flowing: nothing to compare with (checked again from the next command on)
            self._p_model = None
            self._p_band.clear()
            self._p_off_since = None
            return
        if self._p_model is None:  # commands flow: start the model from what the chambers hold
            self._p_model = p.copy()
            self._p_model_t = t_s
            self._p_band.clear()
            self._remember_model(t_s)
            self._p_off_since = np.full(p.shape, np.inf)
            return
        self._advance_model(t_s)
        lo, hi = self._p_band.bounds()
        err = np.maximum(np.maximum(lo - p, p - hi), 0.0)
        off = err > self.limits.pressure_error_kpa
        since = self._p_off_since
        assert since is not None
        since[~off] = np.inf  # inf: on the model
        start = off & np.isinf(since)
        since[start] = t_s
        k = int(err.argmax())
        self._p_worst = (float(err[k]), k)
        long_off = off & (t_s - since >= self.limits.pressure_error_s)
        if long_off.any():
            c = int(np.flatnonzero(long_off)[0])
            name = self.chamber_names[c] if c < len(self.chamber_names) else str(c)
            self._latch(Cause(
                "pressure", name,
                f"measured {p[c]:.1f} kPa, the chamber model expects {lo[c]:.1f}-{hi[c]:.1f} kPa "
                f"(its values over the last {self.limits.stale_s * 1e3:.0f} ms), "
                f"off by more than {self.limits.pressure_error_kpa:g} kPa for {self.limits.pressure_error_s:g} s "
                "(a leak, a valve fault, or the robot vented itself: its heartbeat timed out)",
                float(self._p_off_since[c]) + self.limits.pressure_error_s,
            ))

    def _advance_model(self, t_s: float) -> None:
        if self._p_model is None or self._p_model_t is None:
            return
        dt = t_s - self._p_model_t
        if dt <= 0:
            return
        if self._u_sent is not None:
            # exact discretization of p' = alpha p + beta u with u held
            a = np.exp(self._alpha * dt)
            p_ss = -self._beta / self._alpha * self._u_sent
            self._p_model = p_ss + (self._p_model - p_ss) * a
            np.clip(self._p_model, 0.0, self._p_max, out=self._p_model)
        self._p_model_t = t_s
        self._remember_model(t_s)

    def _remember_model(self, t_s: float) -> None:
        """Keep the model's value at ``t_s`` in the band of the last ``stale_s``."""
        if self._p_model is not None:
            self._p_band.add(t_s, self._p_model)

    def connection(self, connected: bool, now_s: float) -> None:
        """The rosbridge connection went up or down."""
        self._connected = bool(connected)
        if not connected:
            self._latch(Cause("disconnected", "rosbridge", "connection to the rosbridge server lost", now_s))

    # -- deciding ---------------------------------------------------------------------
    def causes(self, now_s: float, stale_factor: float = 1.0) -> list[Cause]:
        """Every cause that holds now (``stale_factor`` scales ``stale_s`` for the age
        checks: :meth:`clear` asks for data fresh by half the limit)."""
        out: list[Cause] = []
        lim = self.limits
        stale_s = lim.stale_s * stale_factor
        if not self._connected:
            out.append(Cause("disconnected", "rosbridge", "not connected to the rosbridge server", now_s))
        for t in self._topics.values():
            age = t.age_s(now_s)
            if age > stale_s:
                if t.last_recv_s is None:
                    detail = f"no message for {age * 1e3:.0f} ms since start (limit {stale_s * 1e3:.0f} ms)"
                    since = t.start_s + lim.stale_s
                else:
                    # delayed: the newest message was already old when it came in
                    by_stamp = t.last_stamp_s is not None and t.last_recv_s - t.last_stamp_s > 0.5 * lim.stale_s
                    detail = (
                        f"newest data {age * 1e3:.0f} ms old{' (by its stamp: delayed)' if by_stamp else ''} "
                        f"(limit {stale_s * 1e3:.0f} ms)"
                    )
                    since = now_s - age + lim.stale_s
                out.append(Cause("stale", t.name, detail, since))
            elif t.freeze and self._frozen(t, now_s):
                out.append(Cause(
                    "frozen", t.name,
                    f"the same numbers for {(now_s - t.same_since_s) * 1e3:.0f} ms (limit {lim.stale_s * 1e3:.0f} ms)",
                    t.same_since_s + lim.stale_s,
                ))
            if t.nan:
                out.append(Cause("nan", t.name, "the newest message carries non-finite values", t.last_recv_s or now_s))
        for c in (self._q_nan, self._jump, self._position):
            if c is not None:
                out.append(c)
        if self._p_off_since is not None and np.any(np.isfinite(self._p_off_since)):
            c = int(np.flatnonzero(np.isfinite(self._p_off_since))[0])
            since = float(self._p_off_since[c])
            if now_s - since >= lim.pressure_error_s or any(x.kind == "pressure" for x in self._latched):
                name = self.chamber_names[c] if c < len(self.chamber_names) else str(c)
                out.append(Cause("pressure", name, f"off the chamber model by {self._p_worst[0]:.1f} kPa",
                                 since + lim.pressure_error_s))
        return out

    def drive(self, t_s: float, values: np.ndarray, threshold: float) -> None:
        """What makes the arm move: the chambers' pressure differences ``p+ - p-`` (kPa)
        of the pneumatic arms, Baxter's q_des (rad). A change of more than ``threshold``
        since the last one counted is activity for the freeze check."""
        v = np.asarray(values, dtype=float)
        if not np.isfinite(v).all():
            return
        if self._drive_ref is None or self._drive_ref.shape != v.shape:
            self._drive_ref = v.copy()
            return
        if np.max(np.abs(v - self._drive_ref)) > threshold:
            self._drive_ref = v.copy()
            self._drive_changed_s = t_s

    def _frozen(self, t: _Topic, now_s: float) -> bool:
        """``t`` repeats itself for longer than stale_s while something says the arm
        moves: another pose topic changed, or the drive changed (:meth:`drive`). An arm
        at an exact rest, as a noise-free emulator holds it (vented chambers included),
        repeats every sensor, and that is no fault."""
        if t.same_since_s is None or now_s - t.same_since_s <= self.limits.stale_s:
            return False
        if self._drive_changed_s is not None and self._drive_changed_s > t.same_since_s:
            return True
        return any(o is not t and o.freeze and o.changed_s is not None and o.changed_s > t.same_since_s
                   for o in self._topics.values())

    def check(self, now_s: float) -> bool:
        """Latch on any cause that holds now; True while latched (command the safe state)."""
        for c in self.causes(now_s):
            self._latch(c)
        return self.latched

    def _latch(self, cause: Cause) -> None:
        if not self._latched:
            self._latched_at_s = cause.since_s
            self.events += 1
        if not any(c.kind == cause.kind and c.what == cause.what for c in self._latched):
            self._latched.append(cause)

    @property
    def latched(self) -> bool:
        return bool(self._latched)

    @property
    def latched_causes(self) -> tuple[Cause, ...]:
        return tuple(self._latched)

    @property
    def reason(self) -> str:
        """The first cause that latched it, for the operator ('' when not latched)."""
        if not self._latched:
            return ""
        more = len(self._latched) - 1
        return self._latched[0].text() + (f" (+{more} more)" if more else "")

    @property
    def latched_at_s(self) -> float | None:
        """When the first cause crossed its limit (None when not latched)."""
        return self._latched_at_s if self._latched else None

    def clear(self, now_s: float) -> tuple[bool, str]:
        """Unlatch, unless a cause persists: ``(True, "")`` or ``(False, why)``. With a
        margin: every topic's data must be fresher than half of ``stale_s`` (a topic that
        hovers at the limit, a latency queue draining, would latch again at once)."""
        persisting = self.causes(now_s, stale_factor=0.5)
        if persisting:
            return False, "refused: " + "; ".join(c.text() for c in persisting)
        self._latched = []
        self._latched_at_s = None
        self.clears += 1
        return True, ""

    # -- reporting --------------------------------------------------------------------
    def topic_status(self, now_s: float) -> dict[str, dict]:
        """Per topic: messages, rate over the last second, age, the longest gap between two
        messages since the start, latency (receive minus stamp: p50 / max over the last
        samples, ms; None without stamps)."""
        out = {}
        for t in self._topics.values():
            lat = np.asarray(t.latencies, dtype=float)
            out[t.name] = {
                "messages": t.count,
                "rate_hz": round(t.rate_hz(now_s), 1),
                "age_ms": None if t.last_recv_s is None else round(t.age_s(now_s) * 1e3, 2),
                "max_gap_ms": round(t.max_gap_s * 1e3, 2),
                "latency_ms": None if lat.size == 0 else {
                    "p50": round(float(np.median(lat)) * 1e3, 2), "max": round(float(lat.max()) * 1e3, 2),
                },
            }
        return out
