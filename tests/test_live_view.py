"""What the operator sees in viser: the goal ghost, the payload sphere, the trail and the live charts.

The scene runs against a real viser server on a free port (no browser: the scene
handles are what viser sends); the charts' data are pure functions of a history.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import viser

import plant
from console.arm_scene import TRAIL_SEGMENTS, ArmScene, payload_radius_m
from console.live_plots import angle_data, angle_series, gain_marker_values, pressure_data, pressure_series
from console.runtime import History, Runtime
from console.viewer import load_urdf


def test_a_payload_is_drawn_as_a_steel_ball_of_its_mass() -> None:
    r = payload_radius_m(3 * plant.LB_KG)
    assert r == pytest.approx(0.0346, abs=5e-4)  # 3 lb of steel
    assert 4 / 3 * np.pi * r**3 * 7850.0 == pytest.approx(3 * plant.LB_KG)
    assert payload_radius_m(0.0) == 0.0


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    srv.stop()


def kl_scene(server: viser.ViserServer) -> ArmScene:
    info = Runtime("king-louie", warm_up=False).info
    return ArmScene(server, load_urdf(info.urdf_path), info)


def test_the_ghost_follows_the_goal_and_the_payload_sits_at_the_hand(server) -> None:
    scene = kl_scene(server)
    try:
        q = np.deg2rad([0.0, 30.0, 20.0, 0.0])
        goal = np.deg2rad([10.0, 60.0, 0.0, 0.0])
        scene.update(q, goal, 0.0, now_s=0.0, force=True)
        hand_at_q = scene.end_effector_m.copy()
        assert scene._payload is None
        # the ghost moved the shared URDF to the goal, but the arm's end effector was read before
        scene.update(q, goal, 3 * plant.LB_KG, now_s=1.0)
        assert scene._payload is not None
        np.testing.assert_allclose(scene._payload.position, hand_at_q, atol=1e-6)
        assert scene._payload.radius == pytest.approx(payload_radius_m(3 * plant.LB_KG))
        # moving the arm moves the hand and the payload with it
        scene.update(np.deg2rad([0.0, 60.0, 20.0, 0.0]), goal, 3 * plant.LB_KG, now_s=2.0)
        assert np.linalg.norm(scene.end_effector_m - hand_at_q) > 0.05
        np.testing.assert_allclose(scene._payload.position, scene.end_effector_m, atol=1e-6)
        # released: the sphere goes
        scene.update(np.deg2rad([0.0, 60.0, 20.0, 0.0]), goal, 0.0, now_s=3.0)
        assert scene._payload is None
    finally:
        scene.remove()


def test_the_trail_keeps_a_fixed_number_of_segments_ending_at_the_hand(server) -> None:
    scene = kl_scene(server)
    try:
        for k in range(TRAIL_SEGMENTS + 40):
            q = np.deg2rad([0.0, 10.0 + 0.5 * k, 20.0, 0.0])
            scene.update(q, q, 0.0, now_s=float(k))
        segments = np.asarray(scene._trail.points)
        assert segments.shape == (TRAIL_SEGMENTS, 2, 3)
        np.testing.assert_allclose(segments[-1, 1], scene.end_effector_m, atol=1e-5)
        # consecutive segments join up
        np.testing.assert_allclose(segments[1:, 0], segments[:-1, 1], atol=1e-6)
        scene.clear_trail()
        assert scene._trail is None
    finally:
        scene.remove()


def history(n: int = 50, n_joints: int = 2, n_inputs: int = 4) -> History:
    t = np.arange(n) * 0.01
    q = np.tile(np.deg2rad([10.0, -5.0]), (n, 1))
    return History(t, q, q + 0.1, np.full(n, 120.0), q, np.full((n, n_inputs), 35.0), np.full((n, n_inputs), 40.0))


def test_gain_changes_show_as_markers_at_their_times_and_only_inside_the_window() -> None:
    h = history()
    data = angle_data(h, gain_change_times_s=[0.104, 5.0])
    assert len(data) == len(angle_series(2))
    markers = data[-1]
    assert np.count_nonzero(np.isfinite(markers)) == 1  # 5 s is outside the window
    assert h.t_s[np.flatnonzero(np.isfinite(markers))[0]] == pytest.approx(0.10)
    # the marker sits along the top of a fixed scale of its own: its NaN gaps never reach the
    # angles' auto range (uPlot takes null, not NaN, as a gap: NaN there blanks the chart)
    from console.live_plots import angle_scales

    assert markers[np.isfinite(markers)][0] == pytest.approx(0.96)
    assert angle_series(2)[-1]["scale"] == "marker" and angle_scales()["marker"]["range"] == (0.0, 1.0)
    assert all(np.all(np.isfinite(d)) for d in data[:-1])
    assert np.all(np.isnan(gain_marker_values(h.t_s, [], 1.0)))


def test_the_pressure_chart_has_a_measured_and_a_commanded_line_per_chamber() -> None:
    info = Runtime("king-louie", warm_up=False).info
    h = history(n_joints=4, n_inputs=info.n_inputs)
    h = History(h.t_s, np.zeros((50, 4)), np.zeros((50, 4)), h.step_time_us, np.zeros((50, 4)),
                h.pressure_kpa, h.u)
    data = pressure_data(h, info)
    series = pressure_series(info)
    assert len(data) == len(series) == 1 + 2 * info.n_inputs
    assert series[1]["label"] == "J1+ p" and series[5]["label"] == "J1- p"
    np.testing.assert_allclose(data[1], 35.0)  # measured
    np.testing.assert_allclose(data[-1], 40.0)  # commanded
    baxter = Runtime("baxter", warm_up=False).info
    hb = History(h.t_s, np.zeros((50, 7)), np.zeros((50, 7)), h.step_time_us, np.zeros((50, 7)),
                 np.zeros((50, 0)), np.full((50, 7), np.pi / 2))
    data = pressure_data(hb, baxter)
    assert len(data) == len(pressure_series(baxter)) == 8
    np.testing.assert_allclose(data[1], 90.0)  # q_des in deg


def test_controller_faults_and_the_estop_reach_every_client_as_notifications() -> None:
    """The viewer tells its clients of new controller faults (and the e-stop), once per kind
    within the notice period, with what went wrong."""
    import time

    from conftest import wait_until
    from console.viewer import Viewer
    from test_console_control import faulty_factory

    _built, factory = faulty_factory(lambda k: np.array([100.0, 20.0]), every=3)
    notices: list[tuple[str, str]] = []

    class Client:
        def add_notification(self, title: str, body: str, **_kw) -> None:
            notices.append((title, body))

    with Runtime("grub", controller_factory=factory, warm_up=False) as rt:
        viewer = Viewer(rt, port=0)
        viewer._clients = lambda: [Client(), Client()]
        viewer.start()
        try:
            wait_until(lambda: any(t == "Controller fault" for t, _ in notices), "a fault notice", timeout_s=30)
            faults = [body for title, body in notices if title == "Controller fault"]
            assert len(faults) == 2  # one per client, not one per fault (the loop faults every 3rd tick)
            assert "solver exploded" in faults[0]
            time.sleep(1.0)
            assert len([t for t, _ in notices if t == "Controller fault"]) == 2  # rate-limited
            rt.engage_estop("test")
            wait_until(lambda: any(t == "EMERGENCY STOP engaged" for t, _ in notices), "the e-stop notice")
        finally:
            viewer.stop()


def test_the_step_chart_shows_the_control_rate_achieved_at_the_charts_times() -> None:
    from console.live_plots import step_data, step_series

    h = history()
    t, step_us, period_us, rate = step_data(h, 300.0, ((0.0, 0.49), (300.0, 250.0)))
    assert len(step_series()) == 4 and step_series()[3]["scale"] == "hz"
    np.testing.assert_allclose(period_us, 1e6 / 300.0)
    np.testing.assert_allclose(step_us, 120.0)
    assert rate[0] == pytest.approx(300.0) and rate[-1] == pytest.approx(250.0)
    assert np.all(np.diff(rate) <= 0)  # interpolated between the samples
    assert np.all(np.isnan(step_data(h, 300.0)[3]))  # no samples yet: nothing drawn


class SilentClient:
    """A viser client as the viewer's callbacks see it: notifications go nowhere."""

    def add_notification(self, *_args, **_kw) -> None:
        pass


def test_a_gain_slider_moved_while_the_panel_is_still_being_built_reaches_the_controller() -> None:
    """An operator who moves a weight slider as soon as it shows, while the viewer is still
    adding the later folders (adaptation, command, plots: long on a loaded machine), gets the
    gain. The edit used to be dropped because the view was not current yet (CI saw it)."""
    from conftest import wait_until
    from console.viewer import Viewer

    with Runtime("grub", warm_up=False) as rt:
        viewer = Viewer(rt, port=0)
        add_gain_sliders = viewer._add_gain_sliders
        moved_to: list[float] = []

        def add_and_move(view):
            sliders = add_gain_sliders(view)
            alpha = sliders[("alpha", 0)]
            alpha.value = alpha.max  # what the browser shows; then the client's update event:
            for callback in alpha._impl.update_cb:
                callback(viser.GuiEvent(client=SilentClient(), client_id=1, target=alpha))
            moved_to.append(alpha.max)
            return sliders

        viewer._add_gain_sliders = add_and_move
        viewer.start()
        try:
            wait_until(lambda: moved_to, "the gain sliders", timeout_s=60)
            assert moved_to[0] != rt.weights.alpha[0]  # a real change
            wait_until(lambda: rt.weights.alpha[0] == pytest.approx(moved_to[0]), "the new alpha", timeout_s=30)
        finally:
            viewer.stop()


@pytest.mark.parametrize("widget", ["controller dropdown", "gain slider"])
def test_an_operators_edit_survives_a_refresh_between_viser_taking_it_and_its_callback(widget) -> None:
    """viser sets the handle's value on its event loop and runs the callback later, in a thread
    pool; the callback reads the handle's value. The viewer's refresh in between (it follows the
    runtime's values) must not write the old value back: the edit would be lost (a loaded CI run
    lost a switch to mrac-mpc so)."""
    import time

    from conftest import wait_until
    from console.viewer import Viewer

    with Runtime("grub", warm_up=False) as rt:
        viewer = Viewer(rt, port=0, gui_rate_hz=50.0)
        viewer.start()
        try:
            view = wait_until(lambda: viewer._view, "the plant's view", timeout_s=60)
            if widget == "controller dropdown":
                handle = viewer._controller_dropdown
                edit, elsewhere = rt.controller_names[-1], rt.controller  # there, and back by the API
                assert edit not in (rt.controller, "open-loop")

                def applied() -> bool:
                    return rt.controller == edit

                def set_elsewhere() -> None:
                    rt.set_controller(elsewhere)
            else:
                handle = view.gain_sliders[("alpha", 0)]
                edit, elsewhere = handle.max, 5.0
                assert rt.weights.alpha[0] != edit

                def applied() -> bool:
                    return rt.weights.alpha[0] == pytest.approx(edit)

                def set_elsewhere() -> None:
                    rt.patch_weights({"alpha": [elsewhere]})
            handle.value = edit  # what viser does with the client's message (callbacks: client None)
            time.sleep(0.3)  # refreshes at 50 Hz before the thread pool runs the callback
            assert handle.value == edit
            for callback in handle._impl.update_cb:
                callback(viser.GuiEvent(client=SilentClient(), client_id=1, target=handle))
            wait_until(applied, f"the {widget}'s edit to reach the runtime", timeout_s=30)
            time.sleep(0.8)  # past the grace: the input shows the edit, and follows the runtime again
            assert handle.value == edit
            set_elsewhere()
            wait_until(lambda: handle.value == elsewhere, f"the {widget} to follow a change made elsewhere")
        finally:
            viewer.stop()
