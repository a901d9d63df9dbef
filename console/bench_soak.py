"""``softarm bench --soak``: minutes through the emulator under load, with no spurious latch.

It runs what a lab runs on the day of a demo, on one machine: the robot's stand-in
(``softarm emulate-hardware``'s :class:`~plant.hardware.emulator_process.EmulatorProcess`,
with a shipped hardware file of ``plant/hardware/examples/``) and ``softarm serve
--hardware`` on it, a step goal on every joint, and beside them the loads of
``softarm bench --load`` (CPU-bound processes, Chromium showing the operator page). For
``duration_s`` it polls ``/api/hardware`` and counts every watchdog latch (each is cleared,
so the next one counts too), with its reason; it keeps each sensor topic's longest gap
between two messages (what ``safety.stale_s`` is held against), the robot's heartbeat
timeouts and the loop's deadlines. Then it kills the emulator (SIGKILL: the robot gone)
and checks what the operator must see: the safe state latched, the console still
answering, and a clear refused while the robot is gone.

The emulator stands in for a robot whose sensors and valves run on their own boards: it
runs SCHED_FIFO 30 (below the console's loop process, above the loads; nice -5 when
that is refused), so that its own publishing is not starved by the loads or by the
console's real-time loop process on the same two cores, and a latch means the console's
side fell behind, not the stand-in's.
"""

from __future__ import annotations

import os
import re
import signal
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx

from console.bench_load import BenchServer, LoadConfig, _ExtraLoads

__all__ = ["SoakConfig", "run_soak_bench", "format_soak_bench"]

_EMULATOR_NICE = -5
_EMULATOR_FIFO = 30


@dataclass(frozen=True)
class SoakConfig:
    """What ``softarm bench --soak`` runs.

    Attributes:
        plant: the robot (its shipped hardware file).
        controller: the control mode.
        duration_s: how long under load.
        cpu_hogs, chromium: the loads beside it (``softarm bench --load``'s).
        poll_s: how often ``/api/hardware`` is read.
        step_deg, hold_s: the step goal every joint follows meanwhile.
    """

    plant: str = "grub"
    controller: str = "ct-mpc"
    duration_s: float = 600.0
    cpu_hogs: int = 1
    chromium: bool = True
    poll_s: float = 0.5
    step_deg: float = 15.0
    hold_s: float = 4.0


def _hardware_file(plant: str, port: int, folder: Path) -> Path:
    """The shipped hardware file of ``plant``, pointed at the emulator's port."""
    from plant.hardware.config import example_path

    text = example_path(plant).read_text()
    pointed, n = re.subn(r"(?m)^port = \d+", f"port = {port}", text, count=1)
    if n != 1:
        raise RuntimeError(f"{example_path(plant)} has no `port = N` line to point at the emulator")
    path = folder / f"{plant}.toml"
    path.write_text(pointed)
    return path


def _raise_emulator(pid: int) -> str:
    """SCHED_FIFO for every thread of the emulator's process (else nice); what it got."""
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(_EMULATOR_FIFO))
        return f"fifo {_EMULATOR_FIFO}"
    except (PermissionError, OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, pid, _EMULATOR_NICE)
        return f"nice {_EMULATOR_NICE}"
    except (PermissionError, OSError):
        return "normal (no permission to raise it)"


def run_soak_bench(cfg: SoakConfig, on_progress: Callable[[float, dict], None] | None = None) -> dict[str, Any]:
    """The soak (module docstring); its results as a JSON-ready dict."""
    from plant.hardware.config import example_path, load_hardware_config
    from plant.hardware.emulator_process import EmulatorProcess

    config = load_hardware_config(example_path(cfg.plant))
    latches: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="softarm-soak-") as tmp, \
            EmulatorProcess(cfg.plant, config) as emulator:
        emulator_priority = _raise_emulator(emulator.pid)
        hardware = _hardware_file(cfg.plant, emulator.port, Path(tmp))
        load_cfg = LoadConfig(plant=cfg.plant, controller=cfg.controller, cpu_hogs=cfg.cpu_hogs, chromium=cfg.chromium)
        with BenchServer(load_cfg, extra_args=("--hardware", str(hardware))) as server, \
                httpx.Client(base_url=server.base_url, timeout=10.0, headers=server.headers) as client:
            n = len(client.get("/api/plant").json()["joint_names"])
            goal = client.put("/api/goal", json={"kind": "steps", "amplitude_deg": cfg.step_deg, "hold_s": cfg.hold_s,
                                                 "joints": list(range(1, n + 1))})
            goal.raise_for_status()
            with _ExtraLoads(load_cfg, server.operator_url):
                _clear_start_up(client)
                client.post("/api/loop/reset")
                events = client.get("/api/hardware").json()["fault_events"]
                gaps: dict[str, float] = {}
                start = time.monotonic()
                while (elapsed := time.monotonic() - start) < cfg.duration_s:
                    status = client.get("/api/hardware").json()
                    for name, topic in status["topics"].items():
                        gaps[name] = max(gaps.get(name, 0.0), topic.get("max_gap_ms") or 0.0)
                    if status["fault_events"] > events:  # a new latch (or several) since the last poll
                        latches.append({"t_s": round(elapsed, 2), "reason": status["reason"],
                                        "count": status["fault_events"] - events})
                        events = status["fault_events"]
                    if status["fault"]:
                        client.post("/api/hardware/clear")  # refused while its cause persists; tried again
                    if on_progress is not None:
                        on_progress(elapsed, {"latches": sum(x["count"] for x in latches)})
                    time.sleep(cfg.poll_s)
                loop = client.get("/api/loop").json()
                robot = emulator.stats()
                _clear_start_up(client)  # the kill's latch must be the kill's
            # the robot gone: the watchdog must latch, the console stay up, the clear be refused
            before = client.get("/api/hardware").json()["fault_events"]
            os.kill(emulator.pid, signal.SIGKILL)
            after = _after_the_robot_is_gone(client, before, config.safety.stale_s)
    return {
        "config": asdict(cfg),
        "emulator_priority": emulator_priority,
        "stale_s": config.safety.stale_s,
        "heartbeat_timeout_s": config.safety.heartbeat_timeout_s,
        "latches": latches,
        "latch_count": sum(x["count"] for x in latches),
        "max_gap_ms": gaps,
        "heartbeat_timeouts": robot["heartbeat"]["stale_events"],
        "commands_received": robot["commands"]["received"],
        "deadlines_met": loop["deadlines_met"],
        "deadline_misses": loop["deadline_misses"],
        "latency_max_us": loop["latency"]["max_us"] if loop.get("latency") else None,
        "scheduler": loop.get("scheduler"),
        "robot_gone": after,
    }


def _clear_start_up(client: httpx.Client, timeout_s: float = 30.0) -> None:
    """Clear a latched watchdog (the start-up's, or the loads' starting) before counting."""
    deadline = time.monotonic() + timeout_s
    while client.get("/api/hardware").json()["fault"] and time.monotonic() < deadline:
        client.post("/api/hardware/clear")
        time.sleep(0.2)


def _after_the_robot_is_gone(client: httpx.Client, events_before: int, stale_s: float) -> dict[str, Any]:
    """Once the robot is killed: a new latch, the console answering, a clear refused (tried
    well after the data went stale, as an operator would)."""
    deadline = time.monotonic() + 30.0
    status: dict[str, Any] = {}
    while time.monotonic() < deadline:
        status = client.get("/api/hardware").json()
        if status["fault"] and status["fault_events"] > events_before:
            break
        time.sleep(0.05)
    time.sleep(max(1.0, 10 * stale_s))  # the operator presses Clear a second later
    clear = client.post("/api/hardware/clear")
    health = client.get("/api/health")
    final = client.get("/api/hardware").json()
    return {
        "latched": bool(status.get("fault")) and status.get("fault_events", 0) > events_before,
        "reason": status.get("reason"),
        "safe_state": final.get("safe_state"),
        "last_command": final.get("commands", {}).get("last"),
        "console_answers": health.status_code == 200,
        "clear_status": clear.status_code,
        "clear_detail": clear.json().get("detail"),
        "still_latched": bool(final.get("fault")),
    }


def format_soak_bench(doc: dict[str, Any]) -> str:
    """What ``softarm bench --soak`` prints."""
    c = doc["config"]
    loads = ", ".join(filter(None, [f"{c['cpu_hogs']} CPU-bound process(es)" if c["cpu_hogs"] else "",
                                    "Chromium showing the operator page" if c["chromium"] else ""])) or "none"
    gone = doc["robot_gone"]
    lines = [
        f"{c['plant']} through the emulator ({doc['emulator_priority']}), {c['controller']}, "
        f"{c['duration_s']:g} s; loads: {loads}; scheduler: {doc['scheduler']}",
        f"watchdog latches: {doc['latch_count']}" + "".join(f"\n  at {x['t_s']} s: {x['reason']}"
                                                           for x in doc["latches"]),
        f"longest gap between two messages (stale_s {1e3 * doc['stale_s']:g} ms): "
        + ", ".join(f"{name} {gap:.1f} ms" for name, gap in sorted(doc["max_gap_ms"].items())),
        f"robot heartbeat timeouts ({1e3 * doc['heartbeat_timeout_s']:g} ms): {doc['heartbeat_timeouts']}; "
        f"commands received {doc['commands_received']}",
        f"deadlines met {100 * (doc['deadlines_met'] or 0):.3f} % ({doc['deadline_misses']} misses), "
        f"worst latency {doc['latency_max_us']} us",
        f"robot killed: latched {gone['latched']} ({gone['reason']}), safe state {gone['safe_state']} "
        f"{gone['last_command']}, console answers {gone['console_answers']}, clear -> {gone['clear_status']} "
        f"({gone['clear_detail']})",
    ]
    return "\n".join(lines)
