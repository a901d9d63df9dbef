"""End to end: an operator drives `softarm serve` from headless Chromium.

Starts the real console as a subprocess on free ports, opens the operator page,
moves a chamber-pressure slider in the embedded viser view and checks that the
joint angle reported by the REST API follows; then stops the console with
SIGINT and checks that it exits cleanly and frees both ports. A screenshot of
the 3D view lands in test-artifacts/console.png.
"""

from __future__ import annotations

import json
import math
import time
import urllib.request
from pathlib import Path

import pytest

from conftest import port_is_free

pytestmark = pytest.mark.browser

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


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as response:
        return json.load(response)


def put_json(url: str, body: dict) -> dict:
    request = urllib.request.Request(
        url, data=json.dumps(body).encode(), method="PUT", headers={"content-type": "application/json"}
    )
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.load(response)


def wait_until(predicate, what: str, timeout_s: float = 30.0):
    """Poll ``predicate`` until it returns something truthy; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    pytest.fail(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def chromium():
    if not CHROMIUM.exists():
        pytest.skip("Debian's Chromium is not installed (make chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield browser
        browser.close()


def slider_thumb(frame, label: str):
    """The thumb (role "slider") of the viser slider labelled ``label``.

    viser renders ``<label for=ID>`` next to a Mantine slider whose root has that ID.
    """
    label_el = frame.locator("label").get_by_text(label, exact=True)
    label_el.wait_for(timeout=60_000)
    slider_id = label_el.get_attribute("for")
    return frame.locator(f'[id="{slider_id}"]').get_by_role("slider")


def test_operator_moves_a_joint_from_the_browser(chromium, start_serve, artifacts_dir: Path) -> None:
    with start_serve("--plant", "king-louie") as served:
        console_url = served.wait_for_line(r"operator page:\s+(\S+)").group(1)
        viser_url = served.wait_for_line(r"3D view:\s+(\S+)").group(1)
        assert console_url == f"http://127.0.0.1:{served.api_port}/"
        assert viser_url == f"http://127.0.0.1:{served.viser_port}"
        api = served.base_url
        q0_deg = math.degrees(get_json(f"{api}/api/state")["q_rad"][0])

        page = chromium.new_page(viewport={"width": 1400, "height": 900})
        try:
            page.goto(console_url)
            page.wait_for_function("document.getElementById('viser').src.startsWith('http')")
            assert page.locator("#viser").get_attribute("src").rstrip("/") == viser_url
            assert page.locator("#viser-link").get_attribute("href").rstrip("/") == viser_url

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
            put_json(f"{api}/api/command", {"u": [35.0] * 8})
            wait_until(
                lambda: float(thumb.get_attribute("aria-valuenow")) == pytest.approx(35.0),
                "the slider to follow the API command",
            )

            # Switch the plant from the viser GUI: the sliders are rebuilt for it.
            frame.get_by_role("combobox").click()
            frame.get_by_role("option", name="grub", exact=True).click()
            wait_until(lambda: get_json(f"{api}/api/health")["plant"] == "grub", "the plant switch")
            wait_until(lambda: frame.get_by_role("slider").count() == 2, "the Grub's two sliders")
        finally:
            page.close()

        assert served.interrupt() == 0, served.output()
        assert "stopped" in served.output()
        assert port_is_free(served.api_port)
        assert port_is_free(served.viser_port)
