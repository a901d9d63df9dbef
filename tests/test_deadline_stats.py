"""Deadline accounting of the control loop (console.deadline, ClosedLoop.tick_done, GET /api/loop).

The tracker and the closed loop are driven on a fake clock with chosen sequences, so the
counts, the worst ticks and the percentiles are exact. The runtime tests use a controller
that sleeps twice the control period: whatever the machine's speed, each of its ticks
ends more than a period after it was due. Nothing here asserts how fast the machine is.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from conftest import SimRuntime, SlowController, wait_until

from console.app import create_app
from console.control import ClosedLoop
from console.deadline import (
    HISTOGRAM_BIN_US,
    HISTOGRAM_BINS,
    DeadlineTracker,
    histogram_percentile_us,
    histogram_spread,
    summarize,
)
from console.loop.clock import SimClock
from console.runtime import Runtime
from plant import load_model
from plant.interface import Measurement
from plant.simulator import SimulatedPlant

PERIOD_S = 1.0 / 300.0


def _record(tracker: DeadlineTracker, k: int, start_latency_s: float, latency_s: float, *,
            step_s: float = 1e-4, mode: str = "ct-mpc") -> bool:
    """Tick k, due at k periods, started and written the given times after that."""
    due = k * PERIOD_S
    return tracker.record(due, due + start_latency_s, step_s, due + latency_s, t_s=due, mode=mode)


# -- the tracker on controlled sequences --------------------------------------------------------


def test_a_command_written_more_than_a_period_after_due_is_a_miss() -> None:
    tracker = DeadlineTracker(PERIOD_S)
    assert not _record(tracker, 0, 1e-4, PERIOD_S * 0.99)  # just in time
    assert _record(tracker, 1, 1e-4, PERIOD_S * 1.01)  # just late
    assert not _record(tracker, 2, 1e-4, 5e-4)
    assert _record(tracker, 3, 3e-3, 7e-3)  # started late, written late
    assert (tracker.ticks, tracker.misses) == (4, 2)
    stats = summarize(tracker.copy(), now_s=4 * PERIOD_S + 0.01)
    assert (stats.ticks, stats.misses, stats.window_ticks, stats.window_misses) == (4, 2, 4, 2)
    assert stats.period_us == pytest.approx(1e6 / 300)


def test_the_worst_latencies_are_kept_worst_first_with_sim_time_and_what_ran() -> None:
    tracker = DeadlineTracker(PERIOD_S, worst_n=3)
    latencies_ms = [0.5, 9.0, 0.7, 4.0, 0.6, 12.0, 0.4, 6.0]
    for k, lat in enumerate(latencies_ms):
        _record(tracker, k, 1e-4, lat * 1e-3, step_s=lat * 1e-3 - 1e-4, mode="fs-mpc" if k == 5 else "ct-mpc")
    worst = summarize(tracker.copy(), now_s=1.0).worst
    assert [round(w.latency_us) for w in worst] == [12000, 9000, 6000]
    assert worst[0].t_s == pytest.approx(5 * PERIOD_S) and worst[0].mode == "fs-mpc"
    assert worst[1].t_s == pytest.approx(1 * PERIOD_S) and worst[1].mode == "ct-mpc"
    assert worst[0].step_time_us == pytest.approx(11900.0)
    assert worst[0].start_latency_us == pytest.approx(100.0)


def test_jitter_is_the_change_of_start_latency_between_ticks() -> None:
    """The tick period's deviation from the nominal one: with start latencies 0.1, 0.3, 0.2,
    0.2, 1.2 ms the intervals between starts are the nominal period + 0.2, -0.1, 0, +1.0 ms."""
    tracker = DeadlineTracker(PERIOD_S)
    for k, start_ms in enumerate([0.1, 0.3, 0.2, 0.2, 1.2]):
        _record(tracker, k, start_ms * 1e-3, start_ms * 1e-3 + 2e-4)
    stats = summarize(tracker.copy(), now_s=1.0)
    assert stats.window_ticks == 5  # the first has no jitter, the others do
    # |jitter| = 200, 100, 0, 1000 us: nearest-rank median 100 us, p99 and max 1000 us
    assert stats.jitter is not None
    assert stats.jitter.p50_us == pytest.approx(100.0, abs=1e-6)
    assert stats.jitter.p99_us == pytest.approx(1000.0, abs=1e-6)
    assert stats.jitter.max_us == pytest.approx(1000.0, abs=1e-6)
    assert stats.start_latency.max_us == pytest.approx(1200.0)
    assert stats.latency.p50_us == pytest.approx(400.0)


def test_a_steady_loop_has_no_jitter_whatever_its_constant_latency() -> None:
    tracker = DeadlineTracker(PERIOD_S)
    for k in range(50):
        _record(tracker, k, 7e-4, 9e-4)
    stats = summarize(tracker.copy(), now_s=1.0)
    assert stats.jitter.max_us == pytest.approx(0.0, abs=1e-6)
    assert stats.start_latency.p50_us == pytest.approx(700.0)


def test_the_rolling_window_forgets_old_ticks_but_the_counts_and_histograms_do_not() -> None:
    tracker = DeadlineTracker(PERIOD_S, window_s=1.0)
    for k in range(300):  # one second of late ticks ...
        _record(tracker, k, 1e-4, 5e-3)
    for k in range(300, 900):  # ... then two seconds on time
        _record(tracker, k, 1e-4, 5e-4)
    stats = summarize(tracker.copy(), now_s=900 * PERIOD_S)
    assert stats.window_misses == 0
    assert stats.latency.max_us == pytest.approx(500.0)
    assert 290 <= stats.window_ticks <= 301
    assert (stats.ticks, stats.misses) == (900, 300)
    assert int(stats.histograms["latency"].sum()) == 900
    assert stats.worst[0].latency_us == pytest.approx(5000.0)


def test_histograms_give_percentiles_over_everything_recorded_to_one_bin() -> None:
    tracker = DeadlineTracker(PERIOD_S)
    latencies_us = [110.0] * 90 + [2010.0] * 9 + [30000.0]  # mid-bin; the last beyond the histogram's range
    for k, lat in enumerate(latencies_us):
        _record(tracker, k, 50e-6, lat * 1e-6)
    hist = tracker.copy().histograms["latency"]
    assert hist.shape == (HISTOGRAM_BINS,) and int(hist.sum()) == 100
    assert histogram_percentile_us(hist, 50) == pytest.approx(120.0)  # the upper edge of bin [100, 120)
    assert histogram_percentile_us(hist, 99) == pytest.approx(2020.0)
    spread = histogram_spread(hist)
    assert spread.max_us == pytest.approx(HISTOGRAM_BINS * HISTOGRAM_BIN_US)  # the overflow bin's edge
    assert histogram_percentile_us(np.zeros(10, dtype=int), 50) is None


# -- the closed loop on a fake clock ---------------------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class _SleepyController:
    """Takes ``step_s`` of the fake clock per step (a controller slower or faster than the period)."""

    failures = 0

    def __init__(self, clock: _Clock, step_s: list[float]) -> None:
        self.clock, self.step_s = clock, step_s
        self.u: np.ndarray | None = None

    def reset(self, u_applied=None) -> None:
        self.u = np.array(u_applied, dtype=float)

    def set_weights(self, weights) -> None:
        pass

    def step(self, x, q_goal_rad):
        self.clock.now += self.step_s.pop(0)
        return type("Out", (), {"u": self.u})()


def _grub_loop(clock: _Clock, steps: list[float]) -> tuple[ClosedLoop, Measurement, np.ndarray]:
    """The Grub's closed loop on ``clock`` with a controller taking ``steps`` (s) per step;
    also a measurement and the input the plant holds."""
    sim = SimulatedPlant.create("grub")
    u = np.asarray(sim.u, dtype=float)
    loop = ClosedLoop(sim.info, load_model("grub"), "ct-mpc", rest_input=np.asarray(sim.rest_input()),
                      factory=lambda *args: _SleepyController(clock, steps), clock=clock)
    loop.apply_requests(0.0, u)
    return loop, sim.read(), u


def test_a_controller_slower_than_the_period_misses_every_deadline_and_is_on_the_worst_list() -> None:
    clock = _Clock()
    period = 1.0 / 300.0
    steps = [0.001, 0.008, 0.001, 0.009, 0.001]  # two steps longer than the 3.3 ms period
    loop, m, u = _grub_loop(clock, list(steps))
    for k in range(len(steps)):
        clock.now = 100.0 + k * 0.01  # due now
        due = clock.now
        loop.run_tick(m, k * period, u, due_wall_s=due)
        clock.now += 2e-4  # the write, after the physics caught up
        loop.tick_done()
    stats = loop.stats()
    assert stats.deadline_misses == 2
    assert stats.deadlines_met == pytest.approx(3 / 5)
    worst = stats.deadline.worst
    assert [round(w.step_time_us) for w in worst[:2]] == [9000, 8000]
    assert worst[0].latency_us == pytest.approx(9200.0)
    assert worst[0].t_s == pytest.approx(3 * period) and worst[0].mode == "ct-mpc"
    assert stats.deadline.step_time.max_us == pytest.approx(9000.0)


def test_a_late_start_counts_too_and_skipped_ticks_lower_the_fraction_met() -> None:
    clock = _Clock()
    loop, m, u = _grub_loop(clock, [0.0005, 0.0005])
    clock.now = 100.0
    loop.run_tick(m, 0.0, u, due_wall_s=100.0 - 0.004)  # began 4 ms late
    loop.tick_done()
    clock.now = 101.0
    loop.run_tick(m, 1.0, u, due_wall_s=101.0)
    loop.tick_done()
    loop.schedule_next(step_index=10_000, dt_s=0.001)  # far behind: ticks skipped
    stats = loop.stats()
    assert stats.deadline_misses == 1
    assert stats.skipped_ticks > 0
    written = stats.deadline.ticks
    assert written == 2
    assert stats.deadlines_met == pytest.approx((2 - 1) / (2 + stats.skipped_ticks))
    assert stats.deadline.worst[0].start_latency_us == pytest.approx(4000.0)


def test_a_tick_counts_once_its_command_is_written_and_only_once() -> None:
    clock = _Clock()
    loop, m, u = _grub_loop(clock, [0.02])
    loop.run_tick(m, 0.0, u, due_wall_s=clock.now)
    # not written yet (a plant switched during the step never is): not counted
    assert loop.stats().deadline.ticks == 0 and loop.stats().deadline_misses == 0
    assert loop.tick_done() is True  # written 20 ms after due: a miss ...
    assert loop.tick_done() is False  # ... accounted once
    assert loop.stats().deadline_misses == 1


def test_reset_stats_starts_the_accounting_over() -> None:
    clock = _Clock()
    loop, m, u = _grub_loop(clock, [0.02])
    loop.run_tick(m, 0.0, u, due_wall_s=clock.now)
    loop.tick_done()
    assert loop.stats().deadline_misses == 1
    loop.reset_stats()
    stats = loop.stats()
    assert (stats.deadline_misses, stats.ticks, stats.deadline.ticks, stats.deadlines_met) == (0, 0, 0, None)
    assert stats.deadline.worst == () and int(stats.deadline.histograms["latency"].sum()) == 0


# -- the runtime and GET /api/loop ---------------------------------------------------------------------


@pytest.fixture
def slow_grub() -> Iterator[tuple[Runtime, TestClient]]:
    clock = SimClock()
    slow = SlowController(2 * PERIOD_S, clock)  # a step of twice the control period
    with SimRuntime("grub", clock=clock, controller_factory=lambda *args: slow, warm_up=False) as rt, \
            TestClient(create_app(rt, None)) as client:
        yield rt, client


def test_a_slow_controller_misses_its_deadlines_in_the_live_loop(slow_grub) -> None:
    rt, _client = slow_grub
    stats = wait_until(lambda: (s := rt.snapshot().control).deadline and s.deadline.ticks >= 10
                       and s.deadline.latency and s, "ten written ticks and their percentiles")
    # every written tick ended at least one step (6.7 ms, two periods) after it was due
    assert stats.deadline_misses == stats.deadline.ticks
    assert stats.deadlines_met == 0.0
    worst = stats.deadline.worst[0]
    assert worst.latency_us > 1e6 * PERIOD_S and worst.step_time_us >= 1e6 * 2 * PERIOD_S - 1.0
    assert worst.mode == "ct-mpc" and 0.0 <= worst.t_s <= rt.sim_time_s()
    assert stats.deadline.latency.p50_us > 1e6 * PERIOD_S


def test_api_loop_reports_the_accounting_and_reset_starts_it_over(slow_grub) -> None:
    rt, client = slow_grub
    # the rolling figures are recomputed every 0.1 s: wait for some with a jitter (two ticks)
    body = wait_until(lambda: (b := client.get("/api/loop").json())["jitter"] and b["deadline_misses"] >= 5 and b,
                      "misses and a jitter")
    assert body["mode"] == "ct-mpc" and body["rate_hz"] == 300.0
    assert body["period_us"] == pytest.approx(1e6 / 300)
    assert body["deadline_misses"] >= 5 and body["skipped_ticks"] >= 1
    assert body["ticks_written"] >= body["deadline_misses"]
    assert 0.0 <= body["deadlines_met"] < 0.5
    for key in ("start_latency", "latency", "jitter", "step_time"):
        spread = body[key]
        assert spread is not None and spread["p50_us"] <= spread["p99_us"] <= spread["max_us"], key
    assert body["worst"] and body["worst"][0]["latency_us"] >= body["latency"]["p99_us"] - 1e-6
    assert body["histograms"] is None  # only when asked
    hist = client.get("/api/loop", params={"histograms": "true"}).json()["histograms"]
    assert set(hist) == {"start_latency", "latency", "jitter", "step_time"}
    assert sum(hist["latency"]) >= body["ticks_written"]
    assert body["t_s"] > 0.0 and body["overruns"] >= 0

    after = client.post("/api/loop/reset").json()
    assert after["deadline_misses"] <= 1 and after["ticks_written"] <= 1  # a tick may land in between
    assert len(after["worst"]) <= 1
    wait_until(lambda: client.get("/api/loop").json()["deadline_misses"] >= 3, "misses again after the reset")


def test_the_state_of_a_fast_controller_has_finite_latencies_and_no_nan() -> None:
    """The real CT-MPC on King Louie: the accounting fills in (values are not judged: the
    machine is shared), and every number GET /api/loop gives is finite."""
    with Runtime("king-louie") as rt, TestClient(create_app(rt, None)) as client:
        wait_until(lambda: rt.snapshot().control.deadline.ticks >= 30, "30 ticks")
        body = client.get("/api/loop").json()
        assert body["ticks_written"] >= 30
        for key in ("start_latency", "latency", "jitter", "step_time"):
            assert all(math.isfinite(v) and v >= 0 for v in body[key].values()), key
        # the tick started after it was due and was written after it started
        assert body["latency"]["p50_us"] >= body["start_latency"]["p50_us"] >= 0
