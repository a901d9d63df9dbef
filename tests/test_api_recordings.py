"""The recordings API (console.api_recordings): list, inspect, download and delete the console's
recordings, never a file outside the recordings folder, never the one being written; and open one
in rerun's web viewer, which serves its page on 127.0.0.1."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from conftest import wait_until
from console.app import create_app
from console.recording import recording_metrics
from console.runtime import Runtime


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A recording grub console (API in-process): one finished run (ct-mpc) and the current one (fs-mpc)."""
    folder = tmp_path_factory.mktemp("recordings")
    with Runtime("grub", warm_up=False, record=True, recordings_dir=folder) as rt:
        app = create_app(rt, None)
        with TestClient(app) as client:
            wait_until(lambda: rt.recorder.status().rows_written > 100, "rows of the first run")
            first = rt.recorder.current_name()
            rt.set_controller("fs-mpc")
            wait_until(lambda: (n := rt.recorder.current_name()) and n != first and
                       rt.recorder.live_metrics()["samples"] > 30, "the second run's file")
            yield client, rt, folder, first
        app.state.rerun_viewer.close()


def test_the_list_has_both_runs_newest_first_with_size_duration_and_the_current_flag(served) -> None:
    client, rt, folder, first = served
    answer = client.get("/api/recordings")
    assert answer.status_code == 200
    doc = answer.json()
    assert doc["recording"] is True and doc["directory"] == str(folder)
    names = [r["name"] for r in doc["recordings"]]
    current = rt.recorder.current_name()
    assert doc["current"] == current and names[0] == current and first in names
    by_name = {r["name"]: r for r in doc["recordings"]}
    old = by_name[first]
    assert old["current"] is False and by_name[current]["current"] is True
    assert (old["plant"], old["controller"], old["label"]) == ("grub", "ct-mpc", "live")
    assert old["size_bytes"] == (folder / first).stat().st_size
    assert old["duration_s"] > 0.3 and old["samples"] > 100
    assert by_name[current]["controller"] == "fs-mpc" and by_name[current]["duration_s"] > 0


def test_detail_gives_the_summary_and_the_metrics_recomputed_from_the_file(served) -> None:
    client, _rt, folder, first = served
    doc = client.get(f"/api/recordings/{first}").json()
    again = recording_metrics(folder / first)
    assert doc["meta"]["controller"] == "ct-mpc" and doc["current"] is False
    assert doc["samples"] == again["samples"] and doc["joints"] == again["joints"]
    assert "plant/q_deg" in doc["entities"] and doc["goal_kind"] == "none"


def test_current_gives_the_live_run_and_its_metrics(served) -> None:
    client, rt, _folder, _first = served
    doc = client.get("/api/recordings/current").json()
    assert doc["recording"] and doc["name"] == rt.recorder.current_name()
    assert (doc["plant"], doc["controller"]) == ("grub", "fs-mpc")
    assert doc["rows_written"] > 0 and doc["write_errors"] == 0
    assert doc["metrics"]["samples"] > 0 and set(doc["metrics"]["joints"]) == {"grub_joint"}


def test_download_gives_the_file_itself(served) -> None:
    client, _rt, folder, first = served
    answer = client.get(f"/api/recordings/{first}/download")
    assert answer.status_code == 200
    assert answer.content == (folder / first).read_bytes()
    assert first in answer.headers["content-disposition"]


def test_the_recording_being_written_cannot_be_deleted(served) -> None:
    client, rt, folder, _first = served
    current = rt.recorder.current_name()
    answer = client.delete(f"/api/recordings/{current}")
    assert answer.status_code == 409, answer.text
    assert "being written" in answer.json()["detail"]
    assert (folder / current).is_file()


def test_delete_removes_a_finished_recording_and_a_missing_one_is_404(served) -> None:
    client, _rt, folder, _first = served
    spare = folder / "20260101-000000-grub-ct-mpc.rrd"
    spare.write_bytes((folder / _first).read_bytes())
    answer = client.delete(f"/api/recordings/{spare.name}")
    assert answer.status_code == 200 and answer.json() == {"name": spare.name, "deleted": True}
    assert not spare.exists()
    assert client.delete(f"/api/recordings/{spare.name}").status_code == 404
    assert client.get("/api/recordings/no-such-run.rrd").status_code == 404


@pytest.mark.parametrize("name", [
    "..%2F..%2Fetc%2Fpasswd",          # ../../etc/passwd, encoded
    "%2e%2e%2f%2e%2e%2fsecret.rrd",   # ../../secret.rrd, every character encoded
    "%2e%2e",                          # ..
    "..secret.rrd",                    # '..' inside a name
    "%2Fetc%2Fpasswd",                 # an absolute path
    ".hidden.rrd",                     # a hidden file
    "a%00b.rrd",                       # a NUL byte
    "x" * 200 + ".rrd",                # too long
    "C:%5Cwindows%5Cwin.ini",          # a Windows path
])
def test_names_that_leave_the_folder_are_refused(served, name: str) -> None:
    client, _rt, folder, _first = served
    secret = folder.parent / "secret.rrd"
    secret.write_bytes(b"outside the recordings folder")
    for method, path in (("GET", f"/api/recordings/{name}"), ("GET", f"/api/recordings/{name}/download"),
                         ("DELETE", f"/api/recordings/{name}"), ("POST", f"/api/recordings/{name}/open")):
        answer = client.request(method, path)
        assert 400 <= answer.status_code < 500, (method, path, answer.status_code, answer.text)
        assert answer.content != secret.read_bytes()
    assert secret.read_bytes() == b"outside the recordings folder"  # untouched


def test_a_symlink_out_of_the_folder_is_refused_and_not_listed(served) -> None:
    client, _rt, folder, _first = served
    outside = folder.parent / "outside.rrd"
    outside.write_bytes(b"not yours")
    link = folder / "20260101-000001-grub-ct-mpc.rrd"
    os.symlink(outside, link)
    try:
        for method, path in (("GET", f"/api/recordings/{link.name}/download"),
                             ("DELETE", f"/api/recordings/{link.name}")):
            answer = client.request(method, path)
            assert answer.status_code == 422, answer.text
            assert "outside" in answer.json()["detail"]
        assert link.name not in [r["name"] for r in client.get("/api/recordings").json()["recordings"]]
        assert outside.read_bytes() == b"not yours"
    finally:
        link.unlink()


def test_open_starts_rerun_s_web_viewer_on_loopback_and_the_next_open_replaces_it(served) -> None:
    client, _rt, _folder, first = served
    answer = client.post(f"/api/recordings/{first}/open")
    assert answer.status_code == 200, answer.text
    doc = answer.json()
    url = httpx.URL(doc["url"])
    assert url.host == "127.0.0.1" and url.port == doc["viewer_port"]
    assert url.params["url"] == f"rerun+http://127.0.0.1:{doc['grpc_port']}/proxy"
    page = httpx.get(doc["url"], timeout=10)
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert "<title>Rerun Viewer</title>" in page.text  # rerun's bundled web viewer
    viewer = client.app.state.rerun_viewer
    first_pid = viewer.pid
    again = client.post(f"/api/recordings/{first}/open").json()
    assert viewer.pid not in (None, first_pid)
    assert httpx.get(again["url"], timeout=10).status_code == 200
    with pytest.raises(ProcessLookupError):  # the first one is gone (stopped and reaped)
        os.kill(first_pid, 0)
    second_pid = viewer.pid
    viewer.close()
    assert viewer.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(second_pid, 0)
    with pytest.raises(httpx.ConnectError):  # and its ports are closed
        httpx.get(again["url"], timeout=5)


def test_the_api_lists_recordings_of_a_console_that_does_not_record(tmp_path: Path) -> None:
    (tmp_path / "20260101-000000-grub-ct-mpc.rrd").write_bytes(b"garbage")
    with Runtime("grub", warm_up=False, recordings_dir=tmp_path) as rt, TestClient(create_app(rt, None)) as client:
        doc = client.get("/api/recordings").json()
        assert doc["recording"] is False and doc["current"] is None
        [row] = doc["recordings"]
        assert row["error"] and row["duration_s"] is None  # unreadable: listed with the reason
        assert client.get("/api/recordings/current").json()["recording"] is False
        assert client.get(f"/api/recordings/{row['name']}").status_code == 422


def test_the_viewer_outlives_the_request_thread_that_opened_it(served) -> None:
    """The server's worker threads come and go; the viewer must not die with the one that opened it."""
    client, _rt, _folder, first = served
    answers: list = []
    opener = threading.Thread(target=lambda: answers.append(client.post(f"/api/recordings/{first}/open").json()))
    opener.start()
    opener.join(timeout=60)
    assert answers and "url" in answers[0], answers
    viewer = client.app.state.rerun_viewer
    try:
        wait_until(lambda: not opener.is_alive(), "the opening thread to end")
        time.sleep(1.0)
        assert viewer.pid is not None
        assert httpx.get(answers[0]["url"], timeout=10).status_code == 200
    finally:
        viewer.close()


# -- two recordings compared ------------------------------------------------------------------------


def test_compare_answers_both_runs_metrics_row_by_row(served) -> None:
    client, rt, folder, first = served
    current = rt.recorder.current_name()
    answer = client.get("/api/recordings/compare", params={"a": first, "b": current})
    assert answer.status_code == 200, answer.text
    doc = answer.json()
    assert (doc["a"], doc["b"]) == (first, current)
    rows = {r["metric"]: (r["a"], r["b"]) for r in doc["rows"]}
    assert rows["controller"] == ("ct-mpc", "fs-mpc") and rows["plant"] == ("grub", "grub")
    assert rows["weight alpha at start"][0] == rows["weight alpha at start"][1]  # the same weights
    a_rms = recording_metrics(folder / first)["joints"]["grub_joint"]
    assert rows["RMS tracking error grub_joint [deg]"][0] == pytest.approx(a_rms)  # what `show` recomputes
    assert rows["step time median [us]"][0] > 0 and rows["deadline misses"][0] >= 0


@pytest.mark.parametrize("query, status", [
    ({"a": "..%2Fx.rrd", "b": "y.rrd"}, 422),  # not a plain name
    ({"a": "20200101-000000-none.rrd", "b": "y.rrd"}, 404),  # no such recording
    ({"a": "SAME"}, 422),  # one recording with itself
])
def test_compare_refuses_what_it_cannot_compare(served, query: dict, status: int) -> None:
    client, _rt, _folder, first = served
    params = {k: first if v == "SAME" else v for k, v in query.items()}
    if "b" not in params:
        params["b"] = first
    answer = client.get("/api/recordings/compare", params=params)
    assert answer.status_code == status, answer.text
    assert isinstance(answer.json()["detail"], str)


def test_compare_open_writes_both_runs_into_one_file_outside_the_folder_and_opens_it(served) -> None:
    from rerun.chunk import RrdReader

    client, rt, folder, first = served
    current = rt.recorder.current_name()
    before = sorted(p.name for p in folder.iterdir())
    answer = client.post("/api/recordings/compare/open", json={"a": first, "b": current, "label_a": "ct",
                                                              "label_b": "fs"})
    assert answer.status_code == 200, answer.text
    doc = answer.json()
    try:
        assert httpx.get(doc["url"], timeout=10).status_code == 200
        assert doc["name"] == f"compare-{Path(first).stem}--{Path(current).stem}.rrd"
        path = client.app.state.rerun_viewer.path
        assert path.name == doc["name"] and path.parent != folder
        entities = {c.entity_path for c in RrdReader(str(path)).stream()}
        assert {"/A/plant/q_deg", "/B/plant/q_deg", "/compare/metrics"} <= entities
    finally:
        client.app.state.rerun_viewer.close()
    assert sorted(p.name for p in folder.iterdir()) == before  # nothing written into the recordings folder
    bad = client.post("/api/recordings/compare/open", json={"a": first, "b": current, "label_a": "<script>"})
    assert bad.status_code == 422
