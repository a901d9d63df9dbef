"""The viser 3D view and operator GUI of a :class:`~console.runtime.Runtime`.

:class:`Viewer` shows the running plant's URDF with a translucent ghost at the goal,
the payload and the end-effector trail (:class:`console.arm_scene.ArmScene`)
and, in ``add_folder`` blocks:

- "Plant": a plant dropdown, the loop status, Pause / Run (the simulation
  freezes in sim time) and a reset button;
- "Controller": the control mode (the plant's modes of :mod:`controllers.catalog`)
  and its status (rate
  achieved, last and median step time, deadline misses, solver failures,
  faults);
- "Goal": steps or a sine (amplitude, hold time or period, which joints), or a
  goal script typed in the text format of :mod:`controllers.goals` (poses as
  steps, ``grasp``/``release`` that attach and detach the payload), built pose by
  pose with "Add this pose", looped or not; "Run pick-and-place demo" loads the
  shipped script and runs it under its controller; Start and Stop;
- "Gains": one folder per joint with a slider per MPC weight; the gains, their
  descriptions and slider ranges come from the pydantic schema
  (:mod:`controllers.gains`, ``json_schema_extra``); a change applies once the
  slider has been let go;
- "Adaptation" (folded away): the adaptive law (none, mrac-mpc, mrac-direct,
  composite-mpc, switched live on the running adaptive controller), its
  status, theta save / load / reset, one folder per adapted link with
  alpha_ref and Gamma and sigma per regressor element (from
  :class:`controllers.adaptive.AdaptiveGains`; a change applies when the
  slider has been let go, not while it is dragged), the deadband and the
  composite law's settings, and theta plots per link;
- "Command": one slider per input (chamber pressure in kPa for the pneumatic
  arms, q_des in degrees for Baxter), live only in open loop (in closed loop
  they show the controller's command), and payload buttons 0, 1, 2, 3 lb;
- "Plots" (:mod:`console.live_plots`): q, q_goal and q_ref per joint (deg) with the
  gain changes marked, chamber pressures and commands (kPa), and the controller's
  step time (us);
- "Presets" (folded away): save what runs as a named preset, load one, or reset the
  gains to the controller's defaults (:mod:`console.presets`).

With an operator token (``softarm serve --token``, :mod:`console.access`) each client
gets a token field of its own at the top of the panel; until it holds the token, every
callback that would change the plant puts its widget back and says "view-only"
(:meth:`Viewer._guard`); engaging the e-stop stays open to everyone.

It never touches physics: it reads :meth:`Runtime.snapshot` and
:meth:`Runtime.history` from its own thread, moving the 3D model at most at
``scene_rate_hz`` (``ViserUrdf.update_cfg`` costs several ms, so never at the
physics rate) and refreshing plot, status and slider positions at
``gui_rate_hz``. Only that thread builds and updates GUI and scene handles;
GUI callbacks (run by viser in its thread pool) only call the runtime's
thread-safe setters. A plant switch, from the dropdown or the REST API, shows
up as a new ``Snapshot.plant_serial``; the thread then rebuilds the plant's
part of the GUI and loads its URDF.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser
import viser.uplot
import yourdfpy

import plant
from plant.interface import Fault, InputKind, PlantInfo

from controllers.adaptive import ADAPTIVE_LAWS, AdaptiveGains
from console import live_plots
from console.arm_scene import ArmScene
from console.control import (
    OPEN_LOOP,
    AdaptiveGainField,
    AdaptiveInactiveError,
    ControllerActiveError,
    ControlStats,
    GainField,
    adaptive_gain_fields,
)
from console.access import VIEW_ONLY_MESSAGE, AccessPolicy, ClientTokens
from console.goal import LiveGoal, append_pose, build_sine, build_steps, demo_scripts, parse_goal_text
from console.presets import PresetStore, load_preset, reset_gains, save_preset
from console.runtime import Runtime, Snapshot, ThetaHistory
from console.viser_guard import ViserGuard

__all__ = ["Viewer", "load_urdf", "PAYLOAD_BUTTONS_LB"]

logger = logging.getLogger(__name__)

_PACKAGE_PREFIX = "package://"
# Where the camera looks from, relative to the robot's bounding box (in box
# diagonals): the side from which each arm's motion plane is best seen.
_CAMERA_DIRECTIONS = {
    "grub": (0.35, -1.3, 0.45),  # swings in the x-z plane
    "king-louie": (-1.0, -1.2, 0.5),  # faces -x; torso on +y
    "baxter": (1.5, -1.1, 0.7),  # faces +x
}
# A slider the operator moved less than this long ago is not pulled back to the
# runtime's command (the callback may not have reached the runtime yet).
_USER_GRACE_S = 0.5
PAYLOAD_BUTTONS_LB = ("0", "1", "2", "3")
"""The payload buttons, in lb (the thesis's payloads; 3 lb is King Louie's maximum)."""
# A gain slider (MPC weight or adaptive gain) applies its value once it has not moved for this long (let go).
_RELEASE_S = 0.3
# theta plots refresh at most this often, s (the history holds a sample per 0.1 s).
_THETA_PLOT_PERIOD_S = 0.5
# Fault notifications: at most one of each kind this often, s; and the plant faults worth one
# (clamped commands and saturated chambers are normal under MPC's bounds).
_NOTICE_PERIOD_S = 5.0
_NOTIFIED_PLANT_FAULTS = (
    Fault.REJECTED_COMMAND, Fault.STALE_SENSOR, Fault.SENSOR_NAN, Fault.SENSOR_JUMP, Fault.PRESSURE_FAULT,
)
# The live charts are redrawn at most this often, s (each redraw sends every series' window;
# the status lines and sliders refresh at the GUI rate).
_CHART_PERIOD_S = 0.25
# The saved theta files are listed again at most this often, s.
_THETA_FILES_PERIOD_S = 2.0
_NO_THETA_FILE = "(none saved)"
_NO_PRESET = "(none saved)"
# The saved presets are listed again at most this often, s.
_PRESETS_PERIOD_S = 2.0
# Goal folder defaults and ranges.
_GOAL_AMPLITUDE_DEG = (-90.0, 90.0, 1.0, 20.0)  # min, max, step, initial
_GOAL_HOLD_S = (0.5, 20.0, 0.5, 4.0)
_GOAL_PERIOD_S = (1.0, 30.0, 0.5, 8.0)


def load_urdf(urdf_path: Path) -> yourdfpy.URDF:
    """Load a plant's URDF with its visual meshes for the viewer.

    ``package://<pkg>/...`` URIs (Baxter's meshes from example-robot-data) resolve
    against :func:`plant.urdf_package_root`; other paths resolve next to the URDF.
    """
    urdf_path = Path(urdf_path)
    package_root: list[Path] = []  # looked up once, only when a package:// URI appears

    def resolve(fname: str) -> str:
        if fname.startswith(_PACKAGE_PREFIX):
            if not package_root:
                package_root.append(plant.urdf_package_root())
            _package, _, relative = fname[len(_PACKAGE_PREFIX) :].partition("/")
            return str(package_root[0] / relative)
        return yourdfpy.filename_handler_magic(fname, dir=urdf_path.parent)

    return yourdfpy.URDF.load(
        str(urdf_path),
        build_scene_graph=True,
        load_meshes=True,
        build_collision_scene_graph=False,
        load_collision_meshes=False,
        filename_handler=resolve,
    )


def _input_joint(info: PlantInfo, index: int) -> tuple[int, str]:
    """(joint number from 0, chamber sign "+"/"-"/"") of input ``index``."""
    name = info.input_names[index]
    joint, _, what = name.partition("/")
    if joint in info.joint_names:
        sign = "+" if what.endswith("plus") else "-" if what.endswith("minus") else ""
        return info.joint_names.index(joint), sign
    if info.input_kind == InputKind.PRESSURE and info.n_inputs == 2 * info.n_joints:
        return index % info.n_joints, "+" if index < info.n_joints else "-"
    return index, ""


def _input_label(info: PlantInfo, index: int) -> str:
    """Slider label: "J2 p+ (kPa)" for a chamber, "J2 right_s1 q_des (deg)" for Baxter."""
    joint, sign = _input_joint(info, index)
    if info.input_kind == InputKind.PRESSURE:
        return f"J{joint + 1} p{sign} (kPa)"
    name = info.joint_names[joint] if joint < info.n_joints else info.input_names[index]
    return f"J{joint + 1} {name} q_des (deg)"


def _input_sort_key(info: PlantInfo, index: int) -> tuple[int, int]:
    joint, sign = _input_joint(info, index)
    return joint, 1 if sign == "-" else 0


@dataclass
class _GoalWidgets:
    """The "Goal" folder's inputs."""

    kind: viser.GuiDropdownHandle[str]
    amplitude_deg: viser.GuiSliderHandle
    hold_s: viser.GuiSliderHandle
    period_s: viser.GuiSliderHandle
    joints: list[viser.GuiCheckboxHandle]
    status: viser.GuiMarkdownHandle
    script: viser.GuiTextHandle  # kind "script": a goal script (pick-and-place: grasp/release lines)
    loop: viser.GuiCheckboxHandle
    script_buttons: list[viser.GuiButtonHandle]  # shown with kind "script" only


@dataclass
class _AdaptationWidgets:
    """The "Adaptation" folder's inputs, plots and the edits waiting to be applied."""

    links: tuple[str, ...]
    layout: tuple[tuple[str, ...], ...]
    law: viser.GuiDropdownHandle[str]
    status: viser.GuiMarkdownHandle
    files: viser.GuiDropdownHandle[str]
    sliders: dict[tuple[str, int, int], viser.GuiSliderHandle] = field(default_factory=dict)
    plots: list[viser.GuiUplotHandle] = field(default_factory=list)
    plot_layout: tuple[tuple[str, ...], ...] = ()  # the plotted parameters per link (theta, then pe:)
    pending: dict[tuple[str, int, int], tuple[float, float]] = field(default_factory=dict)  # key -> (value, when)
    last_status: str = ""
    last_plot_s: float = 0.0
    last_files_s: float = 0.0
    last_theta_t_s: float = -1.0


@dataclass
class _PlantView:
    """Everything the viewer shows for one plant; rebuilt on a plant switch."""

    serial: int
    info: PlantInfo
    scene: ArmScene
    folders: list[viser.GuiFolderHandle] = field(default_factory=list)
    sliders: list[viser.GuiSliderHandle] = field(default_factory=list)
    gain_sliders: dict[tuple[str, int], viser.GuiSliderHandle] = field(default_factory=dict)
    pending_gains: dict[tuple[str, int], tuple[float, float]] = field(default_factory=dict)  # -> (value, when)
    goal: _GoalWidgets | None = None
    adaptation: _AdaptationWidgets | None = None
    plot: viser.GuiUplotHandle | None = None
    pressure_plot: viser.GuiUplotHandle | None = None
    step_plot: viser.GuiUplotHandle | None = None
    gain_change_times_s: list[float] = field(default_factory=list)  # sim times, for the plot markers
    events_seen: int | None = None  # the loop's last event looked at (None: none yet, this view is new)
    last_t_s: float = -math.inf  # sim time of the last refresh (a reset goes back)
    next_plots_s: float = 0.0  # when the charts are redrawn next (monotonic s)
    rate_samples: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))  # (t_s, Hz)
    seen_faults: tuple[str, int, int, int] | None = None  # (mode, controller faults, solver failures, estop)
    next_notice_s: dict[str, float] = field(default_factory=dict)  # per kind of notice: not before (monotonic)
    last_goal_status: str = ""


def _controller_status(stats: ControlStats) -> str:
    """The "Controller" folder's status text."""
    if stats.mode == OPEN_LOOP:
        return "**open-loop** · the Command sliders drive the plant"

    def us(value: float | None) -> str:
        return "–" if value is None else f"{value:.0f} us"

    text = (
        f"**{stats.mode}** · {stats.control_rate_hz:.0f} of {stats.rate_hz:.0f} Hz · T_c = {stats.horizon}  \n"
        f"step {us(stats.step_time_us)} last · {us(stats.median_step_time_us)} median  \n"
        f"deadline misses {stats.deadline_misses} · skipped ticks {stats.skipped_ticks}  \n"
        f"solver failures {stats.solver_failures} · faults {stats.faults} · clamped {stats.clamped_commands}"
    )
    if stats.last_fault:
        text += f"  \nlast fault: `{stats.last_fault[:160]}`"
    return text


def _adaptation_status(snap: Snapshot, mode: str, law: str | None) -> str:
    """The "Adaptation" folder's status text."""
    status = snap.adaptive
    if law is None:
        return f"no adaptive controller runs ({mode}); select mrac-mpc, mrac-direct or composite-mpc"
    if status is None:
        return f"**{law}** · starting..."
    reference = "q_ref = q_goal (sine)" if status.reference_passthrough else "q_ref: reference model (Eq 4.9)"
    adapting = [str(j + 1) for j, on in zip(status.joints, status.adapting) if on]
    omega = ", ".join(f"{v:.2f}" for v in status.omega_rad_s2)
    return (
        f"**{status.law}** · {reference}  \n"
        f"adapting links: {', '.join(adapting) if adapting else 'none (within the deadband)'}  \n"
        f"Omega = [{omega}] rad/s^2"
    )


def _goal_status(goal: LiveGoal, t_s: float) -> str:
    """The "Goal" folder's status text."""
    q_deg = ", ".join(f"{v:.0f}" for v in np.rad2deg(goal.q_goal(t_s)))
    if goal.running(t_s):
        return f"running **{goal.kind}** · t = {goal.script_time_s(t_s):.1f} s  \nq_goal = [{q_deg}] deg"
    return f"holding q_goal = [{q_deg}] deg"


def _adaptive_gain_value(gains: AdaptiveGains, key: tuple[str, int, int]) -> float:
    """The value of one adaptive slider's gain: ``(name, link, element)``, -1 where unused."""
    name, i, j = key
    value = getattr(gains, name)
    if name == "alpha_ref":
        return float(value[i])
    if name in ("gamma", "sigma"):
        return float(value[i][j])
    return float(value)


def _on_step(value: float, lo: float, hi: float, step: float) -> float:
    """``value`` rounded to a multiple of ``step`` and clipped to ``lo .. hi`` (what a slider can show)."""
    return min(max(round(value / step) * step, lo), hi)  # plain floats: called for every slider, 10 Hz


def _take_released(pending: dict, lock: threading.Lock) -> dict | None:
    """The slider edits waiting in ``pending`` (key -> (value, when moved)), taken out of it, once
    none has moved for ``_RELEASE_S`` (the operator let go); None while one still moves."""
    now = time.monotonic()
    with lock:
        if not pending or any(now - when < _RELEASE_S for _value, when in pending.values()):
            return None
        edits = dict(pending)
        pending.clear()
    return edits


_UNSEEN = object()  # an input whose shown value the follower does not know


class _InputFollower:
    """Moves the inputs to follow the runtime's values when those change elsewhere (the
    controller, the REST API, a preset, a reset), and leaves the operator's edits alone.

    viser takes an operator's edit on its event loop (the handle's value is set there) and
    runs the input's callback later, in a thread pool; the callback reads the handle's value.
    An input written back to the runtime's value in between loses the edit: the callback
    then sees the old value and does nothing (a loaded CI run lost a controller switch so).
    So an input is written only when the runtime's value has changed since the input last
    showed it (on the edge, not on the level), and not within ``_USER_GRACE_S`` of the
    operator moving it (the callback may not have reached the runtime yet). The viewer's
    own writes are recorded with :meth:`shown` / :meth:`show`; an edit the runtime refused
    is put back by :meth:`resync`.
    """

    def __init__(self) -> None:
        self._touched_s: dict[int, float] = {}
        self._shown: dict[int, object] = {}

    def touch(self, handle: object) -> None:
        """The operator moved ``handle`` just now."""
        self._touched_s[id(handle)] = time.monotonic()

    def recent(self, handle: object) -> bool:
        return time.monotonic() - self._touched_s.get(id(handle), -math.inf) < _USER_GRACE_S

    def shown(self, handle: object, value: object) -> None:
        """``handle`` shows the runtime's ``value`` (an input just built with it)."""
        self._shown[id(handle)] = value

    def show(self, handle: viser.GuiInputHandle, value: object) -> None:
        """Write the runtime's ``value`` into ``handle`` now (an edit refused in its callback)."""
        self._shown[id(handle)] = value
        handle.value = value

    def resync(self, handle: object) -> None:
        """Show the runtime's value at the next refresh, changed or not (an edit refused later)."""
        self._shown.pop(id(handle), None)

    def _changed(self, handle: object, value: object) -> bool:
        """Whether the runtime's ``value`` is news for ``handle`` (recorded as shown if so)."""
        key = id(handle)
        if self._shown.get(key, _UNSEEN) == value or self.recent(handle):
            return False
        self._shown[key] = value
        return True

    def follow(self, handle: viser.GuiInputHandle, value: object) -> None:
        """Write ``value``, the runtime's, into ``handle`` if it changed since last shown."""
        if self._changed(handle, value) and handle.value != value:
            handle.value = value

    def follow_slider(self, slider: viser.GuiSliderHandle, target: float) -> None:
        """:meth:`follow` for a slider: ``target`` as the slider can show it (on its step)."""
        target = _on_step(target, slider.min, slider.max, slider.step)
        if self._changed(slider, target) and abs(slider.value - target) > 0.5 * slider.step:
            slider.value = target


class Viewer:
    """viser server showing a runtime's plant in 3D, with its controls and live plots.

    Args:
        runtime: the runtime to show and command.
        host: interface viser listens on.
        port: port viser tries first (it takes the next free one if busy; see
            :attr:`port`). 0 picks any free port.
        scene_rate_hz: most 3D updates per second (<= 30).
        gui_rate_hz: plot, status and slider refreshes per second.
        token: the operator token (:mod:`console.access`) when no ``policy`` is given: each
            client enters it in a field of its own; until then its GUI is view-only
            (:meth:`_guard`). None: no token.
        presets: where the "Presets" folder saves and loads (default ``recordings/presets``).
        policy: the console's access policy (``softarm serve``'s, with the REST API's port);
            viser's own port is added once it listens. Default: loopback names only and
            ``token``. Every handshake and client message passes it (:mod:`console.viser_guard`).
    """

    def __init__(
        self,
        runtime: Runtime,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        scene_rate_hz: float = 30.0,
        gui_rate_hz: float = 10.0,
        token: str | None = None,
        presets: PresetStore | None = None,
        policy: AccessPolicy | None = None,
    ) -> None:
        self._runtime = runtime
        self._policy = policy if policy is not None else AccessPolicy.for_serve(host, token)
        self._access = ClientTokens(self._policy.token)  # which clients may change the plant (all, without a token)
        self._screen: ViserGuard | None = None
        self._presets = presets if presets is not None else PresetStore()
        self._preset_dropdown: viser.GuiDropdownHandle[str] | None = None
        self._last_presets_s = 0.0
        self._host = host
        self._requested_port = port
        self._scene_period_s = 1.0 / min(scene_rate_hz, 30.0)
        self._gui_period_s = 1.0 / gui_rate_hz
        self._server: viser.ViserServer | None = None
        self._view: _PlantView | None = None
        self._plant_dropdown: viser.GuiDropdownHandle[str] | None = None
        self._controller_dropdown: viser.GuiDropdownHandle[str] | None = None
        self._status: viser.GuiMarkdownHandle | None = None
        self._controller_status: viser.GuiMarkdownHandle | None = None
        self._estop_button: viser.GuiButtonHandle | None = None
        self._pause_button: viser.GuiButtonHandle | None = None
        self._resume_button: viser.GuiButtonHandle | None = None
        self._clear_estop_button: viser.GuiButtonHandle | None = None
        self._urdf_cache: dict[Path, yourdfpy.URDF] = {}  # Baxter's meshes take seconds to load
        self._command_lock = threading.Lock()  # slider callbacks' read-modify-write of u
        self._gains_lock = threading.Lock()  # gain slider callbacks' read-modify-write of the weights
        self._adaptive_lock = threading.Lock()  # adaptive slider edits waiting to be applied
        self._follower = _InputFollower()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start the viser server, build the GUI and start the update thread."""
        if self._server is not None:
            return
        server = viser.ViserServer(
            host=self._host, port=self._requested_port, label="softarm", verbose=False
        )
        self._policy = self._policy.serving(server.get_port())
        self._screen = ViserGuard(server, self._policy, self._access)  # before any input exists
        self._server = server
        server.scene.set_up_direction("+z")
        self._build_static_gui(server)
        self._build_presets(server)
        if self._access.required:
            server.on_client_connect(self._add_token_input)
        self._build_plant_view(self._runtime.snapshot())
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run, name="softarm-viewer", daemon=True)
        self._thread.start()
        logger.info("viser listening on %s", self.url)

    def stop(self) -> None:
        """Stop the update thread and the viser server (idempotent)."""
        self._stop_event.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        server, self._server = self._server, None
        if server is not None:
            server.stop()
            logger.info("viser stopped")
        if self._screen is not None:
            self._screen.close()

    @property
    def port(self) -> int:
        """The port viser actually listens on."""
        if self._server is None:
            raise RuntimeError("the viewer is not started")
        return self._server.get_port()

    @property
    def url(self) -> str:
        """``http://host:port`` of the viser page."""
        return f"http://{self._host}:{self.port}"

    @property
    def policy(self) -> AccessPolicy:
        """The access policy both servers share (with viser's port once started)."""
        return self._policy

    # ------------------------------------------------------------------ GUI

    def _build_static_gui(self, server: viser.ViserServer) -> None:
        """The parts of the GUI that survive a plant switch: the e-stop, plant and controller."""
        # The emergency stop, at the top of the panel: latched until "Clear e-stop".
        estop = self._estop_button = server.gui.add_button(
            "EMERGENCY STOP", color="red", icon=viser.Icon.ALERT_OCTAGON, order=-2,
            hint="vent every chamber to 0 kPa (Baxter: hold position) within one control period; latches",
        )
        clear = self._clear_estop_button = server.gui.add_button(
            "Clear e-stop", icon=viser.Icon.LOCK_OPEN, order=-1, disabled=True,
            hint="release the e-stop: the controller restarts from the held input; restart the goal yourself",
        )
        with server.gui.add_folder("Plant", order=0):
            self._plant_dropdown = server.gui.add_dropdown(
                "Plant", self._runtime.plant_names, initial_value=self._runtime.plant
            )
            self._status = server.gui.add_markdown("starting...")
            pause = self._pause_button = server.gui.add_button(
                "Pause", icon=viser.Icon.PLAYER_PAUSE,
                hint="freeze the simulation: physics, controller and goal script stand still",
            )
            resume = self._resume_button = server.gui.add_button(
                "Run", icon=viser.Icon.PLAYER_PLAY, visible=False, hint="run the simulation from where it stands",
            )
            reset = server.gui.add_button("Reset plant", icon=viser.Icon.REFRESH)
        with server.gui.add_folder("Controller", order=1):
            self._controller_dropdown = server.gui.add_dropdown(
                "Controller",
                self._runtime.controller_names,
                initial_value=self._runtime.controller,
                hint="open-loop: the Command sliders; otherwise the controller follows the Goal",
            )
            self._follower.shown(self._controller_dropdown, self._runtime.controller)
            self._controller_status = server.gui.add_markdown("starting...")

        @self._plant_dropdown.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is None or not self._guard(event, lambda: self._runtime.plant):
                return  # set by the viewer itself after a switch, or a view-only client
            name = event.target.value
            if name == self._runtime.plant:
                return
            try:
                self._runtime.switch_plant(name)
            except ValueError as err:
                self._notify(event, "Plant not switched", str(err))

        @self._controller_dropdown.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is None or not self._guard(event, lambda: self._runtime.controller):
                return  # following the runtime, or a view-only client
            self._follower.touch(event.target)
            name = event.target.value
            if name == self._runtime.controller:
                return
            try:
                self._runtime.set_controller(name)
            except ValueError as err:
                self._notify(event, "Controller not switched", str(err))
                self._follower.show(event.target, self._runtime.controller)

        @reset.on_click
        def _(event: viser.GuiEvent) -> None:
            if self._guard(event):
                self._runtime.reset()

        @pause.on_click
        def _(event: viser.GuiEvent) -> None:
            if not self._guard(event):
                return
            try:
                self._runtime.pause()
            except RuntimeError as err:  # the e-stop is engaged
                self._notify(event, "Not paused", str(err))

        @resume.on_click
        def _(event: viser.GuiEvent) -> None:
            if self._guard(event):
                self._runtime.resume()

        # Engaged the moment the press arrives, on viser's event loop (console.viser_guard), by
        # every client: stopping is never locked (console.access.OPEN_WRITES); clearing needs the token.
        assert self._screen is not None
        self._screen.open_input(estop)
        self._screen.on_press(estop, lambda: self._runtime.request_estop("viser"))

        @estop.on_click
        def _(_event: viser.GuiEvent) -> None:
            clear.disabled = False

        @clear.on_click
        def _(event: viser.GuiEvent) -> None:
            if not self._guard(event):  # engaging needs no token (console.access.OPEN_WRITES); clearing does
                return
            try:
                self._runtime.clear_estop()
            except RuntimeError as err:
                self._notify(event, "E-stop not cleared", str(err))
                return
            clear.disabled = True

    def _build_plant_view(self, snap: Snapshot) -> None:
        """Load the URDF and build the goal, gains, command and plot folders of one plant."""
        server = self._server
        assert server is not None
        info = snap.info
        t0 = time.perf_counter()
        urdf_model = self._urdf_cache.get(info.urdf_path)
        if urdf_model is None:
            urdf_model = self._urdf_cache[info.urdf_path] = load_urdf(info.urdf_path)
        scene = ArmScene(server, urdf_model, info)
        if scene.missing_joints:
            logger.warning("joints %s of %s are not in its URDF; not shown", scene.missing_joints, info.name)
        self._aim_camera(server, urdf_model, info.name)

        view = _PlantView(
            serial=snap.plant_serial, info=info, scene=scene
        )
        with self._folder(view, "Goal", 2):
            view.goal = self._add_goal_inputs(view)
        with self._folder(view, "Gains", 3):
            view.gain_sliders = self._add_gain_sliders(view)
        try:
            links, layout = self._runtime.adaptive_links(), self._runtime.adaptive_layout()
        except AdaptiveInactiveError:  # a controller factory without adaptive controllers (tests)
            links, layout = (), ()
        if layout:
            with self._folder(view, "Adaptation", 3.5, expand=False):
                view.adaptation = self._add_adaptation(view, links, layout)
        with self._folder(view, f"Command: {info.name}", 4):
            view.sliders = self._add_input_sliders(snap)
            payload = server.gui.add_button_group(
                "Payload (lb)", PAYLOAD_BUTTONS_LB,
                hint=f"attach a payload mid-run (0 removes it); at most {info.max_payload_kg / plant.LB_KG:.2f} lb",
            )
        with self._folder(view, "Plots", 5):
            self._add_plots(view, snap)

        @payload.on_click
        def _(event: viser.GuiEvent) -> None:
            if self._runtime.snapshot().plant_serial != view.serial or not self._guard(event):
                return
            try:
                self._runtime.set_payload_lb(float(event.target.value))
            except ValueError as err:
                self._notify(event, "Payload refused", str(err))

        self._view = view
        self._update_scene(snap, force=True)
        logger.info("viewer shows %s (%.2f s to load)", info.name, time.perf_counter() - t0)

    def _folder(self, view: _PlantView, label: str, order: float, *, expand: bool = True) -> viser.GuiFolderHandle:
        """A folder of the plant view (removed with it on a plant switch)."""
        assert self._server is not None
        folder = self._server.gui.add_folder(label, order=order, expand_by_default=expand)
        view.folders.append(folder)
        return folder

    # -- goal ------------------------------------------------------------------

    def _add_goal_inputs(self, view: _PlantView) -> _GoalWidgets:
        """Kind, amplitude, hold or period, joint checkboxes, Start/Stop and the goal's status."""
        server = self._server
        assert server is not None
        info = view.info
        kind = server.gui.add_dropdown(
            "Kind", ("steps", "sine", "script"), initial_value="steps",
            hint="script: a goal script typed or built here (poses, grasp and release; see the README)",
        )
        lo, hi, step, initial = _GOAL_AMPLITUDE_DEG
        amplitude = server.gui.add_slider(
            "Amplitude (deg)", min=lo, max=hi, step=step, initial_value=initial,
            hint="step size or sine amplitude; negative moves the other way",
        )
        lo, hi, step, initial = _GOAL_HOLD_S
        hold = server.gui.add_slider("Hold (s)", min=lo, max=hi, step=step, initial_value=initial,
                                     hint="steps: each goal is held this long, then the next")
        lo, hi, step, initial = _GOAL_PERIOD_S
        period = server.gui.add_slider("Period (s)", min=lo, max=hi, step=step, initial_value=initial,
                                       hint="sine: period", visible=False)
        joints = [
            server.gui.add_checkbox(f"J{j + 1} {name}", initial_value=True, hint=f"move {name}")
            for j, name in enumerate(info.joint_names)
        ]
        demos = demo_scripts(info.name)
        demo = demos.get("pick-and-place")
        script = server.gui.add_text(
            "Script", demo.text if demo is not None else "", multiline=True, visible=False,
            hint="step t=.. q=.. deg / grasp t=.. payload=3lb / release t=.. / end t=..",
        )
        loop = server.gui.add_checkbox("Loop", initial_value=True, visible=False, hint="start over at the end")
        add_pose = server.gui.add_button(
            "Add this pose", icon=viser.Icon.PLUS, visible=False,
            hint="append the arm's current pose as the next step, held for Hold (s)",
        )
        script_buttons = [add_pose]
        if demo is not None:
            run_demo = server.gui.add_button(
                "Run pick-and-place demo", icon=viser.Icon.ROBOT, visible=False,
                hint=f"load the shipped script, switch to {demo.controller} and run it in a loop",
            )
            script_buttons.append(run_demo)

            @run_demo.on_click
            def _(event: viser.GuiEvent) -> None:
                if self._runtime.snapshot().plant_serial != view.serial or not self._guard(event):
                    return
                script.value = demo.text
                loop.value = True
                try:
                    if self._runtime.estop_status().engaged:
                        raise ValueError("the emergency stop is engaged; clear it first")
                    if demo.controller is not None and demo.controller in self._runtime.controller_names:
                        self._runtime.set_controller(demo.controller)
                    self._runtime.start_goal("text", parse_goal_text(demo.text, info), repeat=True)
                except (ValueError, RuntimeError) as err:
                    self._notify(event, "Demo not started", str(err))

        start = server.gui.add_button("Start", icon=viser.Icon.PLAYER_PLAY)
        stop = server.gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP)
        status = server.gui.add_markdown("holding")
        widgets = _GoalWidgets(kind, amplitude, hold, period, joints, status, script, loop, script_buttons)

        @add_pose.on_click
        def _(event: viser.GuiEvent) -> None:
            snap = self._runtime.snapshot()
            if snap.plant_serial != view.serial or not self._guard(event):
                return
            try:
                script.value = append_pose(script.value, snap.measurement.q_rad, hold.value)
            except ValueError as err:
                self._notify(event, "Pose not added", str(err))

        @start.on_click
        def _(event: viser.GuiEvent) -> None:
            if self._guard(event):
                self._start_goal(event, view.serial, widgets)

        @stop.on_click
        def _(event: viser.GuiEvent) -> None:
            if self._runtime.snapshot().plant_serial == view.serial and self._guard(event):
                self._runtime.stop_goal()

        return widgets

    def _start_goal(self, event: viser.GuiEvent, serial: int, widgets: _GoalWidgets) -> None:
        snap = self._runtime.snapshot()
        if snap.plant_serial != serial:  # a folder of a plant that is gone
            return
        joints = tuple(j for j, box in enumerate(widgets.joints) if box.value)
        try:
            if not joints and widgets.kind.value != "script":
                raise ValueError("tick at least one joint")
            if widgets.kind.value == "script":
                script = parse_goal_text(widgets.script.value, snap.info)
                self._runtime.start_goal("text", script, repeat=widgets.loop.value)
            elif widgets.kind.value == "sine":
                script = build_sine(snap.info, widgets.amplitude_deg.value, widgets.period_s.value, joints)
                self._runtime.start_goal("sine", script, repeat=True)
            else:
                script = build_steps(snap.info, widgets.amplitude_deg.value, widgets.hold_s.value, joints)
                self._runtime.start_goal("steps", script, repeat=True)
        except ValueError as err:
            self._notify(event, "Goal not started", str(err))

    # -- gains -----------------------------------------------------------------

    def _add_gain_sliders(self, view: _PlantView) -> dict[tuple[str, int], viser.GuiSliderHandle]:
        """One folder per joint with one slider per gain of the plant's weights schema."""
        server = self._server
        assert server is not None
        info = view.info
        fields = self._runtime.gain_fields()
        weights = self._runtime.weights
        sliders: dict[tuple[str, int], viser.GuiSliderHandle] = {}
        for j, name in enumerate(info.joint_names):
            with server.gui.add_folder(f"J{j + 1} {name}", expand_by_default=j == 0):
                for f in fields:
                    value = _on_step(float(getattr(weights, f.name)[j]), f.slider_min, f.slider_max, f.slider_step)
                    slider = server.gui.add_slider(
                        f.name, min=f.slider_min, max=f.slider_max, step=f.slider_step, initial_value=value,
                        hint=f.description,
                    )
                    self._follower.shown(slider, value)
                    slider.on_update(self._gain_callback(view, f, j))
                    sliders[(f.name, j)] = slider
        return sliders

    def _gain_callback(self, view: _PlantView, gain: GainField, joint: int) -> Callable[[viser.GuiEvent], None]:
        """A callback that queues one joint's value of one gain in ``view``; :meth:`_apply_gain_edits`
        applies it once the slider has been let go (validated by the schema then).

        It queues into the view it was made for, not ``self._view``: that is set only once the
        whole view is built, and an edit made while the later folders were still being added was
        dropped (the operator's slider moved, the gain did not)."""

        def on_update(event: viser.GuiEvent) -> None:
            if event.client is None:  # moved by the viewer to follow the runtime
                return
            if not self._guard(event, lambda: getattr(self._runtime.weights, gain.name)[joint]):
                return
            self._follower.touch(event.target)
            with self._gains_lock:
                view.pending_gains[(gain.name, joint)] = (float(event.target.value), time.monotonic())

        return on_update

    def _apply_gain_edits(self, view: _PlantView) -> None:
        """Apply the weight sliders that have been let go (none moved for ``_RELEASE_S``), in one patch:
        a drag is one change of the controller (and one marker in the plots), not dozens."""
        edits = _take_released(view.pending_gains, self._gains_lock)
        if edits is None:
            return
        if self._runtime.snapshot().plant_serial != view.serial:  # sliders of a plant that is gone
            return
        weights = self._runtime.weights
        patch: dict[str, list[float]] = {}
        for (name, joint), (value, _when) in edits.items():
            values = patch.setdefault(name, list(getattr(weights, name)))
            values[joint] = value
        try:
            self._runtime.patch_weights(patch)
        except ValueError as err:
            logger.warning("gains refused: %s", err)
            for key in edits:
                self._follower.resync(view.gain_sliders[key])
            for client in self._clients():
                client.add_notification("Gain refused", str(err), auto_close_seconds=5.0, color="red")

    # -- adaptation --------------------------------------------------------------

    def _add_adaptation(
        self, view: _PlantView, links: tuple[str, ...], layout: tuple[tuple[str, ...], ...]
    ) -> _AdaptationWidgets:
        """Law, status, theta save / load / reset, gains per link and theta plots."""
        server = self._server
        assert server is not None
        runtime = self._runtime
        law = server.gui.add_dropdown(
            "Adaptive law", ADAPTIVE_LAWS, initial_value=runtime.law or "none",
            hint="switched live on the running adaptive controller; theta is kept",
        )
        self._follower.shown(law, runtime.law or "none")
        status = server.gui.add_markdown("starting...")
        name = server.gui.add_text("Theta file name", "", hint="optional; empty: the time now")
        save = server.gui.add_button("Save theta", icon=viser.Icon.DEVICE_FLOPPY)
        names = self._theta_file_names()
        files = server.gui.add_dropdown("Saved theta", names, initial_value=names[0],
                                        hint=f"files in {runtime.theta_dir}")
        load = server.gui.add_button("Load theta", icon=viser.Icon.UPLOAD)
        reset = server.gui.add_button("Reset theta", icon=viser.Icon.REFRESH, color="red")
        widgets = _AdaptationWidgets(links=links, layout=layout, law=law, status=status, files=files)
        gains = runtime.adaptive_gains
        fields = {f.name: f for f in adaptive_gain_fields()}
        for i, (joint, elements) in enumerate(zip(links, layout)):
            with server.gui.add_folder(f"L{i + 1} {joint}", expand_by_default=False):
                self._add_adaptive_slider(view, widgets, fields["alpha_ref"], "alpha_ref (1/s)", (i, -1),
                                          gains.alpha_ref[i])
                for j, element in enumerate(elements):
                    self._add_adaptive_slider(view, widgets, fields["gamma"], f"gamma {element}", (i, j),
                                              gains.gamma[i][j])
                for j, element in enumerate(elements):
                    self._add_adaptive_slider(view, widgets, fields["sigma"], f"sigma {element}", (i, j),
                                              gains.sigma[i][j])
        with server.gui.add_folder("Deadband and composite law", expand_by_default=False):
            for f in fields.values():
                if f.shape == "scalar":
                    self._add_adaptive_slider(view, widgets, f, f.name, (-1, -1), float(getattr(gains, f.name)))
        with server.gui.add_folder("theta plots", expand_by_default=False):
            widgets.plot_layout = self._runtime.adaptive_parameter_layout()
            widgets.plots = self._add_theta_plots(links, widgets.plot_layout)

        @law.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is None or not self._guard(event, lambda: self._runtime.law or "none"):
                return  # following the runtime, or a view-only client
            self._follower.touch(event.target)
            if self._runtime.snapshot().plant_serial != view.serial or event.target.value == self._runtime.law:
                return
            try:
                self._runtime.set_law(event.target.value)
            except (ValueError, AdaptiveInactiveError) as err:
                self._notify(event, "Law not switched", str(err))
                self._follower.show(event.target, self._runtime.law or "none")  # show what runs

        @save.on_click
        def _(event: viser.GuiEvent) -> None:
            if self._runtime.snapshot().plant_serial != view.serial or not self._guard(event):
                return
            try:
                saved = self._runtime.save_theta(name.value.strip() or None)
            except (ValueError, OSError, RuntimeError) as err:
                self._notify(event, "theta not saved", str(err))
                return
            widgets.last_files_s = 0.0  # list the files again at the next refresh
            self._inform(event, "theta saved", f"{saved.name}.json in {self._runtime.theta_dir}")

        @load.on_click
        def _(event: viser.GuiEvent) -> None:
            if self._runtime.snapshot().plant_serial != view.serial or files.value == _NO_THETA_FILE:
                return
            if not self._guard(event):
                return
            try:
                self._runtime.load_theta(files.value)
            except (ValueError, LookupError, RuntimeError) as err:
                self._notify(event, "theta not loaded", str(err))
                return
            self._inform(event, "theta loaded", files.value)

        @reset.on_click
        def _(event: viser.GuiEvent) -> None:
            if self._runtime.snapshot().plant_serial != view.serial or not self._guard(event):
                return
            try:
                self._runtime.reset_theta()
            except RuntimeError as err:
                self._notify(event, "theta not reset", str(err))

        return widgets

    def _add_adaptive_slider(
        self, view: _PlantView, widgets: _AdaptationWidgets, gain: AdaptiveGainField, label: str,
        where: tuple[int, int], value: float,
    ) -> None:
        """A slider of one adaptive gain (a link's, a link element's or a scalar); the range
        is the schema's, widened to twice the value when the value lies beyond it."""
        server = self._server
        assert server is not None
        lo, hi, step = gain.slider_min, gain.slider_max, gain.slider_step
        if value > hi:
            hi = float(10 ** math.ceil(math.log10(2.0 * value)))
        value = _on_step(value, lo, hi, step)
        slider = server.gui.add_slider(label, min=lo, max=hi, step=step, initial_value=value, hint=gain.description)
        self._follower.shown(slider, value)
        key = (gain.name, *where)
        widgets.sliders[key] = slider

        @slider.on_update
        def _(event: viser.GuiEvent) -> None:
            if event.client is None:  # moved by the viewer to follow the runtime
                return
            if not self._guard(event, lambda: _adaptive_gain_value(self._runtime.adaptive_gains, key)):
                return
            self._follower.touch(event.target)
            with self._adaptive_lock:
                widgets.pending[key] = (float(event.target.value), time.monotonic())

    def _apply_adaptive_edits(self, view: _PlantView, widgets: _AdaptationWidgets) -> None:
        """Apply the adaptive sliders that have been let go (none moved for ``_RELEASE_S``), in one patch."""
        edits = _take_released(widgets.pending, self._adaptive_lock)
        if edits is None:
            return
        if self._runtime.snapshot().plant_serial != view.serial:  # sliders of a plant that is gone
            return
        gains = self._runtime.adaptive_gains
        if list(gains.shape()) != [len(link) for link in widgets.layout]:
            return
        patch: dict[str, object] = {}
        for (name, i, j), (value, _when) in edits.items():
            if name == "alpha_ref":
                current = patch.setdefault(name, list(gains.alpha_ref))
                current[i] = value  # type: ignore[index]
            elif name in ("gamma", "sigma"):
                current = patch.setdefault(name, [list(link) for link in getattr(gains, name)])
                current[i][j] = value  # type: ignore[index]
            else:
                patch[name] = value
        try:
            self._runtime.patch_adaptive_gains(patch)
        except ValueError as err:
            logger.warning("adaptive gains refused: %s", err)
            for key in edits:
                self._follower.resync(widgets.sliders[key])
            for client in self._clients():
                client.add_notification("Adaptive gain refused", str(err), auto_close_seconds=5.0, color="red")

    def _theta_file_names(self) -> tuple[str, ...]:
        """The saved theta files of the running plant first, then the others'."""
        files = self._runtime.theta_files()
        plant_name = self._runtime.plant
        names = [f.name for f in files if f.plant == plant_name] + [f.name for f in files if f.plant != plant_name]
        return tuple(names) or (_NO_THETA_FILE,)

    def _add_theta_plots(
        self, links: tuple[str, ...], layout: tuple[tuple[str, ...], ...]
    ) -> list[viser.GuiUplotHandle]:
        """One plot per adapted link: theta of each regressor element over the last minute."""
        server = self._server
        assert server is not None
        history = self._runtime.theta_history()
        plots = []
        start = 0
        for i, (joint, elements) in enumerate(zip(links, layout)):
            colors = live_plots.PLOT_COLORS
            series = [viser.uplot.Series(label="t (s)")]
            for j, element in enumerate(elements):
                series.append(viser.uplot.Series(label=element, stroke=colors[j % len(colors)], width=1.5,
                                                 dash=None if j < len(colors) else live_plots.GOAL_DASH))
            plots.append(live_plots.chart(
                server.gui, self._theta_data(history, start, len(elements)), tuple(series),
                f"theta, link {i + 1} {joint}", 1.6,
            ))
            start += len(elements)
        return plots

    @staticmethod
    def _theta_data(history: ThetaHistory, start: int, size: int) -> tuple[np.ndarray, ...]:
        """t, then theta of ``size`` elements from flat index ``start`` (zeros before any sample)."""
        if len(history.t_s) == 0 or history.theta.shape[1] < start + size:
            return (np.array([0.0, 1e-3]), *([np.zeros(2)] * size))
        t_s, theta = history.t_s, history.theta
        if len(t_s) < 2:  # uPlot wants at least two points
            t_s, theta = np.array([t_s[0], t_s[0] + 1e-3]), np.repeat(theta, 2, axis=0)
        return (t_s, *(theta[:, start + j] for j in range(size)))

    def _update_adaptation(self, view: _PlantView, widgets: _AdaptationWidgets, snap: Snapshot) -> None:
        """Status, law, files, sliders (following gains set elsewhere) and theta plots."""
        self._apply_adaptive_edits(view, widgets)
        mode, law = self._runtime.controller, self._runtime.law
        status = _adaptation_status(snap, mode, law)
        if status != widgets.last_status:
            widgets.status.content = status
            widgets.last_status = status
        self._follower.follow(widgets.law, law or "none")
        now = time.monotonic()
        if now - widgets.last_files_s > _THETA_FILES_PERIOD_S:
            widgets.last_files_s = now
            names = self._theta_file_names()
            if tuple(widgets.files.options) != names:
                widgets.files.options = names
        gains = self._runtime.adaptive_gains
        if list(gains.shape()) != [len(link) for link in widgets.layout]:
            return  # the plant was switched since the snapshot: the next refresh rebuilds the folder
        with self._adaptive_lock:
            pending = set(widgets.pending)
        for key, slider in widgets.sliders.items():
            if key in pending:
                continue
            name, i, j = key
            value = getattr(gains, name)
            if name == "alpha_ref":
                value = value[i]
            elif name in ("gamma", "sigma"):
                value = value[i][j]
            self._follower.follow_slider(slider, float(value))
        if widgets.plots and now - widgets.last_plot_s > _THETA_PLOT_PERIOD_S:
            widgets.last_plot_s = now
            history = self._runtime.theta_history()
            latest = float(history.t_s[-1]) if len(history.t_s) else -1.0
            if latest != widgets.last_theta_t_s:
                widgets.last_theta_t_s = latest
                start = 0
                for plot, elements in zip(widgets.plots, widgets.plot_layout):
                    plot.data = self._theta_data(history, start, len(elements))
                    start += len(elements)

    # -- command -----------------------------------------------------------------

    def _add_input_sliders(self, snap: Snapshot) -> list[viser.GuiSliderHandle]:
        """One slider per input, grouped by joint; returned in the order of ``u``.

        Pneumatic plants get chamber pressures in kPa ("J2 p+ (kPa)"), Baxter
        gets q_des in degrees; ranges are ``info.u_min .. info.u_max`` and each
        starts at the plant's current input (its ``rest_input()`` after a build).
        They command the plant in open loop only (disabled otherwise).
        """
        server = self._server
        assert server is not None
        info = snap.info
        pressure = info.input_kind == InputKind.PRESSURE
        scale = 1.0 if pressure else 180.0 / math.pi
        labels = [_input_label(info, i) for i in range(info.n_inputs)]
        display_order = sorted(range(info.n_inputs), key=lambda i: _input_sort_key(info, i))
        closed = self._runtime.controller != OPEN_LOOP
        sliders: dict[int, viser.GuiSliderHandle] = {}
        for i in display_order:
            # Ends rounded inwards to 0.1 so the marks read well (a limit within
            # 1e-4 of a round value snaps to it; the callback clips to the limit).
            lo = math.ceil(float(info.u_min[i]) * scale * 10.0 - 1e-3) / 10.0
            hi = math.floor(float(info.u_max[i]) * scale * 10.0 + 1e-3) / 10.0
            value = _on_step(float(snap.u[i]) * scale, lo, hi, 0.5)
            slider = server.gui.add_slider(
                labels[i], min=lo, max=hi, step=0.5, initial_value=value,
                hint=f"open-loop input {info.input_names[i]}, {lo:g} .. {hi:g}", disabled=closed,
            )
            self._follower.shown(slider, value)
            slider.on_update(self._slider_callback(snap.plant_serial, i, scale))
            sliders[i] = slider
        return [sliders[i] for i in range(info.n_inputs)]

    def _slider_callback(self, serial: int, index: int, scale: float) -> Callable[[viser.GuiEvent], None]:
        """A callback that writes element ``index`` of the command (other elements kept)."""

        def on_update(event: viser.GuiEvent) -> None:
            if event.client is None:  # moved by the viewer to follow the runtime
                return
            if not self._guard(event, lambda: self._runtime.snapshot().u[index] * scale):
                return
            self._follower.touch(event.target)
            # viser runs callbacks in a thread pool: serialize the read-modify-write
            # so two sliders moved together do not undo each other.
            with self._command_lock:
                snap = self._runtime.snapshot()
                if snap.plant_serial != serial:  # a slider of a plant that is gone
                    return
                lo, hi = snap.info.u_min[index], snap.info.u_max[index]
                u = snap.u
                u[index] = float(np.clip(event.target.value / scale, lo, hi))
                try:
                    self._runtime.set_command(u)
                except (ValueError, ControllerActiveError) as err:
                    self._notify(event, "Command refused", str(err))
                    self._follower.resync(event.target)

        return on_update

    # -- plots -------------------------------------------------------------------

    def _add_plots(self, view: _PlantView, snap: Snapshot) -> None:
        """The live charts of :mod:`console.live_plots`: angles (with gain-change markers),
        pressures and commands, and the controller's step time."""
        server = self._server
        assert server is not None
        info = snap.info
        history = self._runtime.history()
        view.plot = live_plots.chart(
            server.gui, live_plots.angle_data(history), live_plots.angle_series(info.n_joints),
            "Joint angles q, goals and q_ref (deg; q_ref = goal without adaptation; dots: gain changes)", 1.4,
            live_plots.angle_scales(),
        )
        pneumatic = info.input_kind == InputKind.PRESSURE
        view.pressure_plot = live_plots.chart(
            server.gui, live_plots.pressure_data(history, info), live_plots.pressure_series(info),
            "Chamber pressures (solid) and commands (dashed), kPa" if pneumatic else "Commanded q_des (deg)", 1.8,
        )
        scales, axes = live_plots.step_axes()
        view.step_plot = live_plots.chart(
            server.gui, live_plots.step_data(history, snap.control.rate_hz), live_plots.step_series(),
            "Controller step time (us, longest per 10 ms) and control rate (Hz)", 2.2, scales, axes,
        )

    def _remove_plant_view(self) -> None:
        view, self._view = self._view, None
        if view is None:
            return
        for folder in view.folders:
            folder.remove()
        view.scene.remove()

    @staticmethod
    def _aim_camera(server: viser.ViserServer, urdf_model: yourdfpy.URDF, name: str) -> None:
        """Lay a floor grid under the robot and point the camera at it from the front-right."""
        try:
            lo, hi = np.asarray(urdf_model.scene.bounds, dtype=float)
        except (AttributeError, TypeError, ValueError):
            return
        center = (lo + hi) / 2.0
        extent = float(max(np.linalg.norm(hi - lo), 0.3))
        server.scene.add_grid(
            "/grid",
            width=2.0 * extent,
            height=2.0 * extent,
            cell_size=0.1,
            section_size=0.5,
            position=(float(center[0]), float(center[1]), float(lo[2])),
        )
        direction = np.asarray(_CAMERA_DIRECTIONS.get(name, (1.1, -1.1, 0.6)), dtype=float)
        position = center + extent * direction
        server.initial_camera.look_at = tuple(center)
        server.initial_camera.position = tuple(position)
        for client in server.get_clients().values():
            client.camera.look_at = tuple(center)
            client.camera.position = tuple(position)

    # -- access and presets -----------------------------------------------------

    def _guard(self, event: viser.GuiEvent, revert: Callable[[], object] | None = None) -> bool:
        """Whether ``event``'s client may change the plant: it has entered the operator token
        (or none is needed). If not, the widget is put back to ``revert()`` (the runtime's
        value, a slider's rounded to its step; setting it runs the callbacks without a
        client, which ignore it) and the client is told it is view-only. Every callback that
        changes state calls this first; engaging the e-stop is the one that does not."""
        if self._access.allowed(event.client_id):
            return True
        if revert is not None:
            target = event.target
            value = revert()
            if isinstance(target, viser.GuiSliderHandle):
                value = _on_step(float(value), target.min, target.max, target.step)
            self._follower.show(target, value)
        logger.info("view-only client %s: change refused", event.client_id)
        if event.client is not None:
            event.client.add_notification(
                "View-only", f"{VIEW_ONLY_MESSAGE} (field at the top of the panel) to change the plant",
                auto_close_seconds=5.0, color="yellow",
            )
        return False

    def _add_token_input(self, client: viser.ClientHandle) -> None:
        """An operator token field and status in ``client``'s own panel (the other clients see
        neither what it types nor whether it may change things)."""
        text = client.gui.add_text("Operator token", "", order=-3,
                                   hint="the token softarm serve was started with; without it this tab is view-only")
        if self._screen is not None:
            self._screen.open_input(text)  # the one input a view-only tab may use
        operator = self._access.allowed(client.client_id)  # its handshake carried the token
        status = client.gui.add_markdown(
            "**operator** · this tab may change the plant" if operator else f"**view-only** · {VIEW_ONLY_MESSAGE}",
            order=-2.5)

        @text.on_update
        def _(event: viser.GuiEvent) -> None:
            ok = self._access.enter(client.client_id, event.target.value)
            status.content = "**operator** · this tab may change the plant" if ok else (
                f"**view-only** · {VIEW_ONLY_MESSAGE}" if not event.target.value.strip()
                else "**view-only** · that is not the operator token")

    def _preset_names(self) -> tuple[str, ...]:
        """The saved presets of the running plant first, then the others'."""
        rows = self._presets.list()
        plant_name = self._runtime.plant
        names = [r["name"] for r in rows if r["plant"] == plant_name] + [
            r["name"] for r in rows if r["plant"] != plant_name]
        return tuple(names) or (_NO_PRESET,)

    def _refresh_presets(self, *, now: bool = False) -> None:
        """List the saved presets again (every ``_PRESETS_PERIOD_S``, or ``now``)."""
        dropdown = self._preset_dropdown
        t = time.monotonic()
        if dropdown is None or (not now and t - self._last_presets_s < _PRESETS_PERIOD_S):
            return
        self._last_presets_s = t
        names = self._preset_names()
        if tuple(dropdown.options) != names:
            dropdown.options = names

    def _build_presets(self, server: viser.ViserServer) -> None:
        """The "Presets" folder (folded): a name, the saved presets, Save / Load, and Reset to the
        default or the thesis's weights (:mod:`console.presets`: the mode, the MPC weights and,
        adaptive, the adaptive gains)."""
        with server.gui.add_folder("Presets", order=3.2, expand_by_default=False):
            name = server.gui.add_text("Preset name", "", hint="letters, digits, '.', '_', '-'; "
                                       f"saved as {self._presets.folder}/<name>.toml (replaced if it exists)")
            save = server.gui.add_button("Save preset", icon=viser.Icon.DEVICE_FLOPPY,
                                         hint="the mode, the weights and (adaptive) the law and gains running now")
            names = self._preset_names()
            dropdown = self._preset_dropdown = server.gui.add_dropdown(
                "Saved presets", names, initial_value=names[0], hint="this plant's first; another plant's is refused")
            load = server.gui.add_button("Load preset", icon=viser.Icon.UPLOAD)
            reset = server.gui.add_button("Reset gains to defaults", icon=viser.Icon.REFRESH,
                                          hint="the weights the console started with (tuned in simulation, the "
                                          "thesis's on a robot) and the default adaptive gains")
            thesis = server.gui.add_button("Thesis's gains", icon=viser.Icon.BOOK,
                                           hint="the thesis's weights (Table 3.1, Sec 3.4.2) and the default "
                                           "adaptive gains")

        @save.on_click
        def _(event: viser.GuiEvent) -> None:
            if not self._guard(event):
                return
            try:
                saved = save_preset(self._runtime, self._presets, name.value)
            except (ValueError, OSError) as err:
                self._notify(event, "Preset not saved", str(err))
                return
            self._refresh_presets(now=True)
            self._inform(event, "Preset saved", f"{saved.name}: {saved.plant}, {saved.controller}")

        @load.on_click
        def _(event: viser.GuiEvent) -> None:
            if dropdown.value == _NO_PRESET or not self._guard(event):
                return
            try:
                loaded = load_preset(self._runtime, self._presets, dropdown.value)
            except (ValueError, LookupError, OSError, RuntimeError) as err:
                self._notify(event, "Preset not loaded", str(err))
                return
            self._inform(event, "Preset loaded", f"{loaded.name}: {loaded.controller}")

        def reset_to(weight_set: str | None, what: str):
            def on_click(event: viser.GuiEvent) -> None:
                if not self._guard(event):
                    return
                try:
                    reset_gains(self._runtime, weight_set)
                except (ValueError, RuntimeError) as err:
                    self._notify(event, "Gains not reset", str(err))
                    return
                self._inform(event, "Gains reset", what)
            return on_click

        reset.on_click(reset_to(None, "the default weights and adaptive gains"))
        thesis.on_click(reset_to("thesis", "the thesis's weights and the default adaptive gains"))

    # ------------------------------------------------------------------ helpers

    @staticmethod
    def _notify(event: viser.GuiEvent, title: str, body: str) -> None:
        logger.warning("%s: %s", title, body)
        if event.client is not None:
            event.client.add_notification(title, body, auto_close_seconds=5.0, color="red")

    @staticmethod
    def _inform(event: viser.GuiEvent, title: str, body: str) -> None:
        logger.info("%s: %s", title, body)
        if event.client is not None:
            event.client.add_notification(title, body, auto_close_seconds=3.0, color="green")

    def _clients(self) -> list[viser.ClientHandle]:
        server = self._server
        return [] if server is None else list(server.get_clients().values())

    # ------------------------------------------------------------------ updates

    def _run(self) -> None:
        next_gui_s = 0.0
        while not self._stop_event.is_set():
            t_start = time.perf_counter()
            try:
                snap = self._runtime.snapshot()
                view = self._view
                if view is None or view.serial != snap.plant_serial:
                    self._switch_view(snap)
                else:
                    self._update_scene(snap)
                    if t_start >= next_gui_s:
                        next_gui_s = t_start + self._gui_period_s
                        self._update_gui(snap)
            except Exception:  # never let a GUI hiccup kill the view thread
                logger.exception("viewer update failed")
                self._stop_event.wait(1.0)
            self._stop_event.wait(max(0.0, self._scene_period_s - (time.perf_counter() - t_start)))

    def _switch_view(self, snap: Snapshot) -> None:
        self._remove_plant_view()
        if self._plant_dropdown is not None:
            self._plant_dropdown.value = snap.plant
        dropdown = self._controller_dropdown
        modes = tuple(self._runtime.controller_names)  # the Grub's estimators are the Grub's only
        if dropdown is not None and tuple(dropdown.options) != modes:
            dropdown.options = modes
            self._follower.show(dropdown, self._runtime.controller)
        self._build_plant_view(snap)

    def _update_scene(self, snap: Snapshot, *, force: bool = False) -> None:
        """Move the arm to the measured joint angles and the ghost to the goal; draw the payload and
        the end-effector trail (:class:`console.arm_scene.ArmScene`; unchanged parts are skipped)."""
        view = self._view
        if view is None or view.serial != snap.plant_serial:
            return
        view.scene.update(
            snap.measurement.q_rad, snap.q_goal_rad, snap.payload_kg, time.monotonic(), force=force
        )

    def _update_gui(self, snap: Snapshot) -> None:
        """Refresh plots, status lines and widget positions from the runtime."""
        view = self._view
        if view is None or view.serial != snap.plant_serial:
            return
        self._note_gain_changes(view, snap)
        if not view.rate_samples or snap.measurement.t_s > view.rate_samples[-1][0]:  # paused: t stands still
            view.rate_samples.append((snap.measurement.t_s, snap.control.control_rate_hz))
        history = self._runtime.history() if time.monotonic() >= view.next_plots_s else None
        if history is not None and history.q_rad.shape[1:] == (view.info.n_joints,):
            view.next_plots_s = time.monotonic() + _CHART_PERIOD_S
            if view.plot is not None:
                view.plot.data = live_plots.angle_data(history, view.gain_change_times_s)
            if view.pressure_plot is not None:
                view.pressure_plot.data = live_plots.pressure_data(history, view.info)
            if view.step_plot is not None:
                view.step_plot.data = live_plots.step_data(
                    history, snap.control.rate_hz, tuple(zip(*view.rate_samples)) or ((), ()))
        if self._status is not None:
            stats = snap.stats
            self._status.content = (
                ("**EMERGENCY STOP ENGAGED** (safe state held; clear to resume)  \n" if snap.estop else "")
                + ("**PAUSED** (sim time stands still; Run resumes)  \n" if snap.paused else "")
                + f"**{snap.plant}** · sim t = {snap.measurement.t_s:.1f} s  \n"
                f"loop {stats.loop_rate_hz:.0f} Hz · RTF {stats.real_time_factor:.2f} · "
                f"payload {snap.payload_kg / plant.LB_KG:.1f} lb ({snap.payload_kg:.2f} kg)"
            )
        if self._pause_button is not None and self._resume_button is not None:
            if self._pause_button.visible == snap.paused:
                self._pause_button.visible = not snap.paused
                self._resume_button.visible = snap.paused
        clear = self._clear_estop_button
        if clear is not None and clear.disabled == snap.estop:
            clear.disabled = not snap.estop
        mode = self._runtime.controller
        if self._controller_status is not None:
            self._controller_status.content = _controller_status(snap.control)
        dropdown = self._controller_dropdown
        if dropdown is not None:
            self._follower.follow(dropdown, mode)
        if view.goal is not None:
            self._update_goal_widgets(view, view.goal, snap.measurement.t_s)
        if view.adaptation is not None:
            self._update_adaptation(view, view.adaptation, snap)
        self._notify_faults(view, snap)
        self._sync_sliders(view, snap, closed=mode != OPEN_LOOP or snap.estop)
        self._apply_gain_edits(view)
        self._sync_gains(view)
        self._refresh_presets()

    def _notify_faults(self, view: _PlantView, snap: Snapshot) -> None:
        """Tell every client of new controller faults, solver failures (fallbacks to the previous
        plan), sensor or command faults of the plant and an engaged e-stop, as notifications; at
        most one of each kind per ``_NOTICE_PERIOD_S``, counting what happened meanwhile."""
        control = snap.control
        seen = (control.mode, control.faults, control.solver_failures, int(snap.estop))
        previous, view.seen_faults = view.seen_faults, seen
        notices: list[tuple[str, str, str]] = []
        if previous is not None and previous[0] == seen[0]:  # counters restart with a mode
            if seen[1] > previous[1]:
                notices.append(("fault", "Controller fault",
                                f"{seen[1] - previous[1]} new; last: {control.last_fault or '?'} (safe command written)"))
            if seen[2] > previous[2]:
                notices.append(("solver", "Solver failure",
                                f"{seen[2] - previous[2]} QP solve(s) fell back to the previous plan"))
        if previous is not None and seen[3] and not previous[3]:
            notices.append(("estop", "EMERGENCY STOP engaged", "the plant is held in its safe state until cleared"))
        plant_faults = [f.name for f in _NOTIFIED_PLANT_FAULTS if f in snap.faults]
        if plant_faults:
            notices.append(("plant", "Plant fault", ", ".join(str(name) for name in plant_faults)))
        now = time.monotonic()
        for kind, title, body in notices:
            if now < view.next_notice_s.get(kind, 0.0):
                continue
            view.next_notice_s[kind] = now + _NOTICE_PERIOD_S
            logger.warning("%s: %s", title, body)
            for client in self._clients():
                client.add_notification(title, body, auto_close_seconds=6.0, color="red")

    def _note_gain_changes(self, view: _PlantView, snap: Snapshot) -> None:
        """Remember the sim time at which the MPC weights or the adaptive gains changed (from any
        source: a slider let go, the REST API, a preset), for the angle chart's markers: the
        loop's own events say when it swapped them in (:mod:`console.loop.events`)."""
        t_s = snap.measurement.t_s
        if t_s < view.last_t_s:  # a reset: earlier markers belong to another run
            view.gain_change_times_s.clear()
            view.rate_samples.clear()
            view.scene.clear_trail()
        view.last_t_s = t_s
        if view.events_seen is not None:
            view.gain_change_times_s += [e.t_s for e in snap.events if e.seq > view.events_seen
                                         and e.kind in ("gains", "adaptive_gains")]
            del view.gain_change_times_s[:-50]
        view.events_seen = snap.events[-1].seq if snap.events else (view.events_seen or 0)

    def _update_goal_widgets(self, view: _PlantView, widgets: _GoalWidgets, t_s: float) -> None:
        """Show the inputs of the chosen kind, and the goal's status."""
        kind = widgets.kind.value
        shown = [
            (widgets.hold_s, kind in ("steps", "script")), (widgets.period_s, kind == "sine"),
            (widgets.amplitude_deg, kind != "script"), (widgets.script, kind == "script"),
            (widgets.loop, kind == "script"),
            *((box, kind != "script") for box in widgets.joints),
            *((button, kind == "script") for button in widgets.script_buttons),
        ]
        for handle, visible in shown:
            if handle.visible != visible:
                handle.visible = visible
        status = _goal_status(self._runtime.goal, t_s)
        if status != view.last_goal_status:
            widgets.status.content = status
            view.last_goal_status = status

    def _sync_sliders(self, view: _PlantView, snap: Snapshot, *, closed: bool) -> None:
        """Follow commands that came from elsewhere (the controller, REST API, reset)."""
        if len(snap.u) != len(view.sliders):
            return
        scale = 1.0 if view.info.input_kind == InputKind.PRESSURE else 180.0 / math.pi
        for slider, u_i in zip(view.sliders, snap.u):
            if slider.disabled != closed:
                slider.disabled = closed
            self._follower.follow_slider(slider, float(u_i) * scale)

    def _sync_gains(self, view: _PlantView) -> None:
        """Follow gains set elsewhere (REST API, a preset); a slider with an edit waiting stays put."""
        weights = self._runtime.weights
        with self._gains_lock:
            waiting = set(view.pending_gains)
        for (name, joint), slider in view.gain_sliders.items():
            if (name, joint) in waiting:
                continue
            values = getattr(weights, name, None)
            if values is not None and joint < len(values):
                self._follower.follow_slider(slider, float(values[joint]))
