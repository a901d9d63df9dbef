"""What the UI process may ask of the runtime in the loop process: the one list both sides read.

:class:`console.loop.client.RuntimeClient` offers exactly these names of
:class:`console.runtime.Runtime`, and the loop process answers exactly these
(:mod:`console.loop.process`): a name on neither list cannot be reached from the UI.
"""

from __future__ import annotations

__all__ = ["PROPERTIES", "CALLS", "CHANGES", "RECORDER_CALLS"]

PROPERTIES = frozenset({
    "running", "plant_names", "plant", "info", "dt_s", "command", "controller_names", "controller", "weights",
    "active_weights", "goal", "hardware", "paused", "adaptive", "law", "adaptive_gains", "recordings_dir",
    "theta_dir",
})
"""Attributes read as they are."""

CALLS = frozenset({
    "rest_input", "reset_control_stats", "history", "theta_history", "gain_fields", "default_weights",
    "default_adaptive_gains", "sim_time_s", "hardware_status", "clear_hardware_fault", "pause", "resume",
    "estop_status", "engage_estop", "clear_estop", "set_command", "set_payload_lb", "set_payload",
    "set_controller", "set_weights", "patch_weights", "start_goal", "stop_goal", "adaptive_layout",
    "adaptive_parameter_layout", "adaptive_links", "set_law", "patch_adaptive_gains", "theta", "reset_theta",
    "theta_files", "save_theta", "load_theta", "switch_plant", "reset",
})
"""Methods called with pickled arguments (the snapshot is read off the board instead)."""

CHANGES = frozenset({
    "reset_control_stats", "clear_hardware_fault", "pause", "resume", "engage_estop", "clear_estop",
    "set_command", "set_payload_lb", "set_payload", "set_controller", "set_weights", "patch_weights",
    "start_goal", "stop_goal", "set_law", "patch_adaptive_gains", "reset_theta", "load_theta",
    "switch_plant", "reset",
})
"""The calls after which the loop process posts a fresh snapshot before it answers, so a read
that follows a change sees it."""

RECORDER_CALLS = frozenset({"current_name", "is_current", "live_metrics", "status"})
"""What the recordings API asks of the live recorder (:class:`console.recorder.RunRecorder`)."""
