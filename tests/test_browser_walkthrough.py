"""End to end in Chromium: the getting-started page's five-minute walk, and its screenshots.

What a newcomer does in their first five minutes (docs/getting-started.md), step by step
against a real ``softarm serve``: open the operator page from the URL the console prints;
move a gain slider in the 3D view's Gains folder (the API sees the new weight); run the
pick-and-place demo (the console switches to its adaptive controller and the grasp attaches
3 lb); press EMERGENCY STOP on the operator page (every chamber command goes to 0 kPa) and
clear it; find the run's recording in the Recordings list and open it in rerun's viewer.

Each step's screenshot is one of :data:`SCREENSHOTS`, written into ``test-artifacts/walkthrough/``
on every run, or into ``$SOFTARM_SCREENSHOTS_DIR`` when set: ``make screenshots`` sets it to
``docs/images``, which refreshes the committed images the docs and the README show (so a
plain ``make test`` leaves the tree clean; tests/test_docs.py checks the committed ones exist).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from conftest import REPO_ROOT, get_json, wait_until
from test_browser import (  # noqa: F401 (chromium: a fixture)
    PlaywrightTimeoutError, chromium, choose, open_console, slider_thumb,
)

import plant

pytestmark = pytest.mark.browser

SCREENSHOTS: tuple[str, ...] = (
    "walk-console.png",         # the operator page with the 3D view embedded
    "walk-gain.png",            # the 3D view after a gain slider moved
    "walk-pick-and-place.png",  # the demo running, the payload at the hand
    "walk-estop.png",           # the operator page with the e-stop engaged
    "walk-recording.png",       # the Recordings list, the run opened in rerun
)
"""The walk's screenshots, in its order (docs/images/<name> once ``make screenshots`` ran)."""
SCREENSHOTS_ENV = "SOFTARM_SCREENSHOTS_DIR"


@pytest.fixture
def shots_dir(artifacts_dir: Path) -> Path:
    """Where this run's screenshots go: ``$SOFTARM_SCREENSHOTS_DIR`` or test-artifacts/walkthrough/."""
    given = os.environ.get(SCREENSHOTS_ENV)
    path = (REPO_ROOT / given) if given else artifacts_dir / "walkthrough"
    path.mkdir(parents=True, exist_ok=True)
    return path


def test_a_newcomer_walks_through_the_console(chromium, start_serve, shots_dir: Path,  # noqa: F811
                                              tmp_path: Path) -> None:
    taken: list[str] = []

    def shoot(locator, name: str) -> None:
        assert name in SCREENSHOTS
        path = shots_dir / name
        locator.screenshot(path=str(path), timeout=60_000)
        assert path.stat().st_size > 10_000  # a picture, not a blank
        taken.append(name)

    with start_serve("--plant", "king-louie", "--recordings-dir", str(tmp_path)) as served:
        api = served.base_url
        page, frame = open_console(chromium, served, height=1100)
        try:
            # 1. the operator page, from the URL `softarm serve` printed (the token in it)
            page.locator("#controller", has_text="ct-mpc").wait_for(timeout=60_000)
            slider_thumb(frame, "alpha").wait_for(timeout=60_000)
            page.wait_for_timeout(1000)  # the 3D view draws the arm
            shoot(page, "walk-console.png")

            # 2. a gain: J1's tracking weight alpha to the top of its slider
            alpha = slider_thumb(frame, "alpha")
            alpha.focus()
            alpha.press("End")
            top = float(alpha.get_attribute("aria-valuemax"))
            wait_until(lambda: get_json(f"{api}/api/gains")["alpha"][0] == pytest.approx(top), "the new alpha")
            shoot(page.locator("#viser"), "walk-gain.png")

            # 3. the pick-and-place demo: its controller, its script, the grasp
            choose(frame, "Kind", "script")
            frame.get_by_role("button", name="Run pick-and-place demo").click(timeout=60_000)
            wait_until(lambda: get_json(f"{api}/api/controller")["active"] == "composite-mpc",
                       "the demo's controller", timeout_s=60)
            wait_until(lambda: get_json(f"{api}/api/state")["payload_kg"] == pytest.approx(3 * plant.LB_KG),
                       "the grasp to attach 3 lb", timeout_s=90)
            page.wait_for_timeout(1500)  # a few scene updates: the payload at the hand
            shoot(page.locator("#viser"), "walk-pick-and-place.png")

            # 4. the emergency stop, from the operator page: vented at once, latched, then cleared
            page.locator("#estop").click()
            state = wait_until(lambda: (s := get_json(f"{api}/api/state"))["estop"] and s, "the e-stop")
            assert state["u"] == [0.0] * 8
            assert not get_json(f"{api}/api/goal")["running"]
            page.locator("#estop-state", has_text="ENGAGED").wait_for(timeout=30_000)
            shoot(page, "walk-estop.png")
            page.locator("#estop-clear").click()
            wait_until(lambda: not get_json(f"{api}/api/estop")["engaged"], "the e-stop to clear")

            # 5. the recording: the demo's run (composite-mpc) in the list, opened in rerun
            current = wait_until(lambda: (c := get_json(f"{api}/api/recordings/current"))["controller"]
                                 == "composite-mpc" and c, "the demo's recording")
            row = page.locator(f'#recordings tr[data-name="{current["name"]}"]')
            row.wait_for(timeout=30_000)
            assert "king-louie / composite-mpc" in row.inner_text()
            page.locator("#recordings-panel").scroll_into_view_if_needed()
            link = page.locator("#rerun-open a")

            def opened() -> bool:  # the list is rebuilt every 3 s: a click may land on a row being replaced
                if link.is_visible():  # a click before this one started the viewer
                    return True
                try:
                    row.locator("button.open-rerun").click(timeout=5_000)
                    link.wait_for(state="visible", timeout=30_000)
                    return True
                except PlaywrightTimeoutError:
                    return False

            wait_until(opened, "the recording to open in rerun", timeout_s=150, poll_s=0.5)
            assert link.get_attribute("href").startswith("http://127.0.0.1:")
            assert (tmp_path / current["name"]).stat().st_size > 0  # the file, in --recordings-dir
            shoot(page.locator("#recordings-panel"), "walk-recording.png")
        finally:
            page.close()
    assert tuple(taken) == SCREENSHOTS
