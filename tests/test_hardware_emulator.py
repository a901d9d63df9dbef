"""The hardware emulator (plant/hardware/emulator.py), driven as the real bridge drives a
robot: through roslibpy over the rosbridge WebSocket protocol.

Timing checks are deliberately loose (rates within tens of percent, gaps of a few
hundred ms): these 2 cores are shared, and what is tested is that rates, faults and
commands have their effect, not how exactly Python keeps time. Protocol errors are
checked with a plain WebSocket client (roslibpy cannot send malformed JSON and drops
``status`` messages).
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

roslibpy = pytest.importorskip("roslibpy")

from plant.hardware.config import load_hardware_config  # noqa: E402
from plant.hardware.emulator import (  # noqa: E402
    FAULT_TOPIC,
    EmulatorError,
    HardwareEmulator,
    default_config_path,
)
from plant.hardware.kinematics import SensorKinematics  # noqa: E402
from plant.simulator import SimConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PLANTS = ("grub", "king-louie", "baxter")


def _config(plant: str):
    return load_hardware_config(default_config_path(plant))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(predicate, timeout_s: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Recorder:
    """Messages per topic with their wall-clock arrival times (roslibpy calls back
    from its reactor thread)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.messages: dict[str, list[tuple[float, dict]]] = collections.defaultdict(list)

    def subscribe(self, ros, name: str, type_: str):
        topic = roslibpy.Topic(ros, name, type_)

        def on_message(msg, name=name):
            with self.lock:
                self.messages[name].append((time.time(), dict(msg)))

        topic.subscribe(on_message)
        return topic

    def get(self, name: str) -> list[tuple[float, dict]]:
        with self.lock:
            return list(self.messages[name])

    def count(self, name: str) -> int:
        with self.lock:
            return len(self.messages[name])

    def clear(self) -> None:
        with self.lock:
            self.messages.clear()


def _stamp_s(msg: dict) -> float:
    stamp = msg["header"]["stamp"]
    return stamp["secs"] + stamp["nsecs"] * 1e-9


def _pose(msg: dict):
    p, o = msg["pose"]["position"], msg["pose"]["orientation"]
    return np.array([p["x"], p["y"], p["z"]]), np.array([o["x"], o["y"], o["z"], o["w"]])


@pytest.fixture
def start_emulator():
    """start_emulator(plant, **kwargs) -> a started emulator, stopped after the test."""
    started: list[HardwareEmulator] = []

    def start(plant: str, **kwargs) -> HardwareEmulator:
        emulator = HardwareEmulator(plant, _config(plant), **kwargs).start()
        started.append(emulator)
        return emulator

    yield start
    for emulator in started:
        emulator.stop()


@pytest.fixture
def connect():
    """connect(emulator) -> a connected roslibpy.Ros, closed before the emulator stops."""
    clients = []

    def open_(emulator: HardwareEmulator):
        ros = roslibpy.Ros("127.0.0.1", emulator.port)
        ros.run(timeout=10)
        clients.append(ros)
        return ros

    yield open_
    for ros in clients:
        ros.close()


def _wait_subscribed(emulator: HardwareEmulator, recorder: Recorder, names) -> None:
    _wait_for(lambda: all(recorder.count(n) > 0 for n in names), 10.0, f"first messages on {list(names)}")


# -- sensor topics ----------------------------------------------------------------------
@pytest.mark.parametrize("plant", PLANTS)
def test_each_sensor_topic_arrives_at_about_its_rate(plant, start_emulator, connect):
    emulator = start_emulator(plant)
    ros = connect(emulator)
    topics = emulator.stats()["topics"]
    assert topics, f"{plant}: no sensor topics"
    recorder = Recorder()
    for name, t in topics.items():
        recorder.subscribe(ros, name, t["type"])
    _wait_subscribed(emulator, recorder, topics)
    recorder.clear()
    window_s = 1.5
    time.sleep(window_s)
    stats = emulator.stats()["topics"]
    for name, t in topics.items():
        got = recorder.count(name) / window_s
        assert 0.6 * t["target_hz"] <= got <= 1.2 * t["target_hz"], (name, got, t["target_hz"])
        assert t["target_hz"] == min(t["configured_hz"], emulator.max_publish_hz)
        assert stats[name]["achieved_hz"] >= 0.6 * t["target_hz"], (name, stats[name])
        assert stats[name]["published"] > 0 and stats[name]["sent"] > 0


def test_the_topics_are_those_of_the_hardware_file(start_emulator):
    config = _config("king-louie")
    emulator = start_emulator("king-louie")
    names = emulator.topic_names()
    expected = {config.topics.pressures.name, config.topics.desired_pressures.name, config.topics.heartbeat.name,
                FAULT_TOPIC, *(t.name for t in config.topics.trackers.values())}
    assert set(names) == expected
    assert names[config.topics.trackers["hand"].name] == "geometry_msgs/PoseStamped"


def test_raw_pressures_read_as_the_simulated_chambers_through_the_calibration(start_emulator, connect):
    emulator = start_emulator("king-louie")
    config = emulator.config
    ros = connect(emulator)
    recorder = Recorder()
    name = config.topics.pressures.name
    recorder.subscribe(ros, name, config.topics.pressures.type)
    _wait_subscribed(emulator, recorder, [name])
    _, msg = recorder.get(name)[-1]
    raw = np.array(msg["data"])
    assert raw.shape == (config.mapping.raw_channels,)
    n = emulator.info.n_joints
    p_true = emulator.sim.state[2 * n:]  # at rest, the chambers hold the rest pressure
    assert not np.allclose(raw, p_true), "raw readings must not already be kPa"
    np.testing.assert_allclose(config.pressures_kpa(raw), p_true, atol=1e-6)


def test_tracker_poses_decode_to_the_simulators_joint_angles(start_emulator, connect):
    q0 = (0.3, -0.4, 0.5, -0.3)  # released away from rest: the arm swings while we listen
    emulator = start_emulator("king-louie", sim_config=SimConfig(initial_q_rad=q0))
    kin = SensorKinematics.for_plant("king-louie", emulator.config)
    trackers = emulator.config.topics.trackers
    ros = connect(emulator)
    recorder = Recorder()
    for t in trackers.values():
        recorder.subscribe(ros, t.name, t.type)
    _wait_subscribed(emulator, recorder, [t.name for t in trackers.values()])
    time.sleep(0.5)
    by_stamp: dict[tuple, dict] = collections.defaultdict(dict)
    for sensor, t in trackers.items():
        for _, msg in recorder.get(t.name):
            stamp = msg["header"]["stamp"]
            by_stamp[(stamp["secs"], stamp["nsecs"])][sensor] = _pose(msg)
    complete = {k: v for k, v in by_stamp.items() if len(v) == len(trackers)}
    assert len(complete) >= 10, f"only {len(complete)} samples with every tracker"
    spread = []
    for (secs, nsecs), poses in complete.items():
        truth = emulator.truth({"secs": secs, "nsecs": nsecs})
        assert truth is not None
        np.testing.assert_allclose(kin.joint_angles(poses), truth, atol=1e-6)
        spread.append(truth)
    assert np.ptp(np.array(spread), axis=0).max() > 0.01, "the arm should have moved while sampled"


def test_the_grub_imu_decodes_to_the_joint_angle(start_emulator, connect):
    emulator = start_emulator("grub", sim_config=SimConfig(initial_q_rad=(0.4,)))
    kin = SensorKinematics.for_plant("grub", emulator.config)
    imu = emulator.config.topics.imu
    ros = connect(emulator)
    recorder = Recorder()
    recorder.subscribe(ros, imu.name, imu.type)
    _wait_subscribed(emulator, recorder, [imu.name])
    # push the joint now, so that it moves while sampled however long the start took (from q0
    # under the rest input it settles within about a second)
    desired = roslibpy.Topic(ros, emulator.config.topics.desired_pressures.name, "std_msgs/Float64MultiArray")
    first = recorder.count(imu.name)
    push = roslibpy.Message({"layout": {"dim": [], "data_offset": 0}, "data": [100.0, 10.0]})
    _wait_for(lambda: desired.publish(push) or np.allclose(emulator.sim_u(), [100.0, 10.0]), 10.0,
              "the emulator to take the push")  # sent again each poll until the valves hold it

    def distinct() -> int:  # samples of distinct physics steps (a stalled physics thread repeats one)
        return len({_stamp_s(m) for _, m in recorder.get(imu.name)[first:]})

    _wait_for(lambda: distinct() >= 40, 20.0, "40 IMU samples of distinct physics steps after the push")
    messages = recorder.get(imu.name)[first:]
    qs, ts, omegas = [], [], []
    for _, msg in messages:
        o = msg["orientation"]
        q = kin.joint_angles({"imu": (np.zeros(3), np.array([o["x"], o["y"], o["z"], o["w"]]))})
        np.testing.assert_allclose(q, emulator.truth(msg["header"]["stamp"]), atol=1e-6)
        # an accelerometer reads +g up; its norm is g (quasi-static)
        a = msg["linear_acceleration"]
        assert math.isclose(math.hypot(a["x"], a["y"], a["z"]), 9.80665, rel_tol=1e-9)
        w = msg["angular_velocity"]
        qs.append(q[0])
        ts.append(_stamp_s(msg))
        omegas.append([w["x"], w["y"], w["z"]])
    # the gyro reads the joint rate about the (unit) joint axis: against a finite
    # difference of the decoded angle (trapezoid: the mean rate over each interval)
    omegas = np.array(omegas)
    axis = omegas[np.argmax(np.linalg.norm(omegas, axis=1))]
    assert np.linalg.norm(axis) > 0.1, "the joint should be moving"
    rate = omegas @ (axis / np.linalg.norm(axis))
    assert np.allclose(np.linalg.norm(omegas, axis=1), np.abs(rate), atol=1e-9)  # about one axis
    dt = np.diff(ts)
    keep = dt > 1e-4
    fd = (np.diff(qs) / np.where(keep, dt, 1.0))[keep]
    mid = ((rate[1:] + rate[:-1]) / 2)[keep]
    mid *= np.sign(fd @ mid)
    assert np.abs(mid - fd).max() < 0.05 * np.abs(fd).max() + 0.02, np.abs(mid - fd).max()


def test_baxter_joint_states_are_the_simulated_angles(start_emulator, connect):
    emulator = start_emulator("baxter")
    topic = emulator.config.topics.joint_states
    ros = connect(emulator)
    recorder = Recorder()
    recorder.subscribe(ros, topic.name, topic.type)
    _wait_subscribed(emulator, recorder, [topic.name])
    _, msg = recorder.get(topic.name)[-1]
    assert tuple(msg["name"]) == emulator.info.joint_names
    np.testing.assert_allclose(msg["position"], emulator.truth(msg["header"]["stamp"]), atol=1e-12)


# -- commands -----------------------------------------------------------------------------
def test_desired_pressures_move_the_joint(start_emulator, connect):
    emulator = start_emulator("grub")
    ros = connect(emulator)
    desired = roslibpy.Topic(ros, emulator.config.topics.desired_pressures.name, "std_msgs/Float64MultiArray")
    n = emulator.info.n_joints
    q_start = emulator.sim.state[n]
    u = [100.0, 10.0]  # order of PlantInfo.input_names: p+ high, p- low drives q positive
    for _ in range(30):
        desired.publish(roslibpy.Message({"layout": {"dim": [], "data_offset": 0}, "data": u}))
        time.sleep(0.02)
    _wait_for(lambda: emulator.sim.state[n] - q_start > 0.05, 5.0, "the joint to move")
    np.testing.assert_allclose(emulator.sim.u, u)
    stats = emulator.stats()["commands"]
    assert stats["received"] >= 25 and stats["rejected"] == 0
    assert stats["last_age_s"] is not None and stats["last_age_s"] < 5.0


def test_baxter_joint_command_moves_the_named_joint(start_emulator, connect):
    emulator = start_emulator("baxter")
    ros = connect(emulator)
    topic = emulator.config.topics.joint_command
    command = roslibpy.Topic(ros, topic.name, topic.type)
    command.publish(roslibpy.Message({"mode": 1, "names": ["right_s0"], "command": [0.4]}))
    _wait_for(lambda: emulator.sim.state[7] > 0.3, 5.0, "right_s0 to move toward 0.4 rad")
    assert emulator.sim.u[0] == pytest.approx(0.4)
    np.testing.assert_allclose(emulator.sim.u[1:], 0.0)  # the joints not named keep their command


def test_the_robot_logs_every_command_with_its_arrival_time_and_heartbeat(start_emulator, connect):
    emulator = start_emulator("grub")
    config = emulator.config
    ros = connect(emulator)
    heartbeat = roslibpy.Topic(ros, config.topics.heartbeat.name, "std_msgs/UInt32")
    desired = roslibpy.Topic(ros, config.topics.desired_pressures.name, "std_msgs/Float64MultiArray")
    t0 = time.perf_counter()
    for k in range(1, 4):  # as the bridge sends them: the heartbeat, then its command
        heartbeat.publish(roslibpy.Message({"data": k}))
        desired.publish(roslibpy.Message({"data": [10.0 * k, 5.0]}))
    desired.publish(roslibpy.Message({"data": [1.0, 2.0, 3.0]}))  # malformed: logged, not applied
    _wait_for(lambda: len(emulator.commands_after(t0, None)) == 4, 5.0, "four commands in the log")
    log = emulator.commands_after(t0, None)
    assert [c["heartbeat"] for c in log] == [1, 2, 3, 3]
    assert [c["u"] for c in log] == [[10.0, 5.0], [20.0, 5.0], [30.0, 5.0], None]
    assert [c["applied"] for c in log] == [True, True, True, False]
    arrivals = [c["perf_s"] for c in log]
    assert t0 < arrivals[0] and arrivals == sorted(arrivals) and arrivals[-1] <= time.perf_counter()
    assert emulator.commands_after(arrivals[0]) == log[1:2]  # the first one after a time
    assert emulator.commands_after(arrivals[-1], None) == []


def test_a_malformed_command_is_rejected_and_the_input_kept(start_emulator, connect):
    emulator = start_emulator("grub")
    ros = connect(emulator)
    desired = roslibpy.Topic(ros, emulator.config.topics.desired_pressures.name, "std_msgs/Float64MultiArray")
    u_before = emulator.sim.u
    desired.publish(roslibpy.Message({"data": [1.0, 2.0, 3.0]}))  # 3 values for 2 chambers
    _wait_for(lambda: emulator.stats()["commands"]["rejected"] == 1, 5.0, "the rejection")
    np.testing.assert_array_equal(emulator.sim.u, u_before)


def test_a_stale_heartbeat_vents_the_chambers_and_refuses_commands(start_emulator, connect):
    emulator = start_emulator("grub", heartbeat_timeout_s=0.5)  # the file's 0.1 s is tight for a loaded CI
    config = emulator.config
    ros = connect(emulator)
    heartbeat = roslibpy.Topic(ros, config.topics.heartbeat.name, "std_msgs/UInt32")
    desired = roslibpy.Topic(ros, config.topics.desired_pressures.name, "std_msgs/Float64MultiArray")
    for i in range(15):
        heartbeat.publish(roslibpy.Message({"data": i}))
        time.sleep(0.02)
    _wait_for(lambda: emulator.stats()["heartbeat"]["received"] == 15, 5.0, "the heartbeats")
    assert not emulator.stats()["heartbeat"]["stale"]
    _wait_for(lambda: emulator.stats()["heartbeat"]["stale"], 2.0, "the heartbeat to go stale")
    hb = emulator.stats()["heartbeat"]
    assert hb["stale_events"] == 1 and hb["age_s"] > 0.5
    np.testing.assert_array_equal(emulator.sim.u, [0.0, 0.0])  # safe_state "vent"
    desired.publish(roslibpy.Message({"data": [50.0, 50.0]}))
    _wait_for(lambda: emulator.stats()["commands"]["rejected"] == 1, 5.0, "the refused command")
    np.testing.assert_array_equal(emulator.sim.u, [0.0, 0.0])
    heartbeat.publish(roslibpy.Message({"data": 15}))
    _wait_for(lambda: not emulator.stats()["heartbeat"]["stale"], 5.0, "the heartbeat to resume")
    desired.publish(roslibpy.Message({"data": [50.0, 50.0]}))
    _wait_for(lambda: np.allclose(emulator.sim.u, [50.0, 50.0]), 5.0, "the command after the heartbeat resumed")


# -- faults ---------------------------------------------------------------------------------
def _publish_fault(ros, fault: dict) -> None:
    roslibpy.Topic(ros, FAULT_TOPIC, "std_msgs/String").publish(roslibpy.Message({"data": json.dumps(fault)}))


def test_drop_stops_a_topic_for_its_duration(start_emulator, connect):
    emulator = start_emulator("king-louie")
    ros = connect(emulator)
    hand = emulator.config.topics.trackers["hand"].name
    torso = emulator.config.topics.trackers["torso"].name
    recorder = Recorder()
    recorder.subscribe(ros, hand, "geometry_msgs/PoseStamped")
    recorder.subscribe(ros, torso, "geometry_msgs/PoseStamped")
    _wait_subscribed(emulator, recorder, [hand, torso])
    _publish_fault(ros, {"fault": "drop", "topic": hand, "duration_s": 0.6})  # at run time, over the topic
    _wait_for(lambda: emulator.stats()["faults"], 5.0, "the fault to arrive")

    def resumed() -> bool:  # the gap seen, and ten poses of the hand after it
        arrivals = np.array([t for t, _ in recorder.get(hand)])
        if len(arrivals) < 3:
            return False
        gaps = np.diff(arrivals)
        return gaps.max() >= 0.45 and len(arrivals) - 1 - int(np.argmax(gaps)) >= 10

    _wait_for(resumed, 30.0, "the hand's tracker to resume after its drop")
    arrivals = np.array([t for t, _ in recorder.get(hand)])
    gaps = np.diff(arrivals)
    k = int(np.argmax(gaps))
    assert 0.45 <= gaps[k] <= 1.5, gaps[k]  # one gap of about 0.6 s (longer only by the machine's stalls)
    torso_t = np.array([t for t, _ in recorder.get(torso)])
    during = np.count_nonzero((torso_t > arrivals[k]) & (torso_t < arrivals[k + 1]))
    assert during >= 10, during  # the other trackers went on meanwhile (120 Hz: about 70 in 0.6 s)
    _wait_for(lambda: emulator.stats()["faults"] == [], 10.0, "the drop to expire")


def test_freeze_repeats_the_last_pose_with_fresh_stamps(start_emulator, connect):
    emulator = start_emulator("king-louie", sim_config=SimConfig(initial_q_rad=(0.3, -0.4, 0.5, -0.3)))
    ros = connect(emulator)
    hand = emulator.config.topics.trackers["hand"].name
    recorder = Recorder()
    recorder.subscribe(ros, hand, "geometry_msgs/PoseStamped")
    _wait_subscribed(emulator, recorder, [hand])
    emulator.inject({"fault": "freeze", "topic": hand})
    time.sleep(0.1)
    recorder.clear()
    time.sleep(0.4)
    frozen = recorder.get(hand)
    assert len(frozen) >= 10
    positions = np.array([_pose(m)[0] for _, m in frozen])
    assert np.ptp(positions, axis=0).max() == 0.0  # the same pose over and over
    stamps = [_stamp_s(m) for _, m in frozen]
    # ... with new stamps (the nasty case); two ticks may share a physics sample when
    # the physics thread was starved, so "mostly" new
    assert np.all(np.diff(stamps) >= 0) and np.mean(np.diff(stamps) > 0) > 0.7
    truth = emulator.truth(frozen[-1][1]["header"]["stamp"])
    moving = SensorKinematics.for_plant("king-louie", emulator.config).poses(truth)["hand"][0]
    assert np.linalg.norm(moving - positions[-1]) > 1e-3  # the arm went on moving
    emulator.clear_faults()
    recorder.clear()
    time.sleep(0.3)
    positions = np.array([_pose(m)[0] for _, m in recorder.get(hand)])
    assert np.ptp(positions, axis=0).max() > 0.0


def test_jump_offsets_one_pose_once(start_emulator, connect):
    emulator = start_emulator("king-louie")
    kin = SensorKinematics.for_plant("king-louie", emulator.config)
    ros = connect(emulator)
    hand = emulator.config.topics.trackers["hand"].name
    recorder = Recorder()
    recorder.subscribe(ros, hand, "geometry_msgs/PoseStamped")
    _wait_subscribed(emulator, recorder, [hand])
    recorder.clear()
    emulator.inject({"fault": "jump", "topic": hand, "offset_m": [0.0, 0.0, 0.25]})
    time.sleep(0.5)
    errors = []
    for _, msg in recorder.get(hand):
        expected = kin.poses(emulator.truth(msg["header"]["stamp"]))["hand"][0]
        errors.append(_pose(msg)[0] - expected)
    errors = np.array(errors)
    jumped = np.flatnonzero(np.abs(errors).max(axis=1) > 1e-9)
    assert len(jumped) == 1, errors
    np.testing.assert_allclose(errors[jumped[0]], [0.0, 0.0, 0.25], atol=1e-9)
    assert emulator.stats()["faults"] == []  # a one-off jump is spent


def test_jump_offsets_one_joint_angle_once(start_emulator, connect):
    emulator = start_emulator("baxter")
    topic = emulator.config.topics.joint_states
    ros = connect(emulator)
    recorder = Recorder()
    recorder.subscribe(ros, topic.name, topic.type)
    _wait_subscribed(emulator, recorder, [topic.name])
    recorder.clear()
    emulator.inject({"fault": "jump", "topic": topic.name, "joint": "right_e1", "offset_rad": 0.7})
    _wait_for(lambda: emulator.stats()["faults"] == [] and recorder.count(topic.name) > 10, 5.0,
              "the jump to be spent and more messages")
    errors = np.array([np.asarray(m["position"]) - emulator.truth(m["header"]["stamp"])
                       for _, m in recorder.get(topic.name)])
    jumped = np.flatnonzero(np.abs(errors).max(axis=1) > 1e-9)
    assert len(jumped) == 1, errors
    expected = np.zeros(7)
    expected[emulator.info.joint_names.index("right_e1")] = 0.7
    np.testing.assert_allclose(errors[jumped[0]], expected, atol=1e-9)
    np.testing.assert_allclose(emulator.sim.state[:14], 0.0, atol=1e-9)  # a glitch of the sensor: the arm is still


def test_leak_bleeds_a_chamber(start_emulator, connect):
    emulator = start_emulator("grub")
    config = emulator.config
    ros = connect(emulator)
    name = config.topics.pressures.name
    recorder = Recorder()
    recorder.subscribe(ros, name, config.topics.pressures.type)
    _wait_subscribed(emulator, recorder, [name])
    p_rest = config.pressures_kpa(np.array(recorder.get(name)[-1][1]["data"]))
    emulator.inject({"fault": "leak", "chamber": "grub_joint/p_des_plus", "leak_1_s": 5.0})
    time.sleep(1.5)
    p_leak = config.pressures_kpa(np.array(recorder.get(name)[-1][1]["data"]))
    assert p_leak[0] < 0.8 * p_rest[0], (p_rest, p_leak)  # the leaking chamber lost pressure
    assert abs(p_leak[1] - p_rest[1]) < 0.05 * p_rest[1]  # its antagonist holds its own
    assert emulator.sim.state[1] < -0.01  # and the joint leans toward the other chamber
    emulator.clear_faults()
    time.sleep(2.0)
    p_after = config.pressures_kpa(np.array(recorder.get(name)[-1][1]["data"]))
    assert p_after[0] > 0.9 * p_rest[0]  # the valve refills it once the leak is gone


def test_delay_holds_messages_back(start_emulator, connect):
    emulator = start_emulator("grub")
    imu = emulator.config.topics.imu.name
    ros = connect(emulator)
    recorder = Recorder()
    recorder.subscribe(ros, imu, "sensor_msgs/Imu")
    _wait_subscribed(emulator, recorder, [imu])
    latency = [arrival - _stamp_s(m) for arrival, m in recorder.get(imu)]
    assert np.median(latency) < 0.1  # stamps and arrivals share this machine's clock
    emulator.inject({"fault": "delay", "topic": imu, "delay_s": 0.3, "duration_s": 1.5})
    time.sleep(0.5)
    recorder.clear()
    time.sleep(0.4)
    latency = [arrival - _stamp_s(m) for arrival, m in recorder.get(imu)]
    assert len(latency) >= 20
    assert 0.28 <= np.median(latency) < 0.5, np.median(latency)
    time.sleep(1.2)  # past the end of the fault: the queue drains, fresh messages wait behind it
    stamps = [_stamp_s(m) for _, m in recorder.get(imu)]
    assert np.all(np.diff(stamps) >= 0)  # a queue: order kept
    latency = [arrival - _stamp_s(m) for arrival, m in recorder.get(imu)[-20:]]
    assert np.median(latency) < 0.1  # and the latency is gone


def test_nan_replaces_the_readings(start_emulator, connect):
    emulator = start_emulator("grub")
    name = emulator.config.topics.pressures.name
    ros = connect(emulator)
    recorder = Recorder()
    recorder.subscribe(ros, name, "std_msgs/Float64MultiArray")
    _wait_subscribed(emulator, recorder, [name])
    emulator.inject({"fault": "nan", "topic": name, "duration_s": 0.5})
    time.sleep(0.1)
    recorder.clear()
    time.sleep(0.2)
    messages = recorder.get(name)
    assert messages and all(all(math.isnan(v) for v in m["data"]) for _, m in messages)
    time.sleep(0.5)
    assert all(math.isfinite(v) for v in recorder.get(name)[-1][1]["data"])


def test_bad_faults_are_refused_with_what_is_wrong(start_emulator):
    emulator = start_emulator("grub")
    with pytest.raises(ValueError, match="unknown fault 'melt'"):
        emulator.inject({"fault": "melt"})
    with pytest.raises(ValueError, match="unknown sensor topic '/nope'.*/grub/imu"):
        emulator.inject({"fault": "drop", "topic": "/nope"})
    with pytest.raises(ValueError, match="unknown chamber 7"):
        emulator.inject({"fault": "leak", "chamber": 7})
    with pytest.raises(ValueError, match="not a pose topic"):
        emulator.inject({"fault": "jump", "topic": "/grub/imu"})
    baxter = start_emulator("baxter")
    with pytest.raises(ValueError, match="unknown joint 'right_knee'"):
        baxter.inject({"fault": "jump", "topic": baxter.config.topics.joint_states.name, "joint": "right_knee"})
    with pytest.raises(ValueError, match="duration_s must be positive"):
        emulator.inject({"fault": "drop", "topic": "/grub/imu", "duration_s": -1})
    assert emulator.stats()["faults"] == []


# -- the protocol -------------------------------------------------------------------------
class RawClient:
    """A bare rosbridge client: JSON text frames, nothing checked on the way out."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self.ws = connect(url)

    def send(self, payload) -> None:
        self.ws.send(payload if isinstance(payload, str) else json.dumps(payload))

    def receive_until(self, predicate, timeout_s: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError("no matching message")
            msg = json.loads(self.ws.recv(timeout=remaining))
            if predicate(msg):
                return msg

    def error(self) -> dict:
        return self.receive_until(lambda m: m.get("op") == "status" and m.get("level") == "error")

    def close(self) -> None:
        self.ws.close()


@pytest.fixture
def raw_client():
    clients = []

    def open_(emulator):
        client = RawClient(emulator.url)
        clients.append(client)
        return client

    yield open_
    for client in clients:
        client.close()


def test_protocol_errors_get_a_status_and_the_server_goes_on(start_emulator, raw_client):
    emulator = start_emulator("grub")
    client = raw_client(emulator)
    client.send("{not json")
    assert "malformed JSON" in client.error()["msg"]
    client.send({"op": "fly", "id": "x1"})
    err = client.error()
    assert "unknown operation 'fly'" in err["msg"] and err["id"] == "x1"
    client.send({"op": "publish", "topic": "/grub/desired_pressures", "msg": {"data": [1.0, 1.0]}})
    assert "not advertised" in client.error()["msg"]
    client.send({"op": "subscribe", "topic": "/grub/imu", "type": "std_msgs/String"})
    assert "is of type sensor_msgs/Imu" in client.error()["msg"]
    client.send({"op": "subscribe", "topic": "/grub/imu", "compression": "png"})
    assert "compression" in client.error()["msg"]
    client.send({"op": "advertise", "topic": "/grub/imu", "type": "sensor_msgs/Imu"})
    assert "published by the robot" in client.error()["msg"]
    client.send({"op": "publish", "topic": FAULT_TOPIC, "msg": {"data": "{}"}})  # not advertised either
    assert "not advertised" in client.error()["msg"]
    client.send({"op": "advertise", "topic": FAULT_TOPIC, "type": "std_msgs/String"})
    client.send({"op": "publish", "topic": FAULT_TOPIC, "msg": {"data": '{"fault": "melt"}'}})
    assert "unknown fault" in client.error()["msg"]
    client.ws.send(b"\x00\x01")
    assert "binary" in client.error()["msg"]
    assert emulator.stats()["errors_sent"] == 9
    # ... and after all that the connection still works
    client.send({"op": "subscribe", "id": "s1", "topic": "/grub/imu", "type": "sensor_msgs/Imu"})
    msg = client.receive_until(lambda m: m.get("op") == "publish")
    assert msg["topic"] == "/grub/imu" and "orientation" in msg["msg"]
    client.send({"op": "unsubscribe", "id": "s1", "topic": "/grub/imu"})


def test_throttle_rate_limits_a_subscription(start_emulator, raw_client):
    emulator = start_emulator("grub")
    client = raw_client(emulator)
    client.send({"op": "subscribe", "topic": "/grub/imu", "type": "sensor_msgs/Imu", "throttle_rate": 100,
                 "queue_length": 1})
    client.receive_until(lambda m: m.get("op") == "publish")
    start = time.monotonic()
    count = 0
    while time.monotonic() - start < 1.0:
        client.receive_until(lambda m: m.get("op") == "publish")
        count += 1
    assert 6 <= count <= 12, count  # 10 Hz, not the IMU's 200 Hz


def test_ros2_stamps_and_types(start_emulator, raw_client):
    emulator = start_emulator("grub", ros_version=2)
    client = raw_client(emulator)
    client.send({"op": "subscribe", "topic": "/grub/imu", "type": "sensor_msgs/msg/Imu"})  # ROS 2 spelling
    msg = client.receive_until(lambda m: m.get("op") == "publish")["msg"]
    assert set(msg["header"]["stamp"]) == {"sec", "nanosec"} and "seq" not in msg["header"]
    assert emulator.truth(msg["header"]["stamp"]) is not None


def test_rosapi_topics_lists_what_the_robot_serves(start_emulator, connect):
    emulator = start_emulator("baxter")
    ros = connect(emulator)
    topics = ros.get_topics()
    assert set(topics) == set(emulator.topic_names())
    assert ros.get_topic_type("/robot/joint_states") == "sensor_msgs/JointState"


# -- lifecycle -------------------------------------------------------------------------
def test_stop_frees_the_port():
    emulator = HardwareEmulator("grub", _config("grub")).start()
    port = emulator.port
    client = RawClient(emulator.url)
    emulator.stop()
    client.close()
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))  # free again
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_a_taken_port_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(EmulatorError, match=f"cannot listen on 127.0.0.1:{port}"):
            HardwareEmulator("grub", _config("grub"), port=port).start()


def test_a_config_for_another_plant_is_refused():
    with pytest.raises(EmulatorError, match="is for 'grub', not 'king-louie'"):
        HardwareEmulator("king-louie", _config("grub"))


def test_the_cli_defaults_agree_with_the_emulator():
    from console.cli import build_parser
    from plant.hardware.emulator import DEFAULT_MAX_PUBLISH_HZ

    args = build_parser().parse_args(["emulate-hardware", "--plant", "grub"])
    assert args.max_rate == DEFAULT_MAX_PUBLISH_HZ
    assert args.port is None  # then the hardware file's rosbridge.port


def test_the_cli_serves_until_sigint():
    port = _free_port()
    softarm = Path(sys.executable).with_name("softarm")
    cmd = [str(softarm)] if softarm.exists() else [sys.executable, "-m", "console.cli"]
    proc = subprocess.Popen(
        [*cmd, "emulate-hardware", "--plant", "grub", "--port", str(port)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "Ctrl-C" in line:
                break
        out = "".join(lines)
        assert f"rosbridge v2 on ws://127.0.0.1:{port}" in out, out
        assert "/grub/imu" in out
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out + rest
        assert "stopped" in rest and "/grub/imu:" in rest  # the achieved rates on the way out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
