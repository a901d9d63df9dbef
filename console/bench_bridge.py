"""`softarm bench --bridge`: the console's control loop through rosbridge, beside the simulator.

Two phases, measured one after the other in one run on the same machine:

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
"""

from __future__ import annotations

import json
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
from plant.interface import Command

__all__ = ["BridgeBenchConfig", "run_bridge_bench", "format_bridge_bench"]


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


def run_bridge_bench(cfg: BridgeBenchConfig, *, json_path: Path | None = None,
                     on_progress: Progress | None = None) -> dict[str, Any]:
    """Both phases (module docstring); the results as a dict (also written to ``json_path``).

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
            bridge["topics"] = status["topics"]
            bridge["watchdog"] = {"fault_events": status["fault_events"], "reason": status["reason"]}
            bridge["robot"] = {
                "commands_per_s": (robot["commands"]["received"] - received0) / span,
                "heartbeat_stale_events": robot["heartbeat"]["stale_events"],
                "published_hz": {name: t["achieved_hz"] for name, t in robot["topics"].items()},
            }
            if hp.watchdog.latched:
                hp.clear_fault()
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
