"""`softarm serve` as an operator runs it: URLs printed, Ctrl-C and SIGTERM stop it cleanly."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import urllib.request

import pytest

from conftest import REPO_ROOT, free_port, get_json, port_is_free
from console.cli import build_parser


def test_serve_prints_its_urls_and_stops_on_ctrl_c(start_serve) -> None:
    with start_serve("--plant", "grub") as served:
        console_url = served.wait_for_line(r"operator page:\s+(\S+)").group(1)
        viser_url = served.wait_for_line(r"3D view:\s+(\S+)").group(1)
        assert console_url == f"http://127.0.0.1:{served.api_port}/?token={served.token}"  # a new token each start
        assert len(served.token) >= 32
        assert viser_url == f"http://127.0.0.1:{served.viser_port}"
        health = get_json(f"{served.base_url}/api/health")
        assert health["status"] == "ok"
        assert health["plant"] == "grub"
        assert health["viser_url"] == viser_url
        with urllib.request.urlopen(viser_url, timeout=10) as response:
            assert response.status == 200  # viser serves its client

        assert served.interrupt(timeout_s=15) == 0, served.output()
        assert "Traceback" not in served.output()
        assert port_is_free(served.api_port)
        assert port_is_free(served.viser_port)


def test_serve_stops_on_sigterm(start_serve) -> None:
    with start_serve() as served:
        served.wait_for_line(r"operator page:")
        assert get_json(f"{served.base_url}/api/health")["plant"] == "king-louie"  # the default
        served.proc.send_signal(signal.SIGTERM)
        assert served.proc.wait(timeout=15) == 0, served.output()
        assert port_is_free(served.api_port)
        assert port_is_free(served.viser_port)


def test_a_busy_viser_port_moves_viser_to_the_next_free_one(start_serve) -> None:
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        taken = squatter.getsockname()[1]
        with start_serve(viser_port=taken) as served:
            viser_url = served.wait_for_line(r"3D view:\s+(\S+)").group(1)
            actual = int(viser_url.rsplit(":", 1)[1])
            assert actual != taken
            assert get_json(f"{served.base_url}/api/health")["viser_url"] == viser_url
            assert served.interrupt() == 0, served.output()
            assert port_is_free(actual)


def test_a_busy_api_port_fails_with_a_clear_message() -> None:
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        taken = squatter.getsockname()[1]
        viser_port = free_port()
        result = subprocess.run(
            [sys.executable, "-m", "console.cli", "serve", "--port", str(taken),
             "--viser-port", str(viser_port)],
            cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
        )
    assert result.returncode == 1
    assert f"127.0.0.1:{taken}" in result.stderr
    assert "--port" in result.stderr
    assert "Traceback" not in result.stderr
    assert port_is_free(viser_port)  # nothing else was started


def test_unknown_plant_is_refused_by_the_cli() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "console.cli", "serve", "--plant", "pr2"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "pr2" in result.stderr and "king-louie" in result.stderr


def test_the_cli_offers_the_console_s_controller_modes_and_starts_on_ct_mpc() -> None:
    from console.control import DEFAULT_MODE

    serve = build_parser().parse_args(["serve"])
    assert serve.controller == DEFAULT_MODE == "ct-mpc"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--controller", "nl-ctl"])  # experiments only: slower than a period


def test_the_cli_s_record_rate_choices_are_the_recorder_s() -> None:
    from console.cli import RECORD_RATE_CHOICES
    from console.recorder import RECORD_RATES

    assert RECORD_RATE_CHOICES == RECORD_RATES  # typed there to keep `softarm --help` free of numpy


def test_unknown_controller_is_refused_by_the_cli() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "console.cli", "serve", "--controller", "pid"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "pid" in result.stderr and "ct-mpc" in result.stderr and "open-loop" in result.stderr


def test_serve_records_at_the_rate_asked_and_applies_its_retention_policy(start_serve, tmp_path) -> None:
    import os
    import time

    from conftest import wait_until

    old = tmp_path / "20200101-000000-grub-ct-mpc.rrd"  # a live recording of 8 days ago
    old.write_bytes(b"x" * 1000)
    eight_days_ago = time.time() - 8 * 86400
    os.utime(old, (eight_days_ago, eight_days_ago))
    kept = tmp_path / "experiments" / "old.rrd"  # not a live recording: never a candidate
    kept.parent.mkdir()
    kept.write_bytes(b"x")
    os.utime(kept, (eight_days_ago, eight_days_ago))
    with start_serve("--plant", "grub", "--recordings-dir", str(tmp_path), "--record-rate", "physics",
                     "--keep-recordings-days", "7") as served:
        line = served.wait_for_line(r"recordings:\s+(.+)").group(1)
        assert "physics step" in line and "at most 7 days old" in line, line
        current = wait_until(lambda: (c := get_json(f"{served.base_url}/api/recordings/current"))["name"] and c,
                             "the first recording")
        assert current["record_rate"] == "physics" and current["retention"] == "at most 7 days old"
        wait_until(lambda: not old.exists(), "the 8-day-old recording removed")
        removed = get_json(f"{served.base_url}/api/recordings/current")
        assert removed["removed_files"] == 1 and removed["last_removed"] == [old.name]
        assert served.interrupt() == 0, served.output()
    assert kept.exists()


def test_a_bad_retention_option_is_refused_before_anything_starts() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "console.cli", "serve", "--keep-recordings-gb", "-1"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "--keep-recordings-gb" in result.stderr and "positive" in result.stderr
    assert "Traceback" not in result.stderr
