"""The loop publishes what it carries out (console/loop/events.py), and its consumers read that.

The runtime runs on a simulated clock (SimRuntime): each change is requested, the loop
driven, and the events read back with their sim times.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SimRuntime, free_port, wait_until

from console.goal import build_steps
from console.loop.events import EventLog


def test_an_event_log_numbers_its_events_and_hands_out_the_ones_after_a_number() -> None:
    log = EventLog(capacity=3)
    assert log.last_seq == 0 and log.since(0) == ()
    for k in range(5):
        log.emit(0.1 * k, "goal", f"goal {k}")
    assert log.last_seq == 5
    assert [e.seq for e in log.since(0)] == [3, 4, 5]  # the capacity: the oldest are gone
    assert [e.message for e in log.since(4)] == ["goal 4"]
    assert log.since(5) == () and [e.seq for e in log.recent(2)] == [4, 5]


def test_a_weights_event_says_what_changed_only_when_asked() -> None:
    from controllers.gains import PressureMPCWeights

    old = PressureMPCWeights(alpha=(10.0,), beta=(0.7,), gamma=(5e-5,), p_target_kpa=(35.0,))
    new = old.model_copy(update={"alpha": (12.0,)})
    event = EventLog().emit(1.5, "gains", "MPC weights changed", old=old, new=new)
    assert event.text() == "MPC weights changed: alpha: [10.0] -> [12.0]"


def _kinds(rt, after: int = 0) -> list[tuple[str, str]]:
    return [(e.kind, e.message) for e in rt.snapshot().events if e.seq > after]


def test_the_loop_publishes_each_change_as_it_carries_it_out() -> None:
    with SimRuntime("grub", controller="mrac-mpc", warm_up=False) as rt:
        rt.advance(0.1)
        start = rt.snapshot().events[-1].seq if rt.snapshot().events else 0
        rt.patch_weights({"alpha": [12.0]})
        rt.advance(0.05)
        gains = [e for e in rt.snapshot().events if e.seq > start and e.kind == "gains"]
        assert len(gains) == 1 and gains[0].t_s == pytest.approx(0.1, abs=0.01)  # swapped in at the next iteration
        assert f"alpha: [{rt.default_weights().alpha[0]}] -> [12.0]" in gains[0].text()

        rt.start_goal("steps", build_steps(rt.info, 10.0, 1.0, (0,)), repeat=True)
        rt.set_law("composite-mpc")
        rt.patch_adaptive_gains({"sigma": 0.5})
        rt.set_payload(0.5)
        rt.advance(0.1)
        rt.engage_estop("test")
        rt.clear_estop()
        rt.advance(0.05)
        seen = _kinds(rt, start)
        kinds = [k for k, _m in seen]
        for kind in ("goal", "adaptive_gains", "payload", "estop"):
            assert kind in kinds, (kind, seen)
        assert ("payload", "payload 0 kg -> 0.5 kg") in seen
        assert ("estop", "EMERGENCY STOP engaged (test)") in seen and ("estop", "emergency stop cleared") in seen
        # the e-stop stopped the goal: said as it happened, after the engagement
        assert kinds.index("estop") < len(kinds) - 1 - kinds[::-1].index("goal")
        times = [e.t_s for e in rt.snapshot().events]
        assert times == sorted(times) and all(np.isfinite(times))


def test_a_law_switch_on_the_running_controller_is_an_event() -> None:
    with SimRuntime("grub", controller="mrac-mpc", warm_up=False) as rt:
        rt.advance(0.05)
        rt.set_law("none")
        rt.advance(0.05)
        assert ("law", "adaptive law mrac-mpc -> none") in _kinds(rt)


def test_controller_faults_are_events() -> None:
    class Broken:
        failures = 0

        def reset(self, u_applied=None) -> None:
            pass

        def set_weights(self, weights) -> None:
            pass

        def step(self, x, q_goal):
            raise ZeroDivisionError("boom")

    with SimRuntime("grub", controller_factory=lambda *args: Broken(), warm_up=False) as rt:
        rt.advance(0.05)
        faults = [e for e in rt.snapshot().events if e.kind == "fault"]
        assert faults and "boom" in faults[0].message and faults[0].level == "ERROR"


def test_the_3d_view_marks_gain_changes_at_the_loops_times() -> None:
    from console.presets import PresetStore
    from console.viewer import Viewer

    with SimRuntime("grub", warm_up=False) as rt:
        viewer = Viewer(rt, port=free_port(), presets=PresetStore())
        viewer.start()
        try:
            view = wait_until(lambda: viewer._view, "the plant's view")  # noqa: SLF001
            rt.advance(0.2)
            wait_until(lambda: view.events_seen is not None, "the view to look at the events")
            rt.patch_weights({"alpha": [15.0]})
            rt.advance(0.05)
            t_change = [e.t_s for e in rt.snapshot().events if e.kind == "gains"][-1]
            wait_until(lambda: t_change in view.gain_change_times_s, "the marker")
        finally:
            viewer.stop()
