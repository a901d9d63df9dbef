"""End to end: the operator page's run control and experiments, in headless Chromium.

The operator pauses and resumes the simulation from the page, then runs a shortened
headless experiment from it and reads its table there when it is done. Screenshot:
test-artifacts/operator-page.png.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from conftest import wait_until
from test_browser import chromium, get_json, open_console  # noqa: F401 (chromium: a fixture)

pytestmark = pytest.mark.browser


def test_operator_pauses_the_run_and_runs_an_experiment_from_the_page(chromium, start_serve, artifacts_dir: Path) -> None:  # noqa: F811
    with start_serve("--plant", "king-louie") as served:
        api = served.base_url
        page, _frame = open_console(chromium, served, height=1400)
        try:
            page.locator("#run-state", has_text="running").wait_for(timeout=60_000)  # the page polls the run
            page.locator("#run-pause").click(timeout=30_000)
            try:
                wait_until(lambda: get_json(f"{api}/api/run")["paused"], "the pause", timeout_s=60)
            except BaseException:
                error = page.locator("#run-error")
                print("the page's run error:", error.inner_text() if error.is_visible() else "none shown")
                raise
            page.locator("#run-state", has_text="paused").wait_for(timeout=10_000)
            t_paused = get_json(f"{api}/api/run")["t_s"]
            page.wait_for_timeout(500)
            assert get_json(f"{api}/api/run")["t_s"] == pytest.approx(t_paused, abs=2e-3)
            page.locator("#run-start").click()
            wait_until(lambda: get_json(f"{api}/api/run")["t_s"] > t_paused + 0.2, "sim time to run again")

            page.locator("#experiment-name").select_option("king-louie-steps", timeout=30_000)
            page.locator("#experiment-set").fill("duration_s=1")
            page.locator("#experiment-run").click()
            page.locator("#experiment-table", has_text="CT-MPC").wait_for(timeout=240_000)
            assert "done" in page.locator("#experiment-state").inner_text()
            jobs = get_json(f"{api}/api/experiments/jobs")
            assert jobs[-1]["state"] == "done" and jobs[-1]["overrides"] == ["duration_s=1"]
            page.locator("#status-panel").screenshot(path=str(artifacts_dir / "operator-page.png"))
        finally:
            page.close()
