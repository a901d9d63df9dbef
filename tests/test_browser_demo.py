"""End to end: the pick-and-place demo and the emergency stop, driven from viser in headless Chromium.

An operator picks the "script" goal kind, presses "Run pick-and-place demo": the console
switches King Louie to the demo's adaptive controller, loops the shipped script and the
script's grasp attaches 3 lb to the simulated hand (the payload sphere and the goal ghost
show in the screenshot). Then the operator presses EMERGENCY STOP: every commanded
chamber pressure goes to 0 kPa and the chambers vent. Screenshots land in
test-artifacts/pick-and-place.png and test-artifacts/estop.png.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from conftest import wait_until
from test_browser import chromium, choose, get_json, open_console  # noqa: F401 (chromium: a fixture)

import plant

pytestmark = pytest.mark.browser


def test_operator_runs_the_pick_and_place_demo_and_stops_it(chromium, start_serve, artifacts_dir: Path) -> None:  # noqa: F811
    with start_serve("--plant", "king-louie") as served:
        api = served.base_url
        page, frame = open_console(chromium, served)
        try:
            choose(frame, "Kind", "script")
            frame.get_by_role("button", name="Run pick-and-place demo").click(timeout=60_000)
            wait_until(lambda: get_json(f"{api}/api/controller")["active"] == "composite-mpc",
                       "the demo's controller", timeout_s=60)
            goal = get_json(f"{api}/api/goal")
            assert goal["running"] and goal["repeat"] and "grasp" in goal["text"]
            # the script grasps 3 lb at 6 s of script time
            wait_until(lambda: get_json(f"{api}/api/state")["payload_kg"] == pytest.approx(3 * plant.LB_KG),
                       "the grasp to attach 3 lb", timeout_s=90)
            run = get_json(f"{api}/api/run")
            assert run["last_goal_event"]["kind"] == "grasp" and not run["paused"]
            page.wait_for_timeout(1500)  # a few scene updates: the sphere at the hand
            shot = artifacts_dir / "pick-and-place.png"
            page.locator("#viser").screenshot(path=str(shot))
            assert shot.stat().st_size > 10_000

            before = get_json(f"{api}/api/state")
            assert max(before["u"]) > 1.0  # the controller holds the arm up with pressure
            frame.get_by_role("button", name="EMERGENCY STOP").click()
            state = wait_until(lambda: (s := get_json(f"{api}/api/state"))["estop"] and s, "the e-stop")
            assert state["u"] == [0.0] * 8  # every commanded chamber pressure vented to zero
            vented = wait_until(
                lambda: (s := get_json(f"{api}/api/state"))
                and max(s["p_plus_kpa"] + s["p_minus_kpa"]) < 0.5 * max(before["p_plus_kpa"] + before["p_minus_kpa"])
                and s,
                "the chambers to vent",
            )
            assert vented["u"] == [0.0] * 8  # and it latched
            assert not get_json(f"{api}/api/goal")["running"]  # the script stopped
            shot = artifacts_dir / "estop.png"
            page.locator("#viser").screenshot(path=str(shot))
            frame.get_by_role("button", name="Clear e-stop").click()
            wait_until(lambda: not get_json(f"{api}/api/estop")["engaged"], "the e-stop to clear")
        finally:
            page.close()
