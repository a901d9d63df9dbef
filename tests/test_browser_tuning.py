"""End to end: the operator page's Tuning panel, in headless Chromium.

The operator starts a 3-trial study of King Louie's CT-MPC weights from the page, waits for it
to finish there, loads its best preset into the running controller and sees it confirmed.
Screenshot: test-artifacts/operator-tuning.png.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from test_browser import chromium, get_json, open_console  # noqa: F401 (chromium: a fixture)

pytestmark = pytest.mark.browser


def test_operator_tunes_from_the_page_and_loads_the_best_preset(chromium, start_serve, artifacts_dir: Path) -> None:  # noqa: F811
    with start_serve("--plant", "king-louie") as served:
        api = served.base_url
        page, _frame = open_console(chromium, served, height=1600)
        try:
            page.locator("#tuning-space").select_option("king-louie-steps", timeout=30_000)
            page.locator("#tuning-trials").fill("3")
            page.locator("#tuning-workers").fill("1")
            page.locator("#tuning-start").click()
            page.locator("#tuning-state", has_text="running").wait_for(timeout=30_000)
            page.locator("#tuning-load").wait_for(state="visible", timeout=240_000)
            assert "done" in page.locator("#tuning-state").inner_text()
            assert "3 / 3 trials" in page.locator("#tuning-progress").inner_text()
            assert "rms_error_deg" in page.locator("#tuning-comparison").inner_text()
            study = get_json(f"{api}/api/tuning")[-1]
            assert study["state"] == "done" and study["trials_total"] == 3 and study["workers"] == 1

            page.locator("#tuning-load").click()
            page.locator("#tuning-loaded", has_text=f"loaded preset {study['preset_name']}").wait_for(timeout=30_000)
            assert page.locator("#tuning-error").is_hidden()
            preset = get_json(f"{api}/api/presets/{study['preset_name']}")
            assert get_json(f"{api}/api/gains") == preset["weights"]
            page.locator("#tuning-panel").screenshot(path=str(artifacts_dir / "operator-tuning.png"))
        finally:
            page.close()

