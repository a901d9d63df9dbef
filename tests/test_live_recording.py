"""Live recordings of console runs (console.recorder): what the loop hands over reaches the file,
in batches, one file per run, with its events and the arm's 3D model; the metrics computed live
equal the ones recomputed from the file; a failing disk stops the recording, never the loop; and
a `softarm serve` killed with SIGKILL leaves a readable file with all but its last moments."""

from __future__ import annotations

import re
import signal
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from conftest import SimRuntime, child_pids, get_json, port_is_free, process_alive, send_json, wait_sim_s, wait_until
from console.goal import build_steps
from console.recorder import RunRecorder, RunSpec, recording_file_name
from console.recording import RecordingError, complete_prefix_bytes, read_series, recording_metrics, recording_summary
from console.runtime import Runtime

NAME = re.compile(r"^\d{8}-\d{6}-(?P<plant>[a-z-]+?)-(?P<controller>open-loop|[a-z]+-mpc|[a-z]+)(-\d+)?\.rrd$")


def spec(**kw) -> RunSpec:
    base = dict(plant="grub", controller="ct-mpc", joint_names=("grub_joint",), input_names=("p+", "p-"),
                pressures=True, started_wall_s=time.time())
    base.update(kw)
    return RunSpec(**base)


def append_rows(rec: RunRecorder, t_s: np.ndarray, q: np.ndarray) -> None:
    for t, qi in zip(t_s, q):
        ok = rec.append(float(t), np.array([qi]), np.array([2 * qi]), np.array([10.0]), np.array([20.0]),
                        np.array([0.1]), np.array([30.0, 40.0]), 123.0, 456.0, 0.0)
        assert ok


def chunks_of(path: Path, entity: str) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [c for c in RrdReader(str(path)).stream() if c.entity_path == "/" + entity and not c.is_static]


def texts_of(path: Path, entity: str) -> list[str]:
    out: list[str] = []
    for chunk in chunks_of(path, entity):
        for text in chunk.to_record_batch().column("TextLog:text").to_pylist():
            out.extend(text if isinstance(text, list) else [text])
    return out


def only_file(directory: Path) -> Path:
    files = sorted(directory.glob("*.rrd"))
    assert len(files) == 1, files
    return files[0]


# -- the recorder on its own -------------------------------------------------------


def test_every_row_appended_reaches_the_file_in_one_chunk_per_write_pass(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, block_rows=64, log_urdf=False)  # small blocks: rows cross block edges
    rec.start_run(spec())
    t = np.arange(1000) / 300.0
    q = np.sin(t)
    for k in range(4):  # four write passes of 250 rows each (no thread: passes run when asked)
        append_rows(rec, t[250 * k: 250 * (k + 1)], q[250 * k: 250 * (k + 1)])
        rec.flush()
    rec.close()
    path = only_file(tmp_path)
    assert NAME.match(path.name) and path.name.endswith("-grub-ct-mpc.rrd")
    times, q_deg = read_series(path, "plant/q_deg")
    assert len(times) == 1000
    np.testing.assert_array_equal(q_deg[:, 0], np.rad2deg(q))  # float64 on both sides: bit for bit
    np.testing.assert_allclose(times, t, atol=1e-9)  # the timeline keeps integer nanoseconds
    _t, u = read_series(path, "command/u")
    np.testing.assert_array_equal(u, np.tile([30.0, 40.0], (1000, 1)))
    # batched: one chunk per entity per write pass, not one per row
    assert len(chunks_of(path, "plant/q_deg")) == 4
    summary = recording_summary(path)
    assert summary["samples"] == 1000
    assert summary["meta"]["plant"] == "grub" and summary["meta"]["controller"] == "ct-mpc"
    assert summary["meta"]["kind"] == "live"
    assert {"controller/step_time_us", "controller/tick_latency_us", "plant/payload_kg"} <= set(summary["entities"])
    assert complete_prefix_bytes(path) == path.stat().st_size  # finished cleanly


def test_the_writer_thread_writes_within_its_flush_period_while_the_run_goes_on(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, flush_period_s=0.1, log_urdf=False)
    rec.start()
    try:
        rec.start_run(spec())
        append_rows(rec, np.arange(30) / 300.0, np.zeros(30))
        wait_until(lambda: rec.status().rows_written == 30, "the writer to write the rows", timeout_s=5)
        path = tmp_path / rec.status().current
        assert recording_summary(path)["samples"] == 30  # readable while it is being written
        assert rec.live_metrics()["samples"] == 30
    finally:
        rec.close()
    assert rec.status().current is None


def test_a_run_without_rows_leaves_no_file_and_rows_between_runs_are_dropped(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, log_urdf=False)
    assert not rec.append(0.0, np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(2),
                          0.0, 0.0, 0.0)
    rec.start_run(spec())
    rec.start_run(spec(controller="fs-mpc"))  # the first run ends without a row
    append_rows(rec, np.arange(5) / 300.0, np.zeros(5))
    rec.close()
    assert [p.name.split("-", 2)[2] for p in tmp_path.glob("*.rrd")] == ["grub-fs-mpc.rrd"]
    assert rec.status().rows_dropped == 1


def test_a_truncated_recording_is_read_up_to_its_last_complete_message(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path, log_urdf=False)
    rec.start_run(spec())
    for k in range(5):
        append_rows(rec, (np.arange(100) + 100 * k) / 300.0, np.zeros(100))
        rec.flush()
    rec.close()
    path = only_file(tmp_path)
    data = path.read_bytes()
    for cut in (len(data) - 1, len(data) * 3 // 4, len(data) // 2):
        cut_path = tmp_path / "cut" / path.name
        cut_path.parent.mkdir(exist_ok=True)
        cut_path.write_bytes(data[:cut])
        summary = recording_summary(cut_path)  # rerun's own reader refuses the whole file
        assert 0 < summary["samples"] <= 500
        assert summary["meta"]["plant"] == "grub"
    (tmp_path / "cut" / "garbage.rrd").write_bytes(b"RRF2" + b"\x00" * 40)
    with pytest.raises(RecordingError):
        recording_summary(tmp_path / "cut" / "garbage.rrd")


def test_file_names_say_when_which_plant_and_which_controller() -> None:
    stamp = time.mktime((2026, 3, 4, 5, 6, 7, 0, 0, -1))
    assert recording_file_name(stamp, "king-louie", "mrac-mpc") == "20260304-050607-king-louie-mrac-mpc.rrd"


# -- the recorder in the runtime -----------------------------------------------------


def steps_goal(rt: Runtime, amplitude_deg: float = 20.0, hold_s: float = 0.6):
    return build_steps(rt.info, amplitude_deg=amplitude_deg, hold_s=hold_s, joints=[0])


def test_a_plant_or_controller_switch_starts_a_new_file_and_finishes_the_old_one(tmp_path: Path) -> None:
    with Runtime("grub", warm_up=False, record=True, recordings_dir=tmp_path) as rt:
        recorder = rt.recorder
        wait_until(lambda: recorder.status().rows_written > 60, "rows of the first run")
        rt.set_controller("fs-mpc")
        wait_until(lambda: (recorder.status().controller == "fs-mpc" and recorder.status().rows_written > 200),
                   "rows of the second run")
        rt.switch_plant("king-louie")
        wait_until(lambda: recorder.status().plant == "king-louie" and recorder.current_name() is not None
                   and "king-louie" in recorder.current_name(), "the third run's file")
        third = recorder.current_name()
        rt.reset()  # sim time restarts at 0: a new run too (in the same second: a "-2" name)
        wait_until(lambda: (n := recorder.current_name()) is not None and n != third, "the fourth run's file")
        first_three = recorder.status().files[:3]
        for name in first_three:  # finished while the console runs on
            assert complete_prefix_bytes(tmp_path / name) == (tmp_path / name).stat().st_size
    files = recorder.status().files
    assert len(files) == 4, files
    runs = [(NAME.match(f)["plant"], NAME.match(f)["controller"]) for f in files]
    assert runs == [("grub", "ct-mpc"), ("grub", "fs-mpc"), ("king-louie", "fs-mpc"), ("king-louie", "fs-mpc")]
    assert len(set(files)) == 4
    for name, (plant, controller) in zip(files, runs):
        summary = recording_summary(tmp_path / name)
        assert (summary["meta"]["plant"], summary["meta"]["controller"]) == (plant, controller)
        assert summary["samples"] > 0
    assert recording_summary(tmp_path / files[1])["meta"]["previous_run"] == "grub/ct-mpc"
    assert recorder.status().rows_dropped == 0


def test_events_gains_goals_payload_estop_and_law_are_logged(tmp_path: Path) -> None:
    with Runtime("grub", controller="mrac-mpc", warm_up=False, record=True, recordings_dir=tmp_path) as rt:
        recorder = rt.recorder
        wait_until(lambda: recorder.status().rows_written > 30, "the first rows")
        rt.patch_weights({"alpha": 12.5})
        rt.patch_adaptive_gains({"sigma": 0.25})
        goal = rt.start_goal("steps", steps_goal(rt), repeat=True)
        time.sleep(0.3)
        rt.stop_goal()
        rt.set_payload_lb(1)
        rt.set_law("none")
        time.sleep(0.2)
        rt.engage_estop("test stop")
        time.sleep(0.2)
        rt.clear_estop()
        time.sleep(0.3)
    path = only_file(tmp_path)
    run = texts_of(path, "events/run")
    assert len(run) == 1 and "run started: grub, controller mrac-mpc" in run[0]
    gains = texts_of(path, "events/gains")
    assert any("alpha" in t and "12.5" in t for t in gains), gains
    assert any("sigma" in t and "0.25" in t for t in texts_of(path, "events/adaptive_gains"))
    goals = texts_of(path, "events/goal")
    assert any("goal script started (steps, repeating)" in t and goal.text() in t for t in goals), goals
    assert any("goal stopped" in t for t in goals)
    assert any("0.453592" in t for t in texts_of(path, "events/payload"))
    assert texts_of(path, "events/law") == ["adaptive law mrac-mpc -> none"]
    estop = texts_of(path, "events/estop")
    assert estop[0] == "EMERGENCY STOP engaged (test stop)" and estop[-1] == "emergency stop cleared"
    summary = recording_summary(path)
    assert {"adaptive/q_ref_deg", "adaptive/omega_rad_s2", "adaptive/theta"} <= set(summary["entities"])
    assert summary["entities"]["adaptive/theta"]["names"][0].startswith("grub_joint:")
    # under the e-stop no controller ticks: rows go on at the control rate
    t, step_us = read_series(path, "controller/step_time_us")
    assert np.isnan(step_us).any() and np.isfinite(step_us).any()
    assert np.all(np.diff(t) > 0)


class Faulty:
    """A controller whose every third step raises; the others hold the rest input."""

    failures = 0

    def __init__(self, u: np.ndarray) -> None:
        self.u, self.k = u, 0

    def reset(self, u_applied=None) -> None:
        pass

    def set_weights(self, weights) -> None:
        pass

    def step(self, x, q_goal):
        self.k += 1
        if self.k % 3 == 0:
            self.failures += 1
            raise RuntimeError("solver exploded")
        return type("Out", (), {"u": self.u})()


def test_open_loop_is_recorded_at_the_control_rate(tmp_path: Path) -> None:
    with SimRuntime("grub", controller="open-loop", warm_up=False, record=True, recordings_dir=tmp_path) as rt:
        wait_sim_s(rt, 1.0)
        u = rt.rest_input() + np.array([5.0, 0.0])
        rt.set_command(u)
        wait_sim_s(rt, 0.3)
    path = only_file(tmp_path)
    assert path.name.endswith("-grub-open-loop.rrd")
    t, u_rec = read_series(path, "command/u")
    assert 0.9 * 300 <= len(t) / (t[-1] - t[0]) <= 1.05 * 300  # the Grub's control rate
    np.testing.assert_allclose(u_rec[-1], u)
    assert np.all(np.isnan(read_series(path, "controller/step_time_us")[1]))  # no controller step ran


@pytest.mark.parametrize("controller", ["ct-mpc", "open-loop"])
def test_at_the_physics_rate_every_physics_step_is_a_row_the_ticks_among_them(tmp_path: Path,
                                                                               controller: str) -> None:
    with SimRuntime("grub", controller=controller, warm_up=False, record=True, recordings_dir=tmp_path,
                    record_rate="physics") as rt:
        rt.start_goal("steps", steps_goal(rt, amplitude_deg=10.0, hold_s=0.5), repeat=True)
        wait_sim_s(rt, 1.5)
        assert rt.recorder.status().record_rate == "physics"
    path = only_file(tmp_path)
    t, q = read_series(path, "plant/q_deg")
    assert np.all(np.diff(t) > 0)  # one row per step, none twice
    physics_hz = rt.info.rate_hz
    assert 0.95 * physics_hz <= len(t) / (t[-1] - t[0]) <= 1.01 * physics_hz
    step_t, step_us = read_series(path, "controller/step_time_us")
    ticks = np.isfinite(step_us[:, 0])
    if controller == "ct-mpc":  # the ticks' rows, at the control rate, among the physics steps' rows
        assert 0.9 * 300 <= ticks.sum() / (t[-1] - t[0]) <= 1.05 * 300
        goal_t, goal = read_series(path, "goal/q_deg")
        assert np.all(np.isfinite(goal))  # between ticks the goal is the one the controller tracks
    else:
        assert not ticks.any()
    assert recording_summary(path)["meta"]["record_rate"] == "physics"


def test_controller_faults_and_solver_failures_are_logged(tmp_path: Path) -> None:
    def factory(name, model, spec, weights):
        return Faulty(np.asarray(model.rest_input(), dtype=float))

    with SimRuntime("grub", controller_factory=factory, warm_up=False, record=True, recordings_dir=tmp_path) as rt:
        wait_until(lambda: rt.snapshot().control.faults >= 3, "faults")
        time.sleep(0.3)
    path = only_file(tmp_path)
    faults = texts_of(path, "events/fault")
    assert faults and all("solver exploded" in t for t in faults)
    assert any("solver failures" in t for t in texts_of(path, "events/solver"))


def test_the_arm_s_urdf_and_joint_transforms_are_in_the_file(tmp_path: Path) -> None:
    with SimRuntime("king-louie", warm_up=False, record=True, recordings_dir=tmp_path) as rt:
        rt.start_goal("steps", steps_goal(rt, hold_s=0.5), repeat=True)
        wait_until(lambda: rt.recorder.live_metrics() and rt.recorder.live_metrics()["duration_s"] > 1.5, "1.5 s")
    path = only_file(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = list(RrdReader(str(path)).stream())
    entities = {c.entity_path for c in chunks}
    assert any(e.startswith("/king_louie_arm/visual_geometries/") for e in entities), entities  # the meshes
    duration = recording_summary(path)["duration_s"]
    for joint in rt.info.joint_names:
        rows = sum(c.to_record_batch().num_rows for c in chunks if c.entity_path == f"/transforms/{joint}")
        assert 0.8 * 30 * duration <= rows <= 30 * duration + 5, (joint, rows, duration)  # ~30 Hz


def test_no_rerun_call_runs_on_the_loop_thread(tmp_path: Path, monkeypatch) -> None:
    import rerun as rr

    threads: set[str] = set()
    send = rr.RecordingStream.send_columns

    def spy(self, *args, **kwargs):
        threads.add(threading.current_thread().name)
        return send(self, *args, **kwargs)

    monkeypatch.setattr(rr.RecordingStream, "send_columns", spy)
    with Runtime("grub", warm_up=False, record=True, recordings_dir=tmp_path) as rt:
        wait_until(lambda: rt.recorder.status().rows_written > 100, "rows written")
    assert threads == {"softarm-recorder"}


def test_live_metrics_equal_the_metrics_recomputed_from_the_file(tmp_path: Path) -> None:
    with SimRuntime("grub", warm_up=False, record=True, recordings_dir=tmp_path) as rt:  # every tick on time
        rt.start_goal("steps", steps_goal(rt, amplitude_deg=20.0, hold_s=1.0), repeat=True)
        wait_until(lambda: (m := rt.recorder.live_metrics()) and m["duration_s"] > 3.0, "3 s of steps")
        name = rt.recorder.current_name()
    live = rt.recorder.finished_metrics(name)
    again = recording_metrics(tmp_path / name)
    assert live["goal_kind"] == again["goal_kind"] == "steps"
    assert live["samples"] == again["samples"] > 800
    assert live["duration_s"] == pytest.approx(again["duration_s"], abs=1e-12)
    assert live["links"] == again["links"] and set(live["links"]) == {"1"}
    assert live["joints"] == again["joints"]
    assert 0.1 < live["links"]["1"]["rms_error_deg"] < 20.0  # a real number: the arm moved


def test_a_recording_that_cannot_be_written_stops_but_the_loop_goes_on(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the recordings folder should be")
    with Runtime("grub", warm_up=False, record=True, recordings_dir=blocker) as rt:
        wait_until(lambda: rt.recorder.status().write_errors == 1, "the write error")
        status = rt.recorder.status()
        assert not status.enabled and "not-a-folder" in status.last_error
        ticks = rt.snapshot().control.ticks
        wait_until(lambda: rt.snapshot().control.ticks > ticks + 100, "the loop to go on ticking")
        assert rt.running and rt.snapshot().control.faults == 0
        wait_until(lambda: rt.recorder.status().rows_dropped > 100, "rows dropped, counted")
    assert rt.recorder.status().write_errors == 1  # logged and counted once


# -- SIGKILL ---------------------------------------------------------------------


def call_post(url: str) -> dict:
    return send_json("POST", url, timeout_s=60.0)


def test_a_console_killed_with_sigkill_leaves_a_readable_recording(start_serve, tmp_path: Path) -> None:
    with start_serve("--plant", "grub", "--recordings-dir", str(tmp_path)) as served:
        served.wait_for_line(r"operator page:")
        api = served.base_url
        wait_until(lambda: get_json(f"{api}/api/recordings/current")["name"], "the recording to start")
        wait_until(lambda: get_json(f"{api}/api/state")["t_s"] > 3.0, "3 s of sim time", timeout_s=60)
        ticks_before = get_json(f"{api}/api/controller")["ticks"]
        t_before = get_json(f"{api}/api/state")["t_s"]  # at or after those ticks
        viewer = call_post(f"{api}/api/recordings/{get_json(f'{api}/api/recordings/current')['name']}/open")
        time.sleep(1.0)  # the writer flushes every 0.25 s: what was there a second ago is on disk
        children = child_pids(served.proc.pid)  # the loop process and rerun's viewer
        served.proc.send_signal(signal.SIGKILL)
        assert served.proc.wait(timeout=10) == -signal.SIGKILL
    # rerun's viewer, a child of the console, dies with it (Linux)
    wait_until(lambda: port_is_free(viewer["viewer_port"]) and port_is_free(viewer["grpc_port"]),
               "the rerun viewer to go with the console", timeout_s=15)
    # the loop process engages the e-stop, finishes the recording and exits: read it after that
    wait_until(lambda: not any(process_alive(pid) for pid in children), "the loop process to exit", timeout_s=30)
    path = only_file(tmp_path)
    t, _q = read_series(path, "plant/q_deg")  # rerun's own reader would refuse a cut-off file
    survived = int(np.sum(t <= t_before))
    fraction = survived / ticks_before
    print(f"SIGKILL: {survived} rows up to t = {t_before:.3f} s, where the controller had run {ticks_before} "
          f"ticks ({min(fraction, 1.0):.1%} survived); {len(t)} rows in all, to t = {t[-1]:.3f} s "
          f"(killed at about t = {t_before + 1.0:.3f} s)")
    assert fraction >= 0.8
    assert recording_metrics(path)["samples"] == len(t)  # `softarm recordings show` reads it too
    assert any("UI process is gone" in text for text in texts_of(path, "events/estop"))


def test_a_runtime_started_again_records_a_new_run(tmp_path: Path) -> None:
    rt = Runtime("grub", warm_up=False, record=True, recordings_dir=tmp_path)
    for _ in range(2):
        rt.start()
        try:
            rows = rt.recorder.status().rows_written
            wait_until(lambda: rt.recorder.status().rows_written > rows + 30, "rows")
        finally:
            rt.stop()
    files = rt.recorder.status().files
    assert len(files) == 2 and all(recording_summary(tmp_path / f)["samples"] > 30 for f in files)
