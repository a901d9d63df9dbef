"""End to end: an operator saves and loads a gain preset from viser, in headless Chromium.

Save the running gains as a named preset from viser's Presets folder, change a gain over the
API, load the preset back from the folder and see the controller's gains restored; then reset
the gains to the defaults. Screenshot: test-artifacts/presets.png.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from conftest import send_json, wait_until
from controllers.gains import TUNED_WEIGHTS
from test_browser import chromium, choose, get_json, open_console  # noqa: F401 (chromium: a fixture)

pytestmark = pytest.mark.browser


def test_operator_saves_and_loads_a_preset_from_the_browser(chromium, start_serve, artifacts_dir: Path) -> None:  # noqa: F811
    with start_serve("--plant", "king-louie") as served:
        api = served.base_url
        page, frame = open_console(chromium, served)
        try:
            tuned = send_json("PATCH", f"{api}/api/gains", {"alpha": [12.0, 14.0, 16.0, 18.0], "gamma": 0})
            frame.get_by_text("Presets", exact=True).click(timeout=60_000)  # unfold the folder
            # a viser text input carries an id of its own, not its label's: find it in the label's row
            label = frame.locator("label").get_by_text("Preset name", exact=True).first
            name = label.locator("xpath=../../..").locator("input")
            name.fill("tuned-demo")
            name.press("Enter")
            frame.get_by_role("button", name="Save preset").click()
            saved = wait_until(
                lambda: [p for p in get_json(f"{api}/api/presets")["presets"] if p["name"] == "tuned-demo"],
                "the preset to be saved",
            )
            assert saved[0]["plant"] == "king-louie" and saved[0]["controller"] == "ct-mpc"

            send_json("PATCH", f"{api}/api/gains", {"alpha": [5.0, 5.0, 5.0, 5.0]})
            choose(frame, "Saved presets", "tuned-demo")
            frame.get_by_role("button", name="Load preset").click()
            gains = wait_until(
                lambda: (g := get_json(f"{api}/api/gains"))["alpha"] == tuned["alpha"] and g,
                "the preset's gains to be back",
            )
            assert gains["gamma"] == [0.0] * 4
            page.locator("#viser").screenshot(path=str(artifacts_dir / "presets.png"))

            frame.get_by_role("button", name="Thesis's gains").click()
            wait_until(lambda: get_json(f"{api}/api/gains")["alpha"] == [10.0] * 4, "the thesis's gains")
            frame.get_by_role("button", name="Reset gains to defaults").click()
            wait_until(lambda: get_json(f"{api}/api/gains")["alpha"] == list(TUNED_WEIGHTS["king-louie"]["alpha"]),
                       "the tuned gains the console started on")
        finally:
            page.close()
