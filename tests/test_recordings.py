"""`softarm recordings list|show`: recordings read back without the server, and
the metrics recomputed from a recording equal the ones computed live."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT
from console.cli import main
from console.experiments.runner import run_experiment
from console.experiments.schema import load_experiment
from console.recording import RecordingError, list_recordings, recording_metrics, recording_summary


@pytest.fixture(scope="module")
def experiment_dir(tmp_path_factory) -> Path:
    """A short King Louie step experiment written under ``<tmp>/experiments/king-louie-steps``."""
    root = tmp_path_factory.mktemp("recordings")
    out = root / "experiments" / "king-louie-steps"
    experiment = load_experiment("king-louie-steps", ["duration_s=2", "goal.hold_s=1", "goal.n_steps=2"])
    run_experiment(experiment, out)
    return out


def _close(live, recomputed, key: str) -> bool:
    """Equal: angles to 1e-9 relative; times (``*_s``) to 10 ns, since rerun's timeline
    keeps integer nanoseconds (each sample time is within 1 ns of the live one)."""
    if live is None or recomputed is None:
        return live is recomputed
    if isinstance(live, int) and not isinstance(live, bool):
        return live == recomputed
    if key.endswith("_s"):
        return abs(live - recomputed) <= 1e-8
    return math.isclose(live, recomputed, rel_tol=1e-9, abs_tol=1e-12)


def test_metrics_recomputed_from_a_recording_equal_the_live_ones(experiment_dir: Path) -> None:
    doc = json.loads((experiment_dir / "metrics.json").read_text())
    assert doc["runs"]
    for run in doc["runs"]:
        recomputed = recording_metrics(experiment_dir / run["recording"])
        assert recomputed["goal_kind"] == "steps"
        assert recomputed["links"].keys() == run["links"].keys()
        for link, live in run["links"].items():
            again = recomputed["links"][link]
            assert again.keys() == live.keys(), link
            for key, value in live.items():
                assert _close(value, again[key], key), (run["label"], link, key, value, again[key])


def test_summary_has_meta_duration_samples_and_entities(experiment_dir: Path) -> None:
    summary = recording_summary(experiment_dir / "ct-mpc.rrd")
    assert summary["meta"]["plant"] == "king-louie"
    assert summary["meta"]["controller"] == "ct-mpc"
    assert summary["samples"] == 600  # 2 s at 300 Hz
    assert summary["duration_s"] == pytest.approx(2.0 - 1 / 300, abs=1e-6)
    assert summary["entities"]["plant/q_deg"]["columns"] == 4
    assert summary["entities"]["command/u"]["columns"] == 8
    assert summary["entities"]["controller/step_time_us"]["columns"] == 1


def test_list_finds_the_recordings_with_their_duration(experiment_dir: Path, capsys) -> None:
    root = experiment_dir.parent.parent
    rows = list_recordings(root)
    doc = json.loads((experiment_dir / "metrics.json").read_text())
    expected = {f"experiments/king-louie-steps/{run['recording']}" for run in doc["runs"]}
    assert {r["path"] for r in rows} == expected
    mtimes = [r["mtime"] for r in rows]
    assert mtimes == sorted(mtimes, reverse=True)  # newest first
    for row in rows:
        assert row["error"] is None
        assert row["duration_s"] == pytest.approx(2.0 - 1 / 300, abs=1e-6)
        assert row["plant"] == "king-louie"
    assert main(["recordings", "list", str(root)]) == 0
    out = capsys.readouterr().out
    for path in expected:
        assert path in out
    assert "2.00 s" in out and "kB" in out and "king-louie" in out


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "console.cli", "recordings", *args],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120,
    )


def test_show_prints_the_per_link_rms(experiment_dir: Path) -> None:
    run = json.loads((experiment_dir / "metrics.json").read_text())["runs"][0]
    result = _cli("show", str(experiment_dir / run["recording"]))
    assert result.returncode == 0, result.stderr
    assert "plant/q_deg" in result.stdout and "samples:" in result.stdout
    for link, metrics in run["links"].items():
        assert f"{metrics['rms_error_deg']:9.3f}" in result.stdout, (link, result.stdout)
    from controllers.metrics import LINK_METRIC_NAMES, metric_heading

    for name in LINK_METRIC_NAMES:  # every metric of the catalog, under the heading the experiments print
        assert metric_heading(name) in result.stdout, name

    result = _cli("show", "--json", str(experiment_dir / run["recording"]))
    assert result.returncode == 0, result.stderr
    shown = json.loads(result.stdout)
    assert shown["meta"]["label"] == run["label"]
    for link, metrics in run["links"].items():
        assert shown["links"][link]["rms_error_deg"] == pytest.approx(metrics["rms_error_deg"], rel=1e-9)


def test_a_file_that_is_not_a_recording_is_refused(experiment_dir: Path, tmp_path: Path) -> None:
    for bad in (experiment_dir / "metrics.json", tmp_path / "garbage.rrd", tmp_path / "missing.rrd"):
        if bad.name == "garbage.rrd":
            bad.write_bytes(b"not a recording at all")
        with pytest.raises(RecordingError):
            recording_summary(bad)
        result = _cli("show", str(bad))
        assert result.returncode == 2, result.stdout
        assert "Traceback" not in result.stderr
        assert str(bad) in result.stderr
        assert "no such file" in result.stderr or "not a rerun recording" in result.stderr


def test_an_unreadable_file_is_listed_as_unreadable(tmp_path: Path, capsys) -> None:
    (tmp_path / "broken.rrd").write_bytes(b"junk")
    [row] = list_recordings(tmp_path)
    assert row["path"] == "broken.rrd" and row["error"]
    assert main(["recordings", "list", str(tmp_path)]) == 0
    assert "unreadable" in capsys.readouterr().out


def test_missing_and_empty_directories(tmp_path: Path) -> None:
    result = _cli("list", str(tmp_path / "nowhere"))
    assert result.returncode == 2
    assert "no such directory" in result.stderr and "Traceback" not in result.stderr
    result = _cli("list", str(tmp_path))
    assert result.returncode == 0
    assert result.stdout.strip() == f"no recordings (.rrd) under {tmp_path}"


def test_a_writer_killed_between_two_series_leaves_metrics_of_the_rows_both_have(
    experiment_dir: Path, monkeypatch
) -> None:
    """A SIGKILL between the last chunks of plant/q_deg and goal/q_deg leaves the angle
    series longer: the metrics are those of the common rows; series that disagree on
    their sample times are still refused."""
    import console.recording as recording

    path = experiment_dir / json.loads((experiment_dir / "metrics.json").read_text())["runs"][0]["recording"]
    read = recording._read_chunks
    whole = recording_metrics(path)

    def cut(drop_goal_rows: int, shift: bool = False):
        def reader(p):
            got = read(p)
            t, v = recording._joined(got.series["goal/q_deg"])
            got.series = {**got.series,
                          "goal/q_deg": [(t[:-drop_goal_rows] + (1 if shift else 0), v[:-drop_goal_rows])]}
            return got
        return reader

    monkeypatch.setattr(recording, "_read_chunks", cut(1))
    cut_off = recording_metrics(path)
    assert cut_off["links"].keys() == whole["links"].keys()
    for link in whole["links"]:  # one sample fewer than 600: the RMS hardly moves
        assert cut_off["links"][link]["rms_error_deg"] == pytest.approx(whole["links"][link]["rms_error_deg"], rel=1e-2)
    monkeypatch.setattr(recording, "_read_chunks", cut(1, shift=True))
    with pytest.raises(RecordingError, match="not sampled together"):
        recording_metrics(path)
