"""The e-stop on a real robot (issue 12: "an e-stop that acts at once on every path").

Pure logic first: :class:`HardwarePlant` offline on a fake clock, its publishers replaced
by recorders, so what would go over rosbridge is checked message by message. Then end to
end, marked ``realtime``: the console's :class:`Runtime` driving the plant over rosbridge
to the hardware emulator in its own process, as ``softarm serve --hardware`` does; the
robot's side logs every command it receives with its arrival time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

roslibpy = pytest.importorskip("roslibpy")

from conftest import wait_until  # noqa: E402

from plant.hardware.config import example_path, load_hardware_config  # noqa: E402
from plant.hardware.emulator_process import EmulatorProcess  # noqa: E402
from plant.hardware.plant import HardwarePlant  # noqa: E402
from plant.interface import Command, Fault  # noqa: E402
from plant.simulator import SimConfig  # noqa: E402

Q0 = np.array([0.3, -0.2, 0.4, 0.5, 0.0, 0.3, 0.0])  # Baxter, away from its limits
NOISE = dict(q_noise_std_rad=1e-5, pressure_noise_std_kpa=0.01)  # the freeze check counts on sensor noise
# End to end the watchdog's stale check is not what is tested: on 2 cores shared with other work
# (load averages of 6 seen) the emulator's process is starved now and then for a few hundred ms,
# and a stale latch would stop the refill between e-stops. The jump check does not depend on it.
STALE_S = 1.0


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class _Recorder:
    """Stands in for an advertised roslibpy topic: keeps what the bridge publishes on it."""

    def __init__(self, sent: list, name: str) -> None:
        self.sent, self.name = sent, name

    def publish(self, message) -> None:
        self.sent.append((self.name, dict(message)))


def _offline(plant: str, clock: FakeClock, **safety):
    """An offline HardwarePlant on ``clock`` (no sensor is stale for 100 s) whose command
    topics record what would be sent: (plant, sent, config)."""
    cfg = load_hardware_config(example_path(plant))
    cfg = cfg.model_copy(update={"safety": cfg.safety.model_copy(update={"stale_s": 100.0, **safety})})
    hp = HardwarePlant(cfg, connect=False, clock=clock)
    sent: list[tuple[str, dict]] = []
    hp._pubs = {name: _Recorder(sent, name) for name in hp._commands}  # what connect() would advertise
    return hp, sent, cfg


def _desired(sent: list, cfg) -> list[list[float]]:
    name = cfg.topics.desired_pressures.name
    return [m["data"] for topic, m in sent if topic == name]


def _ramp_up(hp: HardwarePlant, clock: FakeClock, kpa: float) -> None:
    """Write ``kpa`` to every chamber until the rate limiter lets it all through."""
    for _ in range(1000):
        clock.t += 0.02
        if np.all(hp.write(Command(np.full(hp.info.n_inputs, kpa))).applied == kpa):
            return
    raise AssertionError("the ramp did not arrive")


# -- pure logic: the plant ------------------------------------------------------------
def test_the_safe_state_vents_in_its_first_message_past_a_slow_rate_limiter_and_refills_at_the_rate():
    clock = FakeClock()
    hp, sent, cfg = _offline("king-louie", clock, max_pressure_rate_kpa_s=50.0)
    _ramp_up(hp, clock, 100.0)
    sent.clear()
    clock.t += 0.001
    status = hp.write_safe_state()
    assert status.ok and np.all(status.applied == 0.0)
    # heartbeat and command, the command all zeros: no 50 kPa/s ramp (100 kPa would take 2 s)
    assert [topic for topic, _ in sent] == [cfg.topics.heartbeat.name, cfg.topics.desired_pressures.name]
    assert _desired(sent, cfg) == [[0.0] * 8]
    # while the e-stop holds, every resend (and a keepalive) is the safe state again
    for _ in range(5):
        clock.t += 1 / 300
        hp.write_safe_state()
    clock.t += 0.01
    assert hp.keepalive()
    assert _desired(sent, cfg) == [[0.0] * 8] * 7
    assert not hp.watchdog.latched  # the operator's e-stop, not a fault
    # released by the next command: it refills at the configured rate from what the chambers hold
    raw = cfg.raw_from_kpa(np.full(8, 40.0))  # vented part-way
    hp._on_message(cfg.topics.pressures.name, "pressures", None, {"data": [float(v) for v in raw]})
    clock.t += 0.01
    s = hp.write(Command(np.full(8, 100.0)))
    np.testing.assert_allclose(s.applied, 40.0 + 50.0 * 0.01)
    assert s.faults & Fault.CLAMPED_COMMAND


def test_a_rejected_command_during_the_estop_keeps_the_safe_state():
    clock = FakeClock()
    hp, sent, cfg = _offline("grub", clock, max_pressure_rate_kpa_s=50.0)
    _ramp_up(hp, clock, 80.0)
    hp.write_safe_state()
    clock.t += 0.01
    s = hp.write(Command(np.array([math.nan, 10.0])))
    assert not s.ok and np.all(s.applied == 0.0)
    assert _desired(sent, cfg)[-1] == [0.0, 0.0]


def test_the_estop_over_rest_sends_a_real_robot_zeros_first_and_only_zeros_while_engaged():
    """The console's path (POST /api/estop -> the loop thread -> Runtime._enter_safe_state), on
    an offline robot whose clock stands still: its rate limiter would let nothing through."""
    from fastapi.testclient import TestClient

    from console.app import create_app
    from console.runtime import Runtime

    clock = FakeClock()
    hp, sent, cfg = _offline("king-louie", clock, max_pressure_rate_kpa_s=50.0)
    _ramp_up(hp, clock, 100.0)
    sent.clear()
    with Runtime("king-louie", controller="open-loop", plant_factory=lambda _name: hp, warm_up=False) as rt, \
            TestClient(create_app(rt, None)) as client:
        assert _desired(sent, cfg) == []  # open loop, the clock still: the loop sends nothing
        assert client.post("/api/estop", json={"reason": "test"}).json()["engaged"]
        assert _desired(sent, cfg)[0] == [0.0] * 8
        wait_until(lambda: len(_desired(sent, cfg)) >= 5, "the safe state resent once per command period")
        assert np.all(rt.command == 0.0)
        assert all(u == [0.0] * 8 for u in _desired(sent, cfg))


def _joint_states(hp: HardwarePlant, q: np.ndarray) -> None:
    """One JointState message from the robot, as roslibpy hands it to the bridge."""
    msg = {"name": list(hp.info.joint_names), "position": [float(v) for v in q], "velocity": [0.0] * len(q)}
    hp._on_message(hp.config.topics.joint_states.name, "joint_states", None, msg)


def test_baxter_holds_the_position_from_before_a_joint_jump_not_the_glitch():
    clock = FakeClock()
    hp, sent, cfg = _offline("baxter", clock)
    for k in range(10):  # the arm creeps: each sample is new
        clock.t += 0.01
        _joint_states(hp, Q0 + 1e-3 * k)
    before = Q0 + 9e-3
    glitch = before.copy()
    glitch[3] += math.radians(40.0)
    clock.t += 0.01
    _joint_states(hp, glitch)
    assert hp.watchdog.latched and hp.watchdog.latched_causes[0].kind == "jump"
    commands = [m["command"] for topic, m in sent if topic == cfg.topics.joint_command.name]
    np.testing.assert_allclose(commands[-1], before)  # sent at once, from roslibpy's thread
    # every write meanwhile holds it, whatever the loop asks, and so does the e-stop
    clock.t += 0.005
    s = hp.write(Command(np.zeros(7)))
    assert not s.ok and "watchdog latched" in s.message
    np.testing.assert_allclose(s.applied, before)
    np.testing.assert_allclose(hp.write_safe_state().applied, before)
    # read() reports the newest sample, the glitch, flagged
    m = hp.read()
    assert m.faults & Fault.SENSOR_JUMP
    np.testing.assert_allclose(m.q_rad, glitch)


def test_baxters_estop_holds_the_newest_position_and_keeps_it_while_the_arm_moves():
    clock = FakeClock()
    hp, sent, cfg = _offline("baxter", clock)
    for k in range(5):
        clock.t += 0.01
        _joint_states(hp, Q0 + 1e-3 * k)
    held = hp.write_safe_state().applied
    np.testing.assert_allclose(held, Q0 + 4e-3)
    clock.t += 0.01
    _joint_states(hp, Q0 + 5e-3)  # it sags a little under the hold: the hold does not follow
    np.testing.assert_allclose(hp.write_safe_state().applied, held)
    clock.t += 0.01
    np.testing.assert_allclose(hp.write(Command(Q0)).applied, Q0)  # released by the next command


# -- end to end: the Runtime over rosbridge to the emulator ---------------------------
def _serve(plant: str, sim_config: SimConfig):
    """The emulator in its process and a HardwarePlant on it (stale_s: STALE_S)."""
    config = load_hardware_config(example_path(plant))
    emulator = EmulatorProcess(plant, config, sim_config=sim_config).start()
    try:
        cfg = config.model_copy(update={
            "rosbridge": config.rosbridge.model_copy(update={"port": emulator.port}),
            "safety": config.safety.model_copy(update={"stale_s": STALE_S}),
        })
        return emulator, HardwarePlant(cfg)
    except BaseException:
        emulator.stop()
        raise


@pytest.mark.realtime
def test_the_operators_estop_reaches_king_louie_as_zeros_within_a_command_period():
    """20 e-stops on King Louie under CT-MPC (chambers refilled to 20 kPa on average before
    each). Strict: no ramp (the first command the loop sends once it takes the request is
    all zeros: at most one command of the control tick under way comes before it) and
    nothing but zeros while engaged. Loose: the latency, one command period asked."""
    from console.bench_bridge import estop_trials
    from console.runtime import Runtime

    emulator, hp = _serve("king-louie", SimConfig(**NOISE))
    try:
        with Runtime("king-louie", plant_factory=lambda _name: hp) as rt:  # ct-mpc, as serve --hardware
            trials = estop_trials(rt, hp, emulator, 20, refill_kpa=20.0)
    finally:
        hp.close()
        emulator.stop()
    latencies_ms = [t["latency_s"] * 1e3 for t in trials]
    print(f"\ne-stop request -> robot receives 0 kPa: median {np.median(latencies_ms):.2f} ms, "
          f"worst {max(latencies_ms):.2f} ms; first command sent after the request all zeros in "
          f"{sum(t['first_is_safe'] for t in trials)}/20 (else a control tick under way)")
    for t in trials:
        assert t["before_safe"] <= 1, t  # the old path: a ramp at 1000 kPa/s, 3.3 kPa a command
        assert t["held_safe"], t
    # one command period asked (the benchmark measures it); loose here: the median within 10 periods,
    # and no try stuck (a stall of this shared 2-core machine took one to 180 ms once)
    assert np.median(latencies_ms) < 10 * hp.write_period_s * 1e3
    assert max(latencies_ms) < 1000.0


@pytest.mark.realtime
def test_baxter_through_the_emulator_holds_the_position_from_before_an_injected_joint_jump():
    from console.runtime import Runtime

    emulator, hp = _serve("baxter", SimConfig(**NOISE))  # at rest under CT-MPC: it stays where it is
    joint = hp.info.joint_names[3]
    try:
        with Runtime("baxter", plant_factory=lambda _name: hp):
            wait_until(lambda: emulator.stats()["commands"]["received"] > 50, "the loop to command Baxter")
            assert not hp.watchdog.latched, hp.watchdog.reason
            emulator.inject({"fault": "jump", "topic": hp.config.topics.joint_states.name, "joint": joint,
                             "offset_rad": math.radians(40.0)})
            status = wait_until(lambda: (lambda s: s if s["safe_state_sent_at_s"] else None)(hp.hardware_status()),
                                "the watchdog to act on the jump")
            assert status["causes"][0]["kind"] == "jump", status["reason"]
            held = np.asarray(wait_until(lambda: (lambda u: u.tolist() if np.allclose(u, hp.u) else None)(
                emulator.sim_u()), "the robot to take the hold"))
            true_q = emulator.sim_state()[7:14]  # the arm's angles: [qd, q]
    finally:
        hp.close()
        emulator.stop()
    # the hold is where the arm is (the glitch did not move it), not where the glitch put the elbow
    assert np.abs(held - true_q).max() < math.radians(1.0), (np.degrees(held - true_q), status["reason"])
