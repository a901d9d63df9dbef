"""The wheel a newcomer installs: everything in it, and it runs installed.

``pip install .`` (what a wheel or an index install does) once installed without error and
then died on ``softarm --help``: the package list in pyproject.toml had left out
``console.tuning``, and only ``pip install -e`` (what the other tests run) worked. Here the
wheel is built from the working tree's files, as a fresh clone has them (git's tracked and
untracked, not ignored, files; no build outputs, no ``__pycache__``), once for the module:

- it holds every file of the packages' folders, Python and data alike (URDFs, hardware
  examples, experiment and tuning-space TOMLs, the demos' goal scripts, the operator page),
  and nothing else;
- installed into a fresh virtual environment with the pinned versions (``pip install -c
  constraints.txt softarm-*.whl``: the package index and pip's cache, nothing else), away from
  the checkout, ``softarm --version``, ``--help``, ``experiment --list`` and a short experiment
  run, and a ``softarm serve`` answers ``GET /api/health``, serves the operator page and lists
  the shipped demos and tuning spaces.

The environment is built once (about a minute, 2.4 GB) and removed at the end.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import urllib.request
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import REPO_ROOT, free_port

PACKAGE_DIRS = ("plant", "controllers", "console", "web")
"""The folders whose files the wheel ships (pyproject.toml's package discovery)."""
VERSION = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]["version"]


def _tree_files() -> list[str]:
    """The working tree's files as git sees them (tracked and untracked, not ignored), that exist."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                         cwd=REPO_ROOT, capture_output=True, check=True).stdout.decode()
    return sorted(f for f in out.split("\0") if f and (REPO_ROOT / f).is_file())


def _clean_env() -> dict[str, str]:
    """The environment for the installed ``softarm``: nothing pointing at the checkout or its venv."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("SOFTARM_TOKEN", None)
    return env


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``softarm-<version>-py3-none-any.whl``, built by pip from a copy of the working tree."""
    src = tmp_path_factory.mktemp("src")
    for name in _tree_files():
        target = src / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO_ROOT / name, target)
    dist = tmp_path_factory.mktemp("dist")
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(dist), str(src)],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout + build.stderr
    (built,) = dist.glob("softarm-*.whl")
    assert built.name == f"softarm-{VERSION}-py3-none-any.whl"
    return built


@pytest.fixture(scope="module")
def softarm(wheel: Path) -> Iterator[Path]:
    """The ``softarm`` executable of a fresh virtual environment with the wheel installed
    (``pip install -c constraints.txt``), removed afterwards."""
    with tempfile.TemporaryDirectory(prefix="softarm-wheel-venv-") as root:
        venv = Path(root) / "venv"
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
        install = subprocess.run(
            [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
             "-c", str(REPO_ROOT / "constraints.txt"), str(wheel)],
            capture_output=True, text=True, timeout=1500, env=_clean_env(), cwd=root,
        )
        assert install.returncode == 0, install.stdout[-5000:] + install.stderr[-5000:]
        yield venv / "bin" / "softarm"


def _run(softarm: Path, *args: str, cwd: Path, timeout_s: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([str(softarm), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout_s,
                          env=_clean_env())


def test_the_wheel_holds_every_file_of_the_packages_and_nothing_else(wheel: Path) -> None:
    shipped = {f for f in _tree_files() if f.split("/", 1)[0] in PACKAGE_DIRS}
    assert any(f.startswith("console/tuning/spaces/") for f in shipped)  # the files once left out
    with zipfile.ZipFile(wheel) as z:
        names = {n for n in z.namelist() if not n.startswith(f"softarm-{VERSION}.dist-info/")}
        entry_points = z.read(f"softarm-{VERSION}.dist-info/entry_points.txt").decode()
    missing = sorted(shipped - names)
    assert not missing, f"pyproject.toml leaves these out of the wheel: {missing}"
    assert sorted(names - shipped) == []  # no tests, docs, build outputs or caches
    assert "softarm = console.cli:main" in entry_points


def test_the_installed_wheel_runs_the_cli_and_an_experiment(softarm: Path, tmp_path: Path) -> None:
    python = softarm.parent / "python"
    where = subprocess.run([str(python), "-c", "import console, plant, controllers, web; print(console.__file__)"],
                           cwd=tmp_path, capture_output=True, text=True, env=_clean_env(), timeout=120)
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(softarm.parents[1])  # the wheel's, not the checkout's

    version = _run(softarm, "--version", cwd=tmp_path)
    assert (version.returncode, version.stdout.strip()) == (0, f"softarm {VERSION}"), version.stderr

    helped = _run(softarm, "--help", cwd=tmp_path)
    assert helped.returncode == 0, helped.stderr
    for command in ("serve", "experiment", "bench", "recordings", "emulate-hardware", "tune"):
        assert command in helped.stdout

    listed = _run(softarm, "experiment", "--list", cwd=tmp_path)
    assert listed.returncode == 0, listed.stderr
    shipped = sorted(p.stem for p in (REPO_ROOT / "console" / "experiments" / "named").glob("*.toml"))
    assert sorted(line.split()[0] for line in listed.stdout.splitlines()) == shipped

    out = tmp_path / "steps"
    ran = _run(softarm, "experiment", "king-louie-steps", "--set", "duration_s=2", "--out", str(out), "--no-record",
               cwd=tmp_path)
    assert ran.returncode == 0, ran.stdout[-3000:] + ran.stderr[-3000:]
    assert "CT-MPC" in ran.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["experiment"] == "king-louie-steps" and metrics["runs"]
    assert all(run["links"]["2"]["rms_error_deg"] > 0 for run in metrics["runs"])
    assert (out / "responses.png").stat().st_size > 10_000


def test_the_installed_wheel_serves_the_console(softarm: Path, tmp_path: Path) -> None:
    api_port, viser_port = free_port(), free_port()
    while viser_port == api_port:
        viser_port = free_port()
    proc = subprocess.Popen(
        [str(softarm), "serve", "--plant", "grub", "--no-token", "--port", str(api_port),
         "--viser-port", str(viser_port), "--recordings-dir", str(tmp_path / "recordings")],
        cwd=tmp_path, env=_clean_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    printed: list[str] = []
    try:
        deadline = time.monotonic() + 180
        while not any(re.search(r"operator page:\s+http://127\.0\.0\.1:\d+/", line) for line in printed):
            assert proc.poll() is None or not lines.empty(), "softarm serve exited:\n" + "".join(printed)
            assert time.monotonic() < deadline, "softarm serve printed no operator page:\n" + "".join(printed)
            try:
                printed.append(lines.get(timeout=0.5))
            except queue.Empty:
                pass
        base = f"http://127.0.0.1:{api_port}"

        def get(path: str) -> bytes:
            with urllib.request.urlopen(base + path, timeout=30) as response:
                assert response.status == 200
                return response.read()

        health = json.loads(get("/api/health"))
        assert health["status"] == "ok" and health["plant"] == "grub"
        assert b"<html" in get("/").lower()  # the operator page, from the wheel's web/
        assert get("/web/app.js")
        demos = json.loads(get("/api/goal/demos"))
        assert [d["name"] for d in demos] == ["pick-and-place"]  # console/demos/, from the wheel
        spaces = json.loads(get("/api/tuning/spaces"))
        assert {s["name"] for s in spaces} == {p.stem for p in (REPO_ROOT / "console/tuning/spaces").glob("*.toml")}
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
