"""HardwarePlant (plant/hardware/plant.py) end to end: through roslibpy (its default
Twisted transport) and the rosbridge protocol to the HardwareEmulator, run in its own
process (``EmulatorProcess``) as a robot would be: not sharing this process's GIL.

The emulated sensors carry a little noise (1e-5 rad on q, 0.01 kPa on the pressures),
as real ones do: the watchdog's freeze check counts on it. Timing checks leave room
for these 2 shared cores; the numbers measured are printed (``pytest -s``).
"""

from __future__ import annotations

import gc
import math
import socket
import threading
import time

import numpy as np
import pytest

roslibpy = pytest.importorskip("roslibpy")

from console.control import build_controller, control_spec  # noqa: E402
from controllers.gains import default_weights  # noqa: E402
from plant import load_model  # noqa: E402
from plant.hardware.config import HardwareConfigError, example_path, load_hardware_config  # noqa: E402
from plant.hardware.emulator_process import EmulatorProcess  # noqa: E402
from plant.hardware.plant import HardwareError, HardwarePlant  # noqa: E402
from plant.interface import Command, Fault, InputKind, Plant  # noqa: E402
from plant.simulator import SimConfig, SimulatedPlant  # noqa: E402

NOISE = dict(q_noise_std_rad=1e-5, pressure_noise_std_kpa=0.01)
PERIOD_S = 1.0 / 300.0
SLACK_S = 0.03  # scheduling slack on 2 shared cores, on top of one control period
# roslibpy's reactor and the test's loop share this Python process (one GIL), and the
# emulator's process shares the 2 cores: a message's delivery stalls now and then by up
# to ~50 ms, which a stale_s of 50 ms (the schema's default) rightly calls stale. The
# end-to-end tests run with 100 ms (the watchdog's own tests use 50 ms on a fake clock).
STALE_S = 0.1
TRACKING_STALE_S = 0.25  # the tracking tests: about control, not the watchdog, on a loaded machine


def _config(plant: str, port: int, stale_s: float | None = None, **rosbridge):
    cfg = load_hardware_config(example_path(plant))
    cfg = cfg.model_copy(update={"rosbridge": cfg.rosbridge.model_copy(update={"port": port, **rosbridge})})
    if stale_s is not None:
        cfg = cfg.model_copy(update={"safety": cfg.safety.model_copy(update={"stale_s": stale_s})})
    return cfg


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(predicate, timeout_s: float = 5.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.002)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Writer:
    """A stand-in control loop: writes ``u`` (default the rest input) at 300 Hz and
    keeps every WriteStatus with its wall time."""

    def __init__(self, plant: HardwarePlant, u: np.ndarray | None = None) -> None:
        self.plant = plant
        self.u = plant.rest_input() if u is None else np.asarray(u, dtype=float)
        self.statuses: list[tuple[float, object]] = []
        self.errors: list[BaseException] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.perf_counter()
        k = 0
        while not self._stop.is_set():
            k += 1
            delay = t0 + k * PERIOD_S - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            try:
                self.plant.read()
                self.statuses.append((time.time(), self.plant.write(Command(self.u))))
            except BaseException as err:  # noqa: BLE001 - the test asserts there is none
                self.errors.append(err)
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


@pytest.fixture(autouse=True)
def _no_gc_pauses():
    """The emulator, the bridge and the test share one process here: a full garbage
    collection (40-70 ms measured in this process, heap frozen or not) stops all of them
    at once, longer than stale_s, and the watchdog rightly calls that stale. The tests
    collect between, not during, their few seconds of real time."""
    gc.collect()
    gc.disable()
    yield
    gc.enable()
    gc.collect()


@pytest.fixture
def hardware():
    """hardware(plant, sim_config=..., **plant_kwargs) -> (emulator, HardwarePlant), both
    stopped after the test (the plant first)."""
    made: list = []

    def make(plant: str, sim_config: SimConfig | None = None, stale_s: float = STALE_S, **kwargs):
        emulator = EmulatorProcess(
            plant, load_hardware_config(example_path(plant)), port=0, sim_config=sim_config or SimConfig(**NOISE)
        ).start()
        made.append(emulator)
        hp = HardwarePlant(_config(plant, emulator.port, stale_s=stale_s), **kwargs)
        made.append(hp)
        return emulator, hp

    yield make
    for thing in reversed(made):
        if isinstance(thing, HardwarePlant):
            thing.close()
        else:
            thing.stop()


@pytest.fixture
def writer():
    writers: list[Writer] = []

    def start(plant: HardwarePlant, u=None) -> Writer:
        w = Writer(plant, u)
        writers.append(w)
        return w

    yield start
    for w in writers:
        w.stop()


# -- offline: the interface and the clock ---------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_offline_plant_has_the_interface_and_the_models_info():
    clock = FakeClock()
    hp = HardwarePlant(load_hardware_config(example_path("king-louie")), connect=False, clock=clock)
    assert isinstance(hp, Plant)
    model = load_model("king-louie")
    assert hp.info.joint_names == model.joint_names and hp.info.input_names == model.input_names
    assert hp.info.rate_hz == 1000.0  # the pressure sensor's rate
    np.testing.assert_array_equal(hp.rest_input(), model.rest_input())
    np.testing.assert_array_equal(hp.u, model.rest_input())
    # step() advances the clock only; reset() re-zeroes it
    assert hp.dt_s == 0.001 and hp.t_s == 0.0
    for _ in range(250):
        hp.step()
    assert hp.t_s == pytest.approx(0.25)
    assert hp.read().t_s == pytest.approx(0.25)
    hp.reset()
    assert hp.t_s == 0.0 and hp.read().t_s == 0.0
    # payloads are attached by hand
    hp.set_payload(0.0)
    assert hp.payload_kg == 0.0
    with pytest.raises(ValueError, match="attached by hand"):
        hp.set_payload(1.0)


def test_offline_write_clamps_rate_limits_and_rejects():
    clock = FakeClock()
    cfg = load_hardware_config(example_path("king-louie"))
    cfg = cfg.model_copy(update={"safety": cfg.safety.model_copy(update={"stale_s": 100.0})})  # no data offline
    hp = HardwarePlant(cfg, connect=False, clock=clock)
    rest = hp.rest_input()
    clock.t += 0.01  # 10 ms at 1000 kPa/s: 10 kPa at most
    s = hp.write(Command(np.full(8, 500.0)))
    assert s.ok and s.faults & Fault.CLAMPED_COMMAND
    np.testing.assert_allclose(s.applied, rest + 10.0)
    clock.t += 1.0  # a long pause counts as 20 ms at most: 20 kPa
    s = hp.write(Command(np.full(8, 500.0)))
    np.testing.assert_allclose(s.applied, rest + 30.0)
    for _ in range(10):
        clock.t += 0.02
        s = hp.write(Command(np.full(8, 500.0)))
    np.testing.assert_allclose(s.applied, 137.9)  # safety.max_pressure_kpa
    clock.t += 0.01
    s = hp.write(Command(np.full(8, -5.0)))
    np.testing.assert_allclose(s.applied, 127.9)  # down at the same rate
    bad = np.full(8, 50.0)
    bad[3] = math.nan
    s = hp.write(Command(bad))
    assert not s.ok and s.faults & Fault.REJECTED_COMMAND and "kl_wrist" in s.message
    np.testing.assert_allclose(s.applied, 127.9)  # the previous command again
    s = hp.write(Command(np.zeros(3)))
    assert not s.ok and "takes 8" in s.message
    assert hp.read().faults & Fault.REJECTED_COMMAND


def test_keepalive_resends_the_held_command_once_per_command_period():
    clock = FakeClock()
    cfg = load_hardware_config(example_path("grub"))
    cfg = cfg.model_copy(update={"safety": cfg.safety.model_copy(update={"stale_s": 100.0})})
    hp = HardwarePlant(cfg, connect=False, clock=clock)
    assert hp.write_period_s == pytest.approx(1 / 300)
    hp.write(Command(hp.rest_input()))
    writes = hp.writes
    assert not hp.keepalive()
    clock.t += 0.004
    assert hp.keepalive()
    assert hp.writes == writes + 1
    np.testing.assert_array_equal(hp.u, hp.rest_input())


def test_offline_plant_without_data_latches_stale_and_writes_the_safe_state():
    clock = FakeClock()
    config = load_hardware_config(example_path("grub"))
    hp = HardwarePlant(config, connect=False, clock=clock)
    clock.t += config.safety.stale_s + 0.001  # no sample ever, past the file's stale limit
    m = hp.read()
    assert m.faults & Fault.STALE_SENSOR
    s = hp.write(Command(np.array([60.0, 60.0])))
    assert not s.ok and "watchdog latched" in s.message
    np.testing.assert_array_equal(s.applied, [0.0, 0.0])  # vent
    ok, why = hp.clear_fault()
    assert not ok and "stale" in why


# -- start-up --------------------------------------------------------------------------
def test_no_server_is_a_clear_error_within_the_timeout():
    port = _free_port()
    t0 = time.monotonic()
    with pytest.raises(HardwareError, match=rf"no rosbridge server at ws://127.0.0.1:{port}.*0.5 s"):
        HardwarePlant(_config("grub", port, connect_timeout_s=0.5))
    assert time.monotonic() - t0 < 3.0


def _emulator(plant: str) -> EmulatorProcess:
    return EmulatorProcess(plant, load_hardware_config(example_path(plant)), port=0,
                           sim_config=SimConfig(**NOISE)).start()


def _closes_its_connection(emulator: EmulatorProcess) -> None:
    _wait_for(lambda: emulator.stats()["clients"] == 0, 5.0, "the failed plant to close its connection")


def test_a_missing_topic_is_a_clear_error_and_the_connection_is_closed():
    emulator = _emulator("king-louie")
    try:
        cfg = _config("king-louie", emulator.port)
        trackers = dict(cfg.topics.trackers)
        trackers["hand"] = trackers["hand"].model_copy(update={"name": "/vive/tracker_glove"})
        cfg = cfg.model_copy(update={"topics": cfg.topics.model_copy(update={"trackers": trackers})})
        missing = r"/vive/tracker_glove \(trackers, geometry_msgs/PoseStamped\) is missing"
        with pytest.raises(HardwareError, match=missing):
            HardwarePlant(cfg)
        _closes_its_connection(emulator)
    finally:
        emulator.stop()


def test_a_wrong_message_type_is_a_clear_error():
    emulator = _emulator("grub")
    try:
        cfg = _config("grub", emulator.port)
        cmd = cfg.topics.desired_pressures.model_copy(update={"type": "std_msgs/Float32MultiArray"})
        cfg = cfg.model_copy(update={"topics": cfg.topics.model_copy(update={"desired_pressures": cmd})})
        with pytest.raises(
            HardwareError,
            match=r"/grub/desired_pressures is of type std_msgs/Float64MultiArray, but the hardware file "
                  r"expects std_msgs/Float32MultiArray",
        ):
            HardwarePlant(cfg)
        _closes_its_connection(emulator)
    finally:
        emulator.stop()


def test_a_silent_sensor_topic_is_a_clear_error():
    emulator = _emulator("grub")
    try:
        emulator.inject({"fault": "drop", "topic": "/grub/imu"})
        with pytest.raises(HardwareError, match=r"no message within 1 s on /grub/imu"):
            HardwarePlant(_config("grub", emulator.port, connect_timeout_s=1.0))
        _closes_its_connection(emulator)
    finally:
        emulator.stop()


def test_a_malformed_hardware_file_is_refused_before_connecting(tmp_path):
    text = example_path("grub").read_text().replace("stale_s = 0.15", "stale_s = -1.0")
    path = tmp_path / "grub.toml"
    path.write_text(text)
    with pytest.raises(HardwareConfigError, match=r"safety.stale_s"):
        load_hardware_config(path)


# -- reading ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "plant, q0",
    [("grub", (0.4,)), ("king-louie", (0.3, -0.4, 0.5, -0.3)), ("baxter", (0.3, -0.2, 0.4, 0.5, 0.0, 0.3, 0.0))],
)
def test_read_gives_the_emulators_true_joint_angles(hardware, writer, plant, q0):
    """Pushed off rest, the arm moves while read() is sampled. Each angle must be
    the truth at its sensors' stamps: King Louie's four trackers publish unsynchronized (as
    Vive trackers do), so an angle backed out of two poses of different stamps is off the
    truth by at most the motion of the arm between them: against the truth at the newest
    stamp, by no more than the sum over the joints of their motion over the stamps' spread
    (a tracker's orientation carries every joint above it), plus the noise."""
    emulator, hp = hardware(plant, SimConfig(initial_q_rad=q0, **NOISE))
    u = hp.rest_input()  # Baxter: q_des = 0, away from q0
    if hp.info.input_kind is InputKind.PRESSURE:
        # the pneumatic arms may have settled while the bridge connected: push them off rest
        # now, so that they move while read() is sampled
        n = hp.info.n_joints
        u[:n] += 25.0
        u[n:] = np.maximum(u[n:] - 25.0, 0.0)
    writer(hp, u)
    tol = math.radians(0.01)
    errors, lags, spread = [], [], []
    for _ in range(40):
        time.sleep(0.01)
        with hp._lock:  # one consistent sample: the angles and the stamps behind them
            m = hp.read()
            stamps = list(hp.sensor_stamps_s.values()) or [hp.sample_stamp_s]
        truths = np.array([emulator.truth(s) for s in stamps])
        motion = float(np.sum(truths.max(axis=0) - truths.min(axis=0)))
        newest = emulator.truth(max(stamps))
        errors.append(np.abs(m.q_rad - newest).max() - motion)
        lags.append(np.abs(m.q_rad - newest).max())
        spread.append(newest)
        assert (m.faults & ~Fault.CLAMPED_COMMAND) == Fault.NONE, hp.format_status()  # the push: rate-limited
        assert np.all(np.isfinite(m.qd_rad_s))
    moved = math.degrees(np.ptp(np.array(spread), axis=0).max())
    print(f"\n{plant}: read() vs the emulator's truth: beyond the arm's motion over its sensors' stamps by at "
          f"most {math.degrees(max(errors)):.4f} deg; against the newest stamp worst "
          f"{math.degrees(max(lags)):.3f} deg, median {math.degrees(float(np.median(lags))):.3f} deg; "
          f"moved {moved:.1f} deg")
    assert max(errors) < tol
    assert moved > 0.5, "the arm should have moved"
    if hp.info.input_kind is InputKind.PRESSURE:
        n = hp.info.n_joints
        p = np.concatenate([m.p_plus_kpa, m.p_minus_kpa])
        np.testing.assert_allclose(p, emulator.sim_state()[2 * n:], atol=2.0)
    status = hp.hardware_status()
    assert status["connected"] and not status["fault"]
    for name, t in status["topics"].items():
        # as published, capped by the hardware file's receive_hz (rosbridge's throttle_rate)
        expected = min(emulator.stats()["topics"][name]["target_hz"], hp._receive_hz.get(name) or math.inf)
        assert t["rate_hz"] > 0.5 * expected, (name, t)


# -- closed loop -------------------------------------------------------------------------
def _ct_mpc(info):
    model = load_model("king-louie")
    return build_controller("ct-mpc", model, control_spec(info), default_weights(model))


def test_ct_mpc_tracks_a_step_through_the_bridge_as_in_simulation(hardware):
    """A 20 deg elbow step under CT-MPC at 300 Hz: through the bridge against the same
    loop on a SimulatedPlant (the emulator's plant, no bridge, no noise)."""
    joint, goal_deg, hold_s = 2, 20.0, 4.0
    goal = np.zeros(4)
    goal[joint] = math.radians(goal_deg)
    n_ticks = int(hold_s * 300)

    sim = SimulatedPlant.create("king-louie")
    ctrl = _ct_mpc(sim.info)
    ctrl.reset(sim.u)
    e_sim = []
    for k in range(n_ticks):
        sim.advance_to(k / 300.0)
        m = sim.read()
        sim.write(Command(ctrl.step(m.x, goal).u))
        e_sim.append(math.degrees(m.q_rad[joint]) - goal_deg)

    emulator, hp = hardware("king-louie", stale_s=TRACKING_STALE_S)
    ctrl = _ct_mpc(hp.info)
    ctrl.reset(hp.u)
    ctrl.step(hp.read().x, np.zeros(4))  # load the kernels before real time
    ctrl.reset(hp.u)
    e_hw, steps, late = [], [], 0
    t0 = time.perf_counter()
    for k in range(n_ticks):
        delay = t0 + k * PERIOD_S - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif delay < -PERIOD_S:
            late += 1
        m = hp.read()
        s0 = time.perf_counter()
        u = ctrl.step(m.x, goal).u
        steps.append(time.perf_counter() - s0)
        hp.write(Command(u))
        e_hw.append(math.degrees(m.q_rad[joint]) - goal_deg)
    rate = n_ticks / (time.perf_counter() - t0)
    e_sim, e_hw = np.array(e_sim), np.array(e_hw)
    rms_sim, rms_hw = float(np.sqrt(np.mean(e_sim**2))), float(np.sqrt(np.mean(e_hw**2)))
    print(f"\nCT-MPC 20 deg elbow step, {hold_s:g} s: end error {e_hw[-1]:.3f} deg through the bridge, "
          f"{e_sim[-1]:.3f} deg in simulation; RMS {rms_hw:.3f} vs {rms_sim:.3f} deg; loop {rate:.1f} Hz, "
          f"{late} ticks late by > 1 period, step p50 {np.median(steps) * 1e3:.2f} ms; "
          f"watchdog {'LATCHED: ' + hp.watchdog.reason if hp.watchdog.latched else 'quiet'}")
    print(hp.format_status())
    assert not hp.watchdog.latched, hp.watchdog.reason
    # the end of the hold: the mean over its last 0.5 s (the arm still rings slightly; one sample
    # through the bridge's timing jitter differed by up to 0.78 deg in a loaded CI run)
    tail = int(0.5 * 300)
    end_hw, end_sim = float(np.mean(e_hw[-tail:])), float(np.mean(e_sim[-tail:]))
    print(f"end of hold (last 0.5 s mean): {end_hw:.3f} deg through the bridge, {end_sim:.3f} deg in simulation")
    assert abs(end_hw - end_sim) < 0.5
    assert abs(rms_hw - rms_sim) < 1.0
    assert rate > 270.0


def test_command_latency_through_the_bridge(hardware):
    """Write time (HardwarePlant) to receive time (the emulator), same process clock."""
    emulator, hp = hardware("king-louie")
    latencies = []
    for _ in range(100):
        before = emulator.last_command_perf()
        hp.write(Command(hp.rest_input()))
        sent = hp.last_write_perf
        _wait_for(lambda: emulator.last_command_perf() != before, 2.0, "the command")
        latencies.append(emulator.last_command_perf() - sent)  # the only writer: this command's arrival
        time.sleep(PERIOD_S)
    lat_ms = np.array(latencies) * 1e3
    print(f"\ncommand latency through rosbridge: p50 {np.median(lat_ms):.2f} ms, p95 "
          f"{np.percentile(lat_ms, 95):.2f} ms, max {lat_ms.max():.2f} ms")
    assert np.median(lat_ms) < 10.0


def test_the_console_runtime_drives_it_unchanged(hardware):
    from console.runtime import Runtime
    from controllers.gains import default_weights
    from plant import load_model

    # a noise-free emulator, as `softarm emulate-hardware` runs: an arm at an exact rest
    # repeats every pose, which must not read as frozen trackers
    emulator, hp = hardware("king-louie", SimConfig(), stale_s=TRACKING_STALE_S)
    rt = Runtime("king-louie", plant_factory=lambda name: hp, warm_up=True)
    rt.start()
    try:
        time.sleep(0.3)
        n0 = emulator.stats()["commands"]["received"]
        t0 = time.perf_counter()
        time.sleep(1.5)
        received = emulator.stats()["commands"]["received"] - n0
        rate = received / (time.perf_counter() - t0)
        snap = rt.snapshot()
    finally:
        rt.stop()
    print(f"\nRuntime over the bridge: {snap.control.control_rate_hz:.1f} control ticks/s, {rate:.1f} commands/s "
          f"at the emulator, loop {snap.stats.loop_rate_hz:.0f} steps/s, {snap.control.deadline_misses} misses")
    assert snap.control.mode == "ct-mpc"
    assert rt.weights == default_weights(load_model("king-louie"))  # a robot starts on the thesis's weights
    assert snap.control.faults == 0
    assert 150 < rate < 330  # 300 Hz asked; this process also runs the emulator (see STALE_S)
    assert not hp.watchdog.latched, hp.watchdog.reason
    assert snap.measurement.faults == Fault.NONE
    assert snap.measurement.t_s == pytest.approx(snap.stats.steps * hp.dt_s, abs=0.05)


# -- faults ------------------------------------------------------------------------------
KL = load_hardware_config(example_path("king-louie"))
HAND = KL.topics.trackers["hand"].name
FOREARM = KL.topics.trackers["forearm"].name
UPPER = KL.topics.trackers["upper_arm"].name

FAULTS = {
    "drop": ({"fault": "drop", "topic": HAND}, "stale", Fault.STALE_SENSOR),
    "freeze": ({"fault": "freeze", "topic": FOREARM}, "frozen", Fault.STALE_SENSOR),
    "jump": ({"fault": "jump", "topic": UPPER, "offset_m": [0.1, 0.0, 0.0]}, "jump", None),
    "nan": ({"fault": "nan", "topic": HAND}, "nan", Fault.SENSOR_NAN),
    "delay": ({"fault": "delay", "topic": "*", "delay_s": 0.2}, "stale", Fault.STALE_SENSOR),
    "leak": ({"fault": "leak", "chamber": "kl_elbow/p_des_plus", "leak_1_s": 8.0}, "pressure", None),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_each_emulated_fault_vents_within_a_control_period_latches_and_clears(hardware, writer, name):
    fault, kind, flag = FAULTS[name]
    emulator, hp = hardware("king-louie")
    w = writer(hp)
    time.sleep(0.3)
    assert not hp.watchdog.latched, hp.watchdog.reason
    rest = hp.rest_input()
    np.testing.assert_allclose(emulator.sim_u(), rest, atol=1e-9)
    emulator.inject(fault)
    status = _wait_for(lambda: (lambda s: s if s["safe_state_sent_at_s"] else None)(hp.hardware_status()),
                       3.0, f"the watchdog to act on {name}")
    cause = status["causes"][0]
    assert cause["kind"] == kind, status["reason"]
    reaction = status["safe_state_sent_at_s"] - status["latched_at_s"]
    print(f"\n{name}: {status['reason']}; safe state sent {reaction * 1e3:.1f} ms after the limit")
    assert reaction <= PERIOD_S + SLACK_S
    # the robot vents, and stays vented while latched
    _wait_for(lambda: np.all(emulator.sim_u() == 0.0), 0.5, "the emulator's chambers to vent")
    m = hp.read()
    if flag is not None:
        assert m.faults & flag
    assert m.faults != Fault.NONE
    assert "FAULT (vent)" in hp.format_status()
    persistent = name not in ("jump", "leak")  # a one-shot jump, a leak at 0 kPa: gone once vented
    if persistent:
        time.sleep(0.1)
        ok, why = hp.clear_fault()
        assert not ok and why.startswith("refused"), why
        assert np.all(emulator.sim_u() == 0.0)
    emulator.clear_faults()
    _wait_for(lambda: hp.clear_fault()[0], 3.0, "clear_fault to be accepted")
    # control resumes, rate-limited up from 0 kPa
    _wait_for(lambda: np.allclose(emulator.sim_u(), rest, atol=1e-6), 1.0,
              f"the command to reach the robot again (watchdog: {hp.watchdog.reason or 'quiet'}; "
              f"robot {emulator.sim_u()}, {emulator.stats()['heartbeat']}, {emulator.stats()['commands']}; "
              f"sent {hp.u}; last status {w.statuses[-1][1] if w.statuses else None})")
    assert w.statuses[-1][1].ok
    w.stop()
    assert not w.errors, w.errors
    assert any(not s.ok and "watchdog latched" in s.message for _, s in w.statuses)


def test_baxter_holds_the_last_good_angles_on_a_fault(hardware, writer):
    q0 = (0.3, -0.2, 0.4, 0.5, 0.0, 0.3, 0.0)
    emulator, hp = hardware("baxter", SimConfig(initial_q_rad=q0, **NOISE))
    writer(hp, np.zeros(7))  # q_des = 0: the arm moves toward it
    time.sleep(0.3)
    emulator.inject({"fault": "nan", "topic": hp.config.topics.joint_states.name})
    status = _wait_for(lambda: (lambda s: s if s["safe_state_sent_at_s"] else None)(hp.hardware_status()), 3.0,
                       "the watchdog")
    assert status["safe_state"] == "hold" and status["causes"][0]["kind"] == "nan"
    held = hp.u
    assert np.abs(held).max() > 0.01  # the angles it had reached, not the command 0
    time.sleep(0.1)
    np.testing.assert_allclose(emulator.sim_u(), held, atol=1e-9)
    np.testing.assert_allclose(hp.u, held)
    emulator.clear_faults()
    _wait_for(lambda: hp.clear_fault()[0], 3.0, "clear_fault")
    _wait_for(lambda: np.allclose(emulator.sim_u(), 0.0), 1.0, "the command again")


def test_losing_the_server_latches_and_nothing_raises(hardware, writer):
    emulator, hp = hardware("grub")
    w = writer(hp)
    time.sleep(0.2)
    emulator.stop()
    _wait_for(lambda: hp.watchdog.latched, 2.0, "the watchdog")
    time.sleep(0.2)
    status = hp.hardware_status()
    assert status["fault"] and not status["connected"]
    assert hp.read().faults & Fault.STALE_SENSOR
    assert not hp.clear_fault()[0]
    w.stop()
    assert not w.errors, w.errors
