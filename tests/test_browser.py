"""End to end: an operator drives `softarm serve` from headless Chromium.

Starts the real console as a subprocess on free ports and opens the operator
page. In open loop, moves a chamber-pressure slider in the embedded viser view
and checks that the joint angle reported by the REST API follows; then stops
the console with SIGINT and checks that it exits cleanly and frees both ports.
Under CT-MPC (the default), moves a gain slider and starts a step goal from the
viser GUI and checks that the API sees the new gain and that the arm follows
the goal; then selects MRAC/MPC, attaches 1 lb from the operator page and
switches the adaptive law in viser's Adaptation folder.
Screenshots of the 3D view land in test-artifacts/console.png and
test-artifacts/console-mpc.png.
"""

from __future__ import annotations

import math
import time
import urllib.parse
from pathlib import Path

import pytest

from conftest import get_json, port_is_free, send_json, wait_until
from controllers.gains import TUNED_WEIGHTS

pytestmark = pytest.mark.browser

PlaywrightTimeoutError = pytest.importorskip("playwright.sync_api").TimeoutError

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@pytest.fixture(scope="module")
def chromium():
    if not CHROMIUM.exists():  # `make test` installs it: a missing browser is a failure, not a skip
        pytest.fail("Debian's Chromium is not installed at /usr/bin/chromium: run `make chromium` (or `make test`)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield browser
        browser.close()


def labelled(frame, label: str, timeout_s: float = 90.0):
    """The viser input labelled ``label`` (the first, if several are: e.g. J1's gains).

    viser renders ``<label for=ID>`` next to an input (or a Mantine slider root) with
    that ID (the element's server-side id, stable across a re-render of the panel).
    Retries while the panel is (re)rendered, e.g. after a websocket reconnect on a
    loaded machine.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        label_el = frame.locator("label").get_by_text(label, exact=True).first
        try:
            label_el.wait_for(timeout=10_000)
            target = frame.locator(f'[id="{label_el.get_attribute("for", timeout=5_000)}"]')
            target.wait_for(state="attached", timeout=5_000)
            return target
        except PlaywrightTimeoutError:
            if time.monotonic() > deadline:
                raise


def slider_thumb(frame, label: str):
    """The thumb (role "slider") of the viser slider labelled ``label``.

    By CSS, not by accessible role: the role query leaves out a disabled slider's thumb.
    """
    return labelled(frame, label).locator('[role="slider"]')


def choose(frame, label: str, option: str) -> None:
    """Pick ``option`` in the viser dropdown labelled ``label``."""
    labelled(frame, label).click()
    frame.get_by_role("option", name=option, exact=True).click()


def open_console(chromium, served, height: int = 900):
    """The operator page (``height`` px tall) with the embedded viser view loaded; returns
    (page, viser frame)."""
    console_url = served.wait_for_line(r"operator page:\s+(\S+)").group(1)
    page = chromium.new_page(viewport={"width": 1400, "height": height})
    page.goto(console_url)
    page.wait_for_function("document.getElementById('viser').src.startsWith('http')")
    return page, page.frame_locator("iframe#viser")


def test_operator_moves_a_joint_from_the_browser(chromium, start_serve, artifacts_dir: Path) -> None:
    with start_serve("--plant", "king-louie", "--controller", "open-loop") as served:
        console_url = served.wait_for_line(r"operator page:\s+(\S+)").group(1)
        viser_url = served.wait_for_line(r"3D view:\s+(\S+)").group(1)
        assert console_url == f"http://127.0.0.1:{served.api_port}/?token={served.token}"  # as a notebook prints it
        assert viser_url == f"http://127.0.0.1:{served.viser_port}"
        api = served.base_url
        q0_deg = math.degrees(get_json(f"{api}/api/state")["q_rad"][0])

        page = chromium.new_page(viewport={"width": 1400, "height": 900})
        try:
            page.goto(console_url)
            page.wait_for_function("document.getElementById('viser').src.startsWith('http')")
            assert page.url == f"http://127.0.0.1:{served.api_port}/"  # the token left the address bar
            # the embedded view opens its WebSocket with the token: the tab is an operator's
            passed = f"{viser_url}/?websocket=" + urllib.parse.quote(f"ws://127.0.0.1:{served.viser_port}/?token=",
                                                                    safe="")
            assert page.locator("#viser").get_attribute("src").startswith(passed)
            assert page.locator("#viser-link").get_attribute("href").startswith(passed)

            # The operator page shows the run status it polls from the API.
            page.locator("#plant", has_text="king-louie").wait_for(timeout=30_000)

            # Inflate joint 1's p+ chamber to the top of its range.
            frame = page.frame_locator("iframe#viser")
            thumb = slider_thumb(frame, "J1 p+ (kPa)")
            thumb.focus()
            thumb.press("End")
            assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(137.9)

            state = wait_until(
                lambda: (s := get_json(f"{api}/api/state"))["u"][0] > 137.0
                and abs(math.degrees(s["q_rad"][0]) - q0_deg) > 5.0
                and s,
                "joint 1 to move by more than 5 degrees",
            )
            assert state["plant"] == "king-louie"
            assert state["u"][1:4] == [35.0, 35.0, 35.0]  # the other chambers untouched

            # The 3D view, with the arm deflected.
            page.wait_for_timeout(1000)
            shot = artifacts_dir / "console.png"
            page.locator("#viser").screenshot(path=str(shot))
            assert shot.stat().st_size > 10_000

            # A command from the API moves the slider back: GUI and API agree.
            send_json("PUT", f"{api}/api/command", {"u": [35.0] * 8})
            wait_until(
                lambda: float(thumb.get_attribute("aria-valuenow")) == pytest.approx(35.0),
                "the slider to follow the API command",
            )

            # Switch the plant from the viser GUI: the sliders are rebuilt for it.
            choose(frame, "Plant", "grub")
            wait_until(lambda: get_json(f"{api}/api/health")["plant"] == "grub", "the plant switch")
            slider_thumb(frame, "J1 p- (kPa)").wait_for(timeout=30_000)
            wait_until(lambda: frame.locator("label").get_by_text("J2 p+ (kPa)", exact=True).count() == 0,
                       "King Louie's sliders to go")
            assert get_json(f"{api}/api/controller")["name"] == "open-loop"  # the mode survives the switch
        finally:
            page.close()

        assert served.interrupt() == 0, served.output()
        assert "stopped" in served.output()
        assert port_is_free(served.api_port)
        assert port_is_free(served.viser_port)


def test_operator_tunes_mpc_and_steps_the_arm_from_the_browser(chromium, start_serve, artifacts_dir: Path) -> None:
    with start_serve("--plant", "king-louie") as served:  # CT-MPC, the default
        api = served.base_url
        page, frame = open_console(chromium, served)
        try:
            assert get_json(f"{api}/api/controller")["name"] == "ct-mpc"
            # The operator page shows the controller it polls from the API.
            page.locator("#controller", has_text="ct-mpc").wait_for(timeout=30_000)

            # A weight slider: J1's tracking weight alpha to the top of its range.
            alpha = slider_thumb(frame, "alpha")  # the first: J1's folder is open
            alpha.focus()
            alpha.press("End")
            slider_max = float(alpha.get_attribute("aria-valuemax"))
            gains = wait_until(
                lambda: (g := get_json(f"{api}/api/gains"))["alpha"][0] == pytest.approx(slider_max) and g,
                "GET /api/gains to show the new alpha",
            )
            assert gains["alpha"][1:] == list(TUNED_WEIGHTS["king-louie"]["alpha"][1:])  # the others keep theirs
            # The sliders of the open-loop command are inactive under a controller.
            assert slider_thumb(frame, "J1 p+ (kPa)").get_attribute("aria-disabled") == "true"

            # A step goal from the Goal folder: 20 deg on links 3 and 4 only.
            for label in ("J1 kl_shoulder_abduction", "J2 kl_shoulder_flexion"):
                box = labelled(frame, label)
                box.uncheck()
                assert not box.is_checked()
            hold = slider_thumb(frame, "Hold (s)")
            hold.focus()
            hold.press("End")  # hold each goal as long as the slider allows
            frame.get_by_role("button", name="Start", exact=True).click()
            goal = wait_until(lambda: (g := get_json(f"{api}/api/goal"))["running"] and g, "the goal to start")
            assert goal["kind"] == "steps"

            def following() -> dict | bool:
                s = get_json(f"{api}/api/state")
                goal_deg = [math.degrees(v) for v in s["q_goal_rad"]]
                q_deg = [math.degrees(v) for v in s["q_rad"]]
                stepped = goal_deg[2] == pytest.approx(20.0) and goal_deg[3] == pytest.approx(20.0)
                close = all(abs(goal_deg[j] - q_deg[j]) < 0.5 * 20.0 for j in (2, 3))
                return stepped and close and s

            state = wait_until(following, "links 3 and 4 to follow the step", timeout_s=60.0)
            assert state["q_goal_rad"][:2] == [0.0, 0.0]
            assert state["controller"] == "ct-mpc" and state["step_time_us"] > 0.0

            # The 3D view with the arm on its way, and the live plots.
            page.wait_for_timeout(1000)
            shot = artifacts_dir / "console-mpc.png"
            page.screenshot(path=str(shot))
            assert shot.stat().st_size > 10_000

            # Another controller from the GUI; Stop holds the goal.
            choose(frame, "Controller", "integrator")
            wait_until(lambda: get_json(f"{api}/api/controller")["active"] == "integrator", "the integrator")
            frame.get_by_role("button", name="Stop", exact=True).click()
            wait_until(lambda: not get_json(f"{api}/api/goal")["running"], "the goal to stop")
            assert get_json(f"{api}/api/controller")["faults"] == 0

            # Adaptation: MRAC/MPC from the Controller dropdown, 1 lb from the operator page's
            # payload buttons, then the law switched live in the (folded) Adaptation folder.
            choose(frame, "Controller", "mrac-mpc")
            state = wait_until(lambda: (s := get_json(f"{api}/api/state"))["theta"] is not None and s, "theta")
            named = get_json(f"{api}/api/theta")["links"]
            assert [len(link["elements"]) for link in named] == [6, 2, 10, 10]  # Eq 4.15's regressor
            assert [len(link) for link in state["theta"]] == [len(x["elements"]) + len(x["composite_elements"])
                                                             for x in named]
            page.locator("#payload-buttons button", has_text="1 lb").click()
            wait_until(lambda: get_json(f"{api}/api/state")["payload_kg"] == pytest.approx(0.45359237),
                       "1 lb on the arm")
            page.locator("#payload-buttons button.active", has_text="1 lb").wait_for(timeout=10_000)
            frame.get_by_text("Adaptation", exact=True).click()
            choose(frame, "Adaptive law", "composite-mpc")
            wait_until(lambda: get_json(f"{api}/api/state")["adaptive_law"] == "composite-mpc", "the composite law")
            assert get_json(f"{api}/api/controller")["faults"] == 0
        finally:
            page.close()

        assert served.interrupt() == 0, served.output()
        assert port_is_free(served.api_port)
        assert port_is_free(served.viser_port)
