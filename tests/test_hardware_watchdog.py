"""The hardware watchdog (plant/hardware/watchdog.py): pure logic on a fake clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.hardware.watchdog import Watchdog, WatchdogLimits

JOINTS = ("j1", "j2")
POSE = "/tracker"
PRESS = "/pressures"


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def tick(self, dt: float) -> float:
        self.t += dt
        return self.t


def _dog(clock: Clock, **limits) -> Watchdog:
    return Watchdog(
        WatchdogLimits(**limits), {POSE: True, PRESS: False}, JOINTS, clock(),
        chamber_names=("a+", "b+", "a-", "b-"), alpha_1_s=[-4.0] * 4, beta_1_s=[4.0] * 4, p_max_kpa=137.9,
    )


def _feed(dog: Watchdog, clock: Clock, n: int = 10, dt: float = 0.005, q=(0.0, 0.0), p=(10.0, 10.0, 10.0, 10.0)):
    """n messages on both topics, fresh stamps, a little noise on the pose."""
    rng = np.random.default_rng(0)
    for _ in range(n):
        now = clock.tick(dt)
        pose = np.array([0.1, 0.2, 0.3, 0, 0, 0, 1.0]) + rng.normal(0, 1e-6, 7)
        dog.message(POSE, now, pose, stamp_s=now - 0.001)
        dog.message(PRESS, now, np.asarray(p))
        dog.joint_angles(now, np.asarray(q, dtype=float))
        dog.pressures(now, np.asarray(p, dtype=float))


def test_fresh_data_keeps_it_unlatched():
    clock = Clock()
    dog = _dog(clock)
    dog.command_sent(clock(), np.full(4, 10.0))
    _feed(dog, clock, 50)
    assert not dog.check(clock())
    assert dog.reason == ""
    st = dog.topic_status(clock())
    assert st[POSE]["messages"] == 50 and 150 < st[POSE]["rate_hz"] < 250
    assert st[POSE]["latency_ms"]["p50"] == pytest.approx(1.0, abs=1e-6)
    assert st[PRESS]["latency_ms"] is None  # no header stamps


def test_nothing_at_start_is_stale_after_stale_s():
    clock = Clock()
    dog = _dog(clock)
    clock.tick(0.049)
    assert not dog.check(clock())
    clock.tick(0.002)
    assert dog.check(clock())
    assert dog.latched_causes[0].kind == "stale"
    assert "since start" in dog.reason
    assert dog.latched_at_s == pytest.approx(100.05)


def test_stale_by_receive_time_latches_at_the_limit_and_holds():
    clock = Clock()
    dog = _dog(clock)
    _feed(dog, clock, 5)
    last = clock()
    clock.tick(0.04)
    dog.message(PRESS, clock(), [10.0] * 4)  # the pressures keep coming; the pose does not
    assert not dog.check(clock())
    clock.tick(0.0105)
    assert dog.check(clock())
    c = dog.latched_causes[0]
    assert (c.kind, c.what) == ("stale", POSE)
    # since_s is when the limit was crossed (newest stamp + stale_s), not when it was noticed
    assert c.since_s == pytest.approx(last - 0.001 + 0.05)
    # fresh data do not unlatch by themselves
    _feed(dog, clock, 5)
    assert dog.check(clock())
    assert dog.clear(clock()) == (True, "")
    assert not dog.check(clock())


def test_a_delayed_topic_is_stale_by_its_stamp_although_messages_arrive():
    clock = Clock()
    dog = _dog(clock)
    for _ in range(30):
        now = clock.tick(0.005)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now - 0.08)
        dog.message(PRESS, now, [1.0] * 4)
    assert dog.check(clock())
    assert "delayed" in dog.reason
    assert dog.topic_status(clock())[POSE]["latency_ms"]["p50"] == pytest.approx(80.0)


def test_nan_latches_at_once_and_clear_is_refused_while_it_persists():
    clock = Clock()
    dog = _dog(clock)
    _feed(dog, clock, 3)
    dog.message(POSE, clock.tick(0.005), [math.nan] * 7, stamp_s=clock())
    assert dog.latched and dog.latched_causes[0].kind == "nan"
    ok, why = dog.clear(clock())
    assert not ok and "nan" in why
    _feed(dog, clock, 3)
    assert dog.clear(clock()) == (True, "")


def test_nan_joint_angles_latch():
    clock = Clock()
    dog = _dog(clock)
    _feed(dog, clock, 3)
    dog.joint_angles(clock.tick(0.005), np.array([0.0, math.nan]))
    assert dog.latched
    assert dog.latched_causes[0].what == "j2"


def test_frozen_pose_latches_after_stale_s_while_the_drive_moves():
    clock = Clock()
    dog = _dog(clock)
    _feed(dog, clock, 3)
    frozen = np.array([0.1, 0.2, 0.3, 0, 0, 0, 1.0])
    p = 10.0
    for _ in range(9):  # 45 ms of identical poses, fresh stamps; the pressure difference grows
        now = clock.tick(0.005)
        p += 0.2
        dog.message(POSE, now, frozen, stamp_s=now)
        dog.message(PRESS, now, [p, 10.0, 10.0, 10.0])
        dog.drive(now, np.array([p - 10.0, 0.0]), 0.5)
    assert not dog.check(clock())
    for _ in range(3):
        now = clock.tick(0.005)
        p += 0.2
        dog.message(POSE, now, frozen, stamp_s=now)
        dog.message(PRESS, now, [p, 10.0, 10.0, 10.0])
        dog.drive(now, np.array([p - 10.0, 0.0]), 0.5)
    assert dog.check(clock())
    assert [(c.kind, c.what) for c in dog.latched_causes] == [("frozen", POSE)]
    assert "the same numbers" in dog.reason


def test_an_arm_at_an_exact_rest_is_not_frozen():
    """Every sensor repeating (a noise-free emulator at rest; quantized pressures) is no
    fault, nor is a pose that stays put while the chambers vent evenly."""
    clock = Clock()
    dog = _dog(clock)
    _feed(dog, clock, 3)
    p = 30.0
    for _ in range(40):
        now = clock.tick(0.005)
        p *= 0.98
        dog.message(POSE, now, np.zeros(7), stamp_s=now)
        dog.message(PRESS, now, [p] * 4)
        dog.drive(now, np.zeros(2), 0.5)  # p+ - p- stays 0
    assert not dog.check(clock()), dog.reason


def test_freeze_check_can_be_turned_off():
    clock = Clock()
    dog = _dog(clock, check_freeze=False)
    for k in range(40):
        now = clock.tick(0.005)
        dog.message(POSE, now, np.zeros(7), stamp_s=now)
        dog.message(PRESS, now, [10.0 + k] * 4)
        dog.drive(now, np.array([float(k), 0.0]), 0.5)
    assert not dog.check(clock())


def test_joint_jump_beyond_the_limit_latches_and_a_smaller_one_does_not():
    clock = Clock()
    dog = _dog(clock, max_joint_jump_deg=20.0)
    _feed(dog, clock, 3)
    dog.joint_angles(clock.tick(0.005), np.radians([19.0, 0.0]))
    assert not dog.latched
    dog.joint_angles(clock.tick(0.005), np.radians([40.0, 0.0]))
    assert dog.latched
    c = dog.latched_causes[0]
    assert (c.kind, c.what) == ("jump", "j1") and "21.0 deg" in c.detail
    # the next consistent sample removes the cause: clear is accepted
    _feed(dog, clock, 3, q=np.radians([40.0, 0.0]))
    assert dog.clear(clock())[0]


def test_tracker_position_error_latches():
    clock = Clock()
    dog = _dog(clock, max_position_error_m=0.05)
    _feed(dog, clock, 3)
    dog.position_error(clock(), {"hand": 0.01, "forearm": 0.02})
    assert not dog.latched
    dog.position_error(clock(), {"hand": 0.1, "forearm": 0.02})
    assert dog.latched and dog.latched_causes[0].what == "hand"
    assert not dog.clear(clock())[0]
    dog.position_error(clock(), {"hand": 0.01, "forearm": 0.02})
    assert dog.clear(clock())[0]


def test_a_leaking_chamber_latches_after_pressure_error_s():
    clock = Clock()
    dog = _dog(clock, pressure_error_kpa=10.0, pressure_error_s=0.2)
    u = np.full(4, 60.0)
    dog.command_sent(clock(), u)
    p = np.full(4, 60.0)
    dog.pressures(clock(), p)
    # the model holds 60 kPa; chamber 1 reads 45 (off by 15) from now on
    off_from = clock()
    while clock() < off_from + 0.19:
        now = clock.tick(0.005)
        dog.command_sent(now, u)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now)
        dog.message(PRESS, now, [60.0, 45.0, 60.0, 60.0])
        dog.pressures(now, np.array([60.0, 45.0, 60.0, 60.0]))
    assert not dog.check(clock())
    for _ in range(4):
        now = clock.tick(0.005)
        dog.command_sent(now, u)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now)
        dog.pressures(now, np.array([60.0, 45.0, 60.0, 60.0]))
    assert dog.check(clock())
    c = dog.latched_causes[0]
    assert (c.kind, c.what) == ("pressure", "b+")
    assert "leak" in c.detail
    assert c.since_s == pytest.approx(off_from + 0.005 + 0.2)


def test_the_pressure_check_rests_while_no_command_flows():
    """Without commands for longer than command_timeout_s the robot vents itself (its
    heartbeat watchdog): pressures falling then are no fault, and the model restarts
    from the measured pressures at the next command."""
    clock = Clock()
    dog = _dog(clock, pressure_error_kpa=10.0, pressure_error_s=0.05)
    u = np.full(4, 60.0)
    dog.pressures(clock(), u)
    dog.command_sent(clock(), u)
    p = u.copy()
    for _ in range(100):  # 0.5 s without a command, the chambers venting
        now = clock.tick(0.005)
        p *= math.exp(-4.0 * 0.005)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now)
        dog.message(PRESS, now, p)
        dog.pressures(now, p)
    assert not dog.check(clock()), dog.reason
    for _ in range(40):  # commands again: the model starts from what the chambers hold
        now = clock.tick(0.005)
        dog.command_sent(now, u)
        p = u + (p - u) * math.exp(-4.0 * 0.005)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now)
        dog.message(PRESS, now, p)
        dog.pressures(now, p)
    assert not dog.check(clock()), dog.reason


def test_the_pressure_model_follows_the_commands():
    """A chamber that follows p' = alpha (p - u) raises nothing."""
    clock = Clock()
    dog = _dog(clock, pressure_error_kpa=1.0, pressure_error_s=0.05)
    p = np.zeros(4)
    dog.pressures(clock(), p)
    u = np.array([80.0, 20.0, 0.0, 137.9])
    for _ in range(200):
        dog.command_sent(clock(), u)
        now = clock.tick(0.005)
        p = u + (p - u) * math.exp(-4.0 * 0.005)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now)
        dog.message(PRESS, now, p)
        dog.pressures(now, p)
    assert not dog.check(clock()), dog.reason


def _step_response(u_kpa: float, steps: int, dt: float, lag_s: float, stuck_at: float | None = None):
    """A chamber commanded 0 -> u at t = 0 whose measurement arrives ``lag_s`` late
    (the pressure it held lag_s ago), or reads ``stuck_at`` throughout (a stuck valve)."""
    out = []
    for k in range(1, steps + 1):
        t = k * dt - lag_s
        p = u_kpa * (1.0 - math.exp(-4.0 * t)) if t > 0 else 0.0
        out.append(p if stuck_at is None else stuck_at)
    return out


@pytest.mark.parametrize("lag_ms, stuck, latched", [(0, None, False), (40, None, False), (0, 0.0, True)])
def test_a_measurement_lagging_the_commands_within_stale_s_is_no_leak(lag_ms, stuck, latched):
    """A 137.9 kPa step: with a measurement 40 ms late (the bridge, a stalled sender;
    within stale_s = 50 ms) the chamber is 25 kPa behind the model at the start, far
    beyond pressure_error_kpa, yet healthy; a valve stuck at 0 kPa latches."""
    clock = Clock()
    dog = _dog(clock, stale_s=0.05, pressure_error_kpa=10.0, pressure_error_s=0.05)
    dog.pressures(clock(), np.zeros(4))
    u = np.full(4, 137.9)
    t0 = clock()
    for p in _step_response(137.9, 100, 0.005, lag_ms / 1e3, stuck):
        dog.command_sent(clock(), u)
        now = clock.tick(0.005)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now)
        dog.message(PRESS, now, [p] * 4)
        dog.pressures(now, np.full(4, p))
        if latched is False:
            assert not dog.check(now), (now - t0, dog.reason)
    assert dog.check(clock()) is latched, dog.reason
    if latched:
        assert dog.latched_causes[0].kind == "pressure"
        assert "expects" in dog.latched_causes[0].detail


def test_disconnection_latches_until_reconnected_and_cleared():
    clock = Clock()
    dog = _dog(clock)
    _feed(dog, clock, 3)
    dog.connection(False, clock())
    assert dog.latched and dog.latched_causes[0].kind == "disconnected"
    assert not dog.clear(clock())[0]
    dog.connection(True, clock())
    _feed(dog, clock, 3)
    assert dog.clear(clock())[0]


def test_reset_forgets_samples_but_keeps_the_latch():
    clock = Clock()
    dog = _dog(clock)
    _feed(dog, clock, 3)
    dog.joint_angles(clock.tick(0.005), np.radians([90.0, 0.0]))
    assert dog.latched
    dog.reset(clock())
    assert dog.latched
    dog.joint_angles(clock.tick(0.005), np.radians([0.0, 0.0]))  # no jump against a forgotten sample
    _feed(dog, clock, 3)
    assert dog.clear(clock())[0]


def test_limits_are_checked():
    with pytest.raises(ValueError, match="stale_s"):
        WatchdogLimits(stale_s=0.0)
    with pytest.raises(ValueError, match="max_joint_jump_deg"):
        WatchdogLimits(max_joint_jump_deg=math.nan)


def test_clear_asks_for_data_fresher_than_half_the_limit():
    """A topic hovering just under stale_s (a latency queue draining) would latch again at
    once: clear wants every topic fresher than stale_s / 2."""
    clock = Clock()
    dog = _dog(clock)
    _feed(dog, clock, 3)
    dog.joint_angles(clock.tick(0.005), np.radians([90.0, 0.0]))  # latch (a jump)
    _feed(dog, clock, 3, q=np.radians([90.0, 0.0]))
    for _ in range(5):  # delayed by 40 ms: under the limit, over half of it
        now = clock.tick(0.005)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now - 0.04)
        dog.message(PRESS, now, [10.0] * 4)
    assert not dog.causes(clock())  # nothing would latch it now
    ok, why = dog.clear(clock())
    assert not ok and "limit 25 ms" in why
    for _ in range(5):
        now = clock.tick(0.005)
        dog.message(POSE, now, np.random.default_rng(int(now * 1e3)).normal(size=7), stamp_s=now - 0.002)
        dog.message(PRESS, now, [10.0] * 4)
    assert dog.clear(clock())[0]


def test_the_change_check_agrees_with_allclose_nan_and_inf_included():
    """The freeze check's cheap 'moved by more than round-off' test (plant.hardware.watchdog._changed)
    says what np.allclose(rtol=1e-7, atol=1e-9, equal_nan=True) says, on random, tiny and
    non-finite differences."""
    from plant.hardware.watchdog import _changed

    rng = np.random.default_rng(0)
    cases = []
    for scale in (0.0, 1e-12, 1e-9, 1e-8, 1e-6, 1.0):
        for _ in range(50):
            last = rng.normal(size=7) * rng.choice([1e-3, 1.0, 1e3])
            cases.append((last + rng.normal(size=7) * scale * (1 + np.abs(last)), last))
    nan = np.array([np.nan, 1.0, 2.0])
    cases += [(nan, nan.copy()), (nan, np.array([0.0, 1.0, 2.0])), (np.array([0.0, 1.0, 2.0]), nan),
              (np.array([np.inf, 1.0]), np.array([np.inf, 1.0])), (np.array([np.inf, 1.0]), np.array([1.0, 1.0]))]
    for v, last in cases:
        finite = bool(np.isfinite(v).all() and np.isfinite(last).all())
        expected = not np.allclose(v, last, rtol=1e-7, atol=1e-9, equal_nan=True)
        assert _changed(v, last, finite) == expected, (v, last)


def test_the_pressure_band_covers_its_window_and_the_value_before_it():
    from plant.hardware.watchdog import _Band

    band = _Band(window_s=0.05)
    for k in range(2000):  # more rows than the ring holds: the oldest are overwritten
        band.add(k * 0.001, np.array([float(k), -float(k)]))
    lo, hi = band.bounds()  # t = 1.999: the window (1.949, 1.999] and the row at 1.949
    np.testing.assert_allclose(lo, [1949.0, -1999.0])
    np.testing.assert_allclose(hi, [1999.0, -1949.0])
    band.clear()
    band.add(5.0, np.array([1.0, 2.0]))
    np.testing.assert_allclose(band.bounds()[0], [1.0, 2.0])


def test_the_longest_gap_between_messages_is_kept_from_the_rearm_on():
    """What a topic's stale limit is held against (the soak benchmark reports it): the start-up's
    gaps are forgotten at the rearm, a later stall is kept, shorter gaps do not lower it."""
    clock = Clock()
    dog = _dog(clock)
    clock.tick(0.5)  # the topics come up slowly
    _feed(dog, clock, 5)
    dog.rearm(clock())
    _feed(dog, clock, 10, dt=0.005)
    assert dog.topic_status(clock())[POSE]["max_gap_ms"] == pytest.approx(5.0)
    _feed(dog, clock, 1, dt=0.032)  # one stall, within stale_s
    _feed(dog, clock, 10, dt=0.005)
    status = dog.topic_status(clock())
    assert status[POSE]["max_gap_ms"] == pytest.approx(32.0) and status[PRESS]["max_gap_ms"] == pytest.approx(32.0)
    assert not dog.check(clock())
