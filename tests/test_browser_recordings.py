"""End to end in Chromium: the operator page lists the console's recordings, opens one in rerun's web
viewer and deletes one (after a confirm); and compares two King Louie runs, the thesis's weights
against tuned ones: their metrics side by side on the page, one run opened in rerun laid out by its
blueprint, both opened in rerun on a shared timeline. Screenshots: test-artifacts/recordings-panel.png
(the list), test-artifacts/rerun-viewer.png (rerun's viewer with the recording), and :data:`SHOTS` in
test-artifacts/recordings/ (or ``$SOFTARM_SCREENSHOTS_DIR``: ``docs/images`` for the docs)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from conftest import REPO_ROOT, port_is_free, send_json, wait_until
from test_browser import PlaywrightTimeoutError, chromium  # noqa: F401 - the shared Chromium fixture
from controllers.gains import TUNED_WEIGHTS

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
                drawn(viewer, artifacts_dir / "rerun-viewer.png")  # loaded and drawn (a software rasterizer here)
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


# -- recordings that explain themselves: the blueprint, and two runs compared ----------------------

STEPS = {"kind": "steps", "amplitude_deg": 40.0, "hold_s": 4.0, "joints": [2, 3, 4]}  # Fig 3.8's steps
SHOTS = ("rerun-blueprint-king-louie.png", "recordings-compare.png", "rerun-compare.png")
"""This test's screenshots (docs/images/<name> with $SOFTARM_SCREENSHOTS_DIR=docs/images)."""


def for_the_docs() -> bool:
    """Screenshots for the docs were asked for (``make screenshots``)."""
    from test_browser_walkthrough import SCREENSHOTS_ENV

    return bool(os.environ.get(SCREENSHOTS_ENV))


def shots_folder(artifacts_dir: Path) -> Path:
    from test_browser_walkthrough import SCREENSHOTS_ENV

    given = os.environ.get(SCREENSHOTS_ENV)
    path = (REPO_ROOT / given) if given else artifacts_dir / "recordings"
    path.mkdir(parents=True, exist_ok=True)
    return path


def drawn(page, path: Path, timeout_s: float = 180.0) -> None:
    """Screenshot rerun's viewer once it has drawn: two screenshots in a row alike (it has loaded the
    file and stopped redrawing; a canvas has no DOM to wait on)."""
    last: list[bytes] = []

    def settled() -> bool:
        shot = page.screenshot(timeout=120_000)
        same = bool(last) and shot == last[-1] and len(shot) > 50_000
        last.append(shot)
        return same

    wait_until(settled, "rerun's viewer to load and draw the recording", timeout_s=timeout_s, poll_s=2.0)
    path.write_bytes(last[-1])


def test_operator_compares_the_thesis_weights_with_tuned_ones(chromium, start_serve, artifacts_dir: Path,  # noqa: F811
                                                              tmp_path: Path) -> None:
    shots = shots_folder(artifacts_dir)
    with start_serve("--plant", "king-louie", "--recordings-dir", str(tmp_path)) as served:
        api = served.base_url
        console_url = served.wait_for_line(r"operator page:\s+(\S+)").group(1)
        first = wait_until(lambda: call(f"{api}/api/recordings/current")["name"], "the first recording")
        call(f"{api}/api/gains/reset?weights=thesis", "POST")  # the console starts on the tuned set
        call(f"{api}/api/reset", "POST")  # a new run (t = 0), with the thesis's weights from its start
        thesis = wait_until(lambda: (n := call(f"{api}/api/recordings/current")["name"]) != first and n,
                            "the thesis's run's recording")
        call(f"{api}/api/goal", "PUT", STEPS)
        wait_until(lambda: call(f"{api}/api/recordings/current")["metrics"]["duration_s"] > 10.0,
                   "10 s with the thesis's weights", timeout_s=120)
        call(f"{api}/api/gains/reset", "POST")  # back to the shipped tuned weights
        call(f"{api}/api/reset", "POST")  # a new run (t = 0), with the tuned weights from its start
        tuned = wait_until(lambda: (n := call(f"{api}/api/recordings/current")["name"]) != thesis and n,
                           "the tuned run's recording")
        call(f"{api}/api/goal", "PUT", STEPS)
        wait_until(lambda: call(f"{api}/api/recordings/current")["metrics"]["duration_s"] > 10.0,
                   "10 s with the tuned weights", timeout_s=120)
        call(f"{api}/api/reset", "POST")  # the tuned run's file finished, about as long as the thesis's
        wait_until(lambda: call(f"{api}/api/recordings/current")["name"] not in (thesis, tuned, None),
                   "the next run's recording")

        page = chromium.new_page(viewport={"width": 1400, "height": 1300})  # the whole comparison in view
        viewer = chromium.new_page(viewport={"width": 1600, "height": 1000})
        try:
            page.goto(console_url)
            for name in (thesis, tuned):  # tick both (the list is rebuilt every 3 s: retry a lost click)
                box = page.locator(f'#recordings tr[data-name="{name}"] input.compare-pick')

                def ticked(b=box) -> bool:
                    try:
                        b.check(timeout=2_000)
                        return b.is_checked(timeout=2_000)
                    except PlaywrightTimeoutError:
                        return False

                wait_until(ticked, f"{name} ticked", timeout_s=90, poll_s=0.5)
            page.locator("#compare-button").click()
            table, error = page.locator("#compare-table"), page.locator("#recordings-error")
            wait_until(lambda: table.is_visible() or error.is_visible(), "the comparison table", timeout_s=60)
            assert table.is_visible(), error.inner_text()
            rows = {r.locator("td").nth(0).inner_text(): (r.locator("td").nth(1).inner_text(),
                                                         r.locator("td").nth(2).inner_text())
                    for r in page.locator("#compare-rows tr").all()}
            tuned_alpha = "[" + ", ".join(f"{v:.4g}" for v in TUNED_WEIGHTS["king-louie"]["alpha"]) + "]"
            assert rows["weight alpha at start"] == ("[10, 10, 10, 10]", tuned_alpha), rows
            for link in ("2", "3", "4"):  # the moving links' step metrics, both sides numbers
                a, b = rows[f"link {link} RMS error [deg]"]
                assert float(a) > 0 and float(b) > 0, (link, a, b)
            api_rows = call(f"{api}/api/recordings/compare?a={thesis}&b={tuned}")["rows"]
            assert [r["metric"] for r in api_rows] == list(rows)  # the page shows what the API answers
            page.locator("#estop").click(trial=True)  # the comparison leaves the e-stop within reach
            page.locator("#compare-dialog").screenshot(path=str(shots / "recordings-compare.png"))
            # the 3D view renders in software all the time (about a core): rerun's viewer gets the CPU
            page.evaluate("document.getElementById('viser').remove()")

            if for_the_docs():
                # one run in rerun, laid out by its blueprint (the arm and its goal ghost, tracking per
                # joint), for the docs only: opening one run is the first test's, the blueprint's
                # content test_recording_blueprint's, and another software-rendered load costs a minute
                page.locator(f'#recordings tr[data-name="{thesis}"] button.open-rerun').click()
                link = page.locator("#rerun-open a", has_text=thesis)
                link.wait_for(state="visible", timeout=120_000)
                viewer.goto(link.get_attribute("href"))
                viewer.bring_to_front()
                drawn(viewer, shots / "rerun-blueprint-king-louie.png")

            # both runs in rerun, on a shared timeline
            page.locator("#compare-open").click()
            link = page.locator("#rerun-open a", has_text="compare-")
            link.wait_for(state="visible", timeout=120_000)
            url = link.get_attribute("href")
            assert url.startswith("http://127.0.0.1:")
            viewer.goto(url)
            viewer.bring_to_front()
            drawn(viewer, shots / "rerun-compare.png")
        finally:
            viewer.close()
            page.close()
        assert not any(p.name.startswith("compare-") for p in tmp_path.iterdir())  # not in the recordings folder
        assert served.interrupt() == 0, served.output()
    for name in SHOTS if for_the_docs() else ("recordings-compare.png", "rerun-compare.png"):
        assert (shots / name).stat().st_size > 50_000, name
