"""End to end in Chromium: the operator page lists the console's recordings, opens one in rerun's web
viewer and deletes one (after a confirm). Screenshots: test-artifacts/recordings-panel.png (the list)
and test-artifacts/rerun-viewer.png (rerun's viewer with the recording)."""

from __future__ import annotations

from pathlib import Path

import pytest

from conftest import port_is_free, send_json, wait_until
from test_browser import chromium  # noqa: F401 - the shared Chromium fixture

pytestmark = pytest.mark.browser


def call(url: str, method: str = "GET", body: dict | None = None) -> dict:
    return send_json(method, url, body)


def test_operator_opens_a_recording_in_rerun_and_deletes_one(chromium, start_serve, artifacts_dir: Path,  # noqa: F811
                                                            tmp_path: Path) -> None:
    with start_serve("--plant", "grub", "--recordings-dir", str(tmp_path)) as served:
        console_url = served.wait_for_line(r"operator page:\s+(\S+)").group(1)
        api = served.base_url
        first = wait_until(lambda: call(f"{api}/api/recordings/current")["name"], "the first recording")
        wait_until(lambda: call(f"{api}/api/recordings/current")["metrics"]["duration_s"] > 1.0, "1 s recorded")
        call(f"{api}/api/controller", "PUT", {"name": "fs-mpc"})  # a new run: the first file is finished
        second = wait_until(lambda: (n := call(f"{api}/api/recordings/current")["name"]) != first and n,
                            "the second recording")

        page = chromium.new_page(viewport={"width": 1400, "height": 900})
        try:
            page.goto(console_url)
            rows = page.locator("#recordings tr")
            page.locator(f'#recordings tr[data-name="{first}"]').wait_for(timeout=30_000)
            page.locator(f'#recordings tr[data-name="{second}"]').wait_for(timeout=30_000)
            finished = page.locator(f'#recordings tr[data-name="{first}"]')
            current = page.locator(f'#recordings tr[data-name="{second}"]')
            assert "grub / ct-mpc" in finished.inner_text()
            assert "(recording)" in current.inner_text()
            assert current.locator("button.delete").is_disabled()  # the file being written
            assert finished.locator("a.download").get_attribute("href") == f"/api/recordings/{first}/download"
            page.locator("#recording-state", has_text=second).wait_for(timeout=30_000)
            page.locator("#recordings-panel").screenshot(path=str(artifacts_dir / "recordings-panel.png"))

            finished.locator("button.open-rerun").click()
            link = page.locator("#rerun-open a")
            link.wait_for(state="visible", timeout=60_000)
            url = link.get_attribute("href")
            assert url.startswith("http://127.0.0.1:") and "rerun%2Bhttp%3A%2F%2F127.0.0.1" in url
            viewer = chromium.new_page(viewport={"width": 1400, "height": 900})
            try:
                viewer.goto(url)
                assert viewer.title() == "Rerun Viewer"
                viewer.wait_for_timeout(15_000)  # let it load the recording and draw (a software rasterizer here)
                # a software-rendered WebGL page on a busy machine: a screenshot may wait long for a frame
                viewer.screenshot(path=str(artifacts_dir / "rerun-viewer.png"), timeout=120_000)
            finally:
                viewer.close()
            for other in chromium.contexts[0].pages if chromium.contexts else []:
                if other is not page and other.url.startswith("http://127.0.0.1") and "proxy" in other.url:
                    other.close()  # the tab window.open() opened

            page.on("dialog", lambda dialog: dialog.accept())  # "Delete the recording ...?"
            count = rows.count()
            finished.locator("button.delete").click()
            wait_until(lambda: not (tmp_path / first).exists(), "the file to be deleted")
            page.locator(f'#recordings tr[data-name="{first}"]').wait_for(state="detached", timeout=30_000)
            assert rows.count() == count - 1
            assert (tmp_path / second).exists()
        finally:
            page.close()
        assert served.interrupt() == 0, served.output()
    viewer_port = int(url.split("://127.0.0.1:", 1)[1].split("/", 1)[0])
    assert port_is_free(viewer_port)  # the console stopped rerun's viewer with itself
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == [second]
