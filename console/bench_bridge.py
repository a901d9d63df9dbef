"""`softarm bench --bridge`: the console's control loop through rosbridge, beside the simulator.

Two phases, measured one after the other in one run on the same machine, then the e-stop:

1. **simulated**: the console's :class:`~console.runtime.Runtime` on a
   :class:`~plant.simulator.SimulatedPlant`, real time, the chosen controller
   stepping one joint back and forth;
2. **bridge**: the same Runtime and goal on a :class:`~plant.hardware.plant.HardwarePlant`
   talking rosbridge (roslibpy) to the hardware emulator in a process of its own
   (:class:`~plant.hardware.emulator_process.EmulatorProcess`), as it would to the robot.

Reported per phase: control ticks per second, deadlines met, start and completion
latency and period jitter (p50 / p99 / max, :mod:`console.deadline`), step time; for
the bridge also each sensor topic's rate and latency (its header stamp to its arrival
in the bridge), the watchdog's fault events, the robot's view of the commands (their
rate, heartbeat timeouts) and, once the loop is stopped, the command latency: a
probe of ``probe_writes`` writes, each timed from ``HardwarePlant.write`` to the
emulator's receipt (one machine, one monotonic clock). Ratios are bridge / simulated.

3. **e-stop** (still through the bridge, the loop running): ``estop_tries`` times the
   operator's e-stop (:meth:`Runtime.engage_estop`) with the chambers held well above
   0 kPa by the controller (:func:`estop_trials`): the time from the request to the
   robot's receipt of the safe state (every chamber 0 kPa; Baxter: the hold), median and
   worst, and whether the first command sent after each request was the safe state
   itself rather than a rate-limited step toward it.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from console.goal import build_steps
from console.runtime import Runtime
from console.control import validate_mode
from plant import PLANT_NAMES
from plant.hardware.config import example_path, load_hardware_config
from plant.hardware.emulator_process import EmulatorProcess
from plant.hardware.plant import HardwarePlant
from plant.interface import Command, InputKind

__all__ = ["BridgeBenchConfig", "run_bridge_bench", "format_bridge_bench", "estop_trials"]


@dataclass(frozen=True)
class BridgeBenchConfig:
    """What `softarm bench --bridge` runs (see the module docstring)."""

    plant: str = "king-louie"
    controller: str = "ct-mpc"
    duration_s: float = 20.0
    warm_up_s: float = 2.0
    amplitude_deg: float = 20.0
    hold_s: float = 2.0
    probe_writes: int = 200
    estop_tries: int = 20

    def __post_init__(self) -> None:
        if self.plant not in PLANT_NAMES:
            raise ValueError(f"unknown plant {self.plant!r}: {', '.join(PLANT_NAMES)}")
        validate_mode(self.controller, self.plant)
        for name in ("duration_s", "warm_up_s", "hold_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        if self.probe_writes < 10:
            raise ValueError(f"probe_writes must be at least 10, got {self.probe_writes}")
        if self.estop_tries < 1:
            raise ValueError(f"estop_tries must be at least 1, got {self.estop_tries}")


Progress = Callable[[str, float, float], None]
"""on_progress(phase, elapsed_s, length_s)."""


def _spread(s: Any) -> dict[str, float] | None:
    return None if s is None else {"p50_us": s.p50_us, "p99_us": s.p99_us, "max_us": s.max_us}


def _measure(rt: Runtime, cfg: BridgeBenchConfig, phase: str, on_progress: Progress | None) -> dict[str, Any]:
    """Run ``rt`` with the stepping goal: warm up, reset the statistics, measure."""
    rt.start_goal("steps", build_steps(rt.info, cfg.amplitude_deg, cfg.hold_s, joints=[_stepping_joint(rt)]),
                  repeat=True)
    time.sleep(cfg.warm_up_s)
    rt.reset_control_stats()
    t0 = time.perf_counter()
    ticks0 = rt.snapshot().control.ticks
    while (elapsed := time.perf_counter() - t0) < cfg.duration_s:
        if on_progress is not None:
            on_progress(phase, elapsed, cfg.duration_s)
        time.sleep(min(0.5, cfg.duration_s - elapsed))
    snap = rt.snapshot()
    wall = time.perf_counter() - t0
    c, d = snap.control, snap.control.deadline
    return {
        "control_rate_asked_hz": c.rate_hz,
        "control_ticks_per_s": (c.ticks - ticks0) / wall,
        "deadlines_met": c.deadlines_met,
        "deadline_misses": c.deadline_misses,
        "skipped_ticks": c.skipped_ticks,
        "faults": c.faults,
        "start_latency": _spread(d.start_latency) if d else None,
        "latency": _spread(d.latency) if d else None,
        "jitter": _spread(d.jitter) if d else None,
        "step_time": _spread(d.step_time) if d else None,
        "wall_s": wall,
    }


def _stepping_joint(rt: Runtime) -> int:
    """The elbow on King Louie (its thesis step), the first joint elsewhere."""
    names = rt.info.joint_names
    return names.index("elbow") if "elbow" in names else 0


def _command_latency(hp: HardwarePlant, emulator: EmulatorProcess, writes: int) -> dict[str, float]:
    """Write the rest input ``writes`` times, one at a time, each timed to its receipt."""
    latencies = []
    u = hp.rest_input()
    for _ in range(writes):
        before = emulator.last_command_perf()
        hp.write(Command(u))
        sent = hp.last_write_perf
        deadline = time.perf_counter() + 2.0
        while (received := emulator.last_command_perf()) == before:
            if time.perf_counter() > deadline:
                raise RuntimeError("a command did not reach the emulator within 2 s")
            time.sleep(0.0002)
        latencies.append(received - sent)
        time.sleep(0.003)
    ms = np.asarray(latencies) * 1e3
    return {"p50_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max()),
            "writes": writes}


def _driven_again(rt: Runtime, hp: HardwarePlant, emulator: EmulatorProcess, since_perf: float,
                   refill_kpa: float, deadline: float) -> int:
    """Wait until the controller drives the robot again after ``since_perf``: a command of
    the loop has reached it and, on a pneumatic arm, its chambers hold ``refill_kpa`` on
    average. A watchdog latch meanwhile (a sensor stalled on a loaded machine: the plant
    vents and nothing refills) is cleared as soon as its cause is gone; returns how many."""
    clears = 0
    n = rt.info.n_joints
    while True:
        if hp.watchdog.latched and hp.clear_fault()[0]:
            clears += 1
        got = emulator.commands_after(since_perf, 1)
        if got and (hp.info.input_kind is not InputKind.PRESSURE
                    or float(np.mean(emulator.sim_state()[2 * n:])) >= refill_kpa):
            return clears
        if time.perf_counter() > deadline:
            raise RuntimeError(f"the controller did not drive {rt.info.name} again after the e-stop "
                               f"(watchdog: {hp.watchdog.reason or 'quiet'})")
        time.sleep(0.005)


def estop_trials(rt: Runtime, hp: HardwarePlant, emulator: EmulatorProcess, tries: int = 20, *,
                 refill_kpa: float = 20.0, held_messages: int = 3, timeout_s: float = 10.0) -> list[dict[str, Any]]:
    """Engage and clear the operator's e-stop ``tries`` times on ``rt``, a running Runtime
    on ``hp`` over rosbridge to ``emulator``, each once the controller holds the chambers
    at ``refill_kpa`` on average again (Baxter: once it commands again), and each held
    until the robot has received ``held_messages`` commands from the safe state on.

    The commands are told apart by their heartbeats, which number them in the order sent:
    one already on its way when the request is made is no answer to it. Per try:

    - ``latency_s``: from the request to the robot's receipt of the safe state (0 kPa on
      every chamber; Baxter: the hold the plant holds once the e-stop is engaged);
    - ``first`` (the input, kPa / rad) and ``first_is_safe``: the first command sent after
      the request, and whether it was the safe state itself;
    - ``before_safe``: commands sent after the request but before the safe state (the
      control tick under way when the request came: the loop takes it at its next iteration);
    - ``held_safe``: whether every command from the safe state on, while engaged, was it;
    - ``in_flight``: commands sent before the request and received after it;
    - ``watchdog_clears``: watchdog latches cleared while waiting for the refill.

    Raises:
        RuntimeError: the safe state did not reach the robot, or the controller did not
            drive it again, within ``timeout_s``.
    """
    results = []
    since = time.perf_counter()
    quiet = _EStopLogFilter()
    runtime_log = logging.getLogger("console.runtime")
    runtime_log.addFilter(quiet)  # the e-stops asked for here: summed up by the caller, not logged one by one
    try:
        for _ in range(tries):
            results.append(_estop_trial(rt, hp, emulator, since, refill_kpa, held_messages, timeout_s))
            since = time.perf_counter()
    finally:
        runtime_log.removeFilter(quiet)
    return results


class _EStopLogFilter(logging.Filter):
    """Drops the runtime's one-line warnings of an e-stop engaged and cleared."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(("EMERGENCY STOP engaged", "emergency stop cleared"))


def _estop_trial(rt: Runtime, hp: HardwarePlant, emulator: EmulatorProcess, since: float, refill_kpa: float,
                 held_messages: int, timeout_s: float) -> dict[str, Any]:
    """One try of :func:`estop_trials`: wait for the refill after ``since``, engage, wait for
    the safe state ``held_messages`` times at the robot, clear."""
    clears = _driven_again(rt, hp, emulator, since, refill_kpa, time.perf_counter() + timeout_s)
    heartbeat = hp.heartbeat  # the commands numbered above it are sent after the request
    t0 = time.perf_counter()
    rt.engage_estop("bench: e-stop latency")
    safe = np.zeros(hp.info.n_inputs) if hp.info.input_kind is InputKind.PRESSURE else rt.command

    def is_safe(c: dict) -> bool:
        return c["u"] is not None and bool(np.allclose(c["u"], safe, rtol=0.0, atol=1e-9))

    deadline = t0 + timeout_s
    while True:
        got = emulator.commands_after(t0, None)
        after = [c for c in got if c["heartbeat"] is not None and c["heartbeat"] > heartbeat]
        hit = next((i for i, c in enumerate(after) if is_safe(c)), None)
        if hit is not None and len(after) - hit >= held_messages:
            break
        if time.perf_counter() > deadline:
            rt.clear_estop()
            raise RuntimeError(f"the safe state did not reach the robot {held_messages} times within {timeout_s:g} s")
        time.sleep(0.002)  # the arrival times are the emulator's: polling adds nothing to them
    rt.clear_estop()
    return {
        "latency_s": after[hit]["perf_s"] - t0,
        "first": after[0]["u"],
        "first_is_safe": hit == 0,
        "before_safe": hit,
        "held_safe": all(is_safe(c) for c in after[hit:]),
        "in_flight": len(got) - len(after),
        "watchdog_clears": clears,
    }


def _estop_summary(trials: list[dict[str, Any]], hp: HardwarePlant) -> dict[str, Any]:
    ms = np.asarray([t["latency_s"] for t in trials]) * 1e3
    return {
        "tries": len(trials),
        "safe_state": "vent" if hp.info.input_kind is InputKind.PRESSURE else "hold",
        "command_period_ms": hp.write_period_s * 1e3,
        "median_ms": float(np.median(ms)),
        "worst_ms": float(ms.max()),
        "latencies_ms": [float(v) for v in ms],
        "every_first_message_safe": all(t["first_is_safe"] for t in trials),
        "first_messages_safe": sum(t["first_is_safe"] for t in trials),
        "ticks_under_way_first": sum(t["before_safe"] for t in trials),
        "every_hold_safe": all(t["held_safe"] for t in trials),
        "in_flight": sum(t["in_flight"] for t in trials),
        "watchdog_clears": sum(t["watchdog_clears"] for t in trials),
    }


def run_bridge_bench(cfg: BridgeBenchConfig, *, json_path: Path | None = None,
                     on_progress: Progress | None = None) -> dict[str, Any]:
    """The phases of the module docstring; the results as a dict (also written to ``json_path``).

    Raises:
        RuntimeError: the emulator or the bridge did not come up, or a probe command was lost.
    """
    doc: dict[str, Any] = {"config": cfg.__dict__.copy()}
    with Runtime(cfg.plant, controller=cfg.controller) as rt:
        doc["simulated"] = _measure(rt, cfg, "simulated", on_progress)

    config = load_hardware_config(example_path(cfg.plant))
    with EmulatorProcess(cfg.plant, config) as emulator:
        config = config.model_copy(update={"rosbridge": config.rosbridge.model_copy(update={"port": emulator.port})})
        hp = HardwarePlant(config)
        try:
            received0 = emulator.stats()["commands"]["received"]
            rt = Runtime(cfg.plant, controller=cfg.controller, plant_factory=lambda _name: hp)
            with rt:
                t0 = time.perf_counter()
                bridge = _measure(rt, cfg, "bridge", on_progress)
                status = hp.hardware_status()
                robot = emulator.stats()
                span = time.perf_counter() - t0
                estop = _estop_summary(estop_trials(rt, hp, emulator, cfg.estop_tries), hp)
            bridge["topics"] = status["topics"]
            bridge["watchdog"] = {"fault_events": status["fault_events"], "reason": status["reason"]}
            bridge["robot"] = {
                "commands_per_s": (robot["commands"]["received"] - received0) / span,
                "heartbeat_stale_events": robot["heartbeat"]["stale_events"],
                "published_hz": {name: t["achieved_hz"] for name, t in robot["topics"].items()},
            }
            if hp.watchdog.latched:
                hp.clear_fault()
            bridge["estop"] = estop
            bridge["command_latency"] = _command_latency(hp, emulator, cfg.probe_writes)
        finally:
            hp.close()
    doc["bridge"] = bridge
    if json_path is not None:
        json_path.write_text(json.dumps(doc, indent=2, default=float))
    return doc


def _fmt_spread(s: dict | None) -> str:
    if s is None:
        return "-"
    return f"{s['p50_us']:.0f} / {s['p99_us']:.0f} / {s['max_us']:.0f}"


def _ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None or b == 0:
        return "-"
    return f"{a / b:.2f}"


def format_bridge_bench(doc: dict[str, Any]) -> str:
    """The two phases side by side, then what only the bridge has."""
    cfg, sim, hw = doc["config"], doc["simulated"], doc["bridge"]
    lines = [
        f"{cfg['plant']} under {cfg['controller']} at {sim['control_rate_asked_hz']:g} Hz, "
        f"{cfg['duration_s']:g} s per phase, steps of {cfg['amplitude_deg']:g} deg every {cfg['hold_s']:g} s",
        f"{'':30}{'simulated':>24}{'through rosbridge':>24}{'ratio':>10}",
    ]

    def row(label: str, a: str, b: str, r: str = "") -> None:
        lines.append(f"{label:30}{a:>24}{b:>24}{r:>10}")

    row("control ticks / s", f"{sim['control_ticks_per_s']:.1f}", f"{hw['control_ticks_per_s']:.1f}",
        _ratio(hw["control_ticks_per_s"], sim["control_ticks_per_s"]))
    met = [x["deadlines_met"] for x in (sim, hw)]
    row("deadlines met", *(f"{m * 100:.2f} %" if m is not None else "-" for m in met))
    row("misses / skipped ticks", f"{sim['deadline_misses']} / {sim['skipped_ticks']}",
        f"{hw['deadline_misses']} / {hw['skipped_ticks']}")
    for key, label in (("start_latency", "start latency p50/p99/max us"), ("latency", "write latency p50/p99/max us"),
                       ("jitter", "period jitter p50/p99/max us"), ("step_time", "step time p50/p99/max us")):
        a, b = sim[key], hw[key]
        row(label, _fmt_spread(a), _fmt_spread(b), f"{_ratio(b['p99_us'], a['p99_us'])} p99" if a and b else "")
    lat = hw["command_latency"]
    lines.append("")
    lines.append(f"command latency, write -> robot receives ({lat['writes']} probes, loop stopped): "
                 f"p50 {lat['p50_ms']:.2f} ms, p95 {lat['p95_ms']:.2f} ms, max {lat['max_ms']:.2f} ms")
    e = hw["estop"]
    lines.append(f"e-stop, request -> robot receives the safe state ({e['safe_state']}, {e['tries']} tries): "
                 f"median {e['median_ms']:.2f} ms, worst {e['worst_ms']:.2f} ms "
                 f"(command period {e['command_period_ms']:.2f} ms); first command after the request the safe "
                 f"state itself: {e['first_messages_safe']}/{e['tries']}"
                 + ("" if e["every_first_message_safe"] else
                    f" (before it in the others: {e['ticks_under_way_first']} command(s) of a control tick under way)")
                 + ("" if e["every_hold_safe"] else "; NOT held: another command followed the safe state"))
    robot = hw["robot"]
    lines.append(f"the robot received {robot['commands_per_s']:.1f} commands/s; heartbeat timeouts: "
                 f"{robot['heartbeat_stale_events']}; watchdog fault events: {hw['watchdog']['fault_events']}"
                 + (f" ({hw['watchdog']['reason']})" if hw["watchdog"]["reason"] else ""))
    lines.append("sensor topics (published by the robot / received by the bridge, latency stamp -> arrival):")
    for name, t in hw["topics"].items():
        lat = t["latency_ms"]
        lines.append(f"  {name:40} {robot['published_hz'].get(name, float('nan')):7.1f} / {t['rate_hz']:7.1f} Hz"
                     + (f"   latency p50 {lat['p50']:.2f} ms, max {lat['max']:.2f} ms" if lat else "   (no stamps)"))
    return "\n".join(lines)
