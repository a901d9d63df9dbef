"""Retention of live recordings (console.retention): the policy keeps the newest N GB or N days,
never the file being written, never anything but the console's own live recordings; the live
recorder applies it when a run starts and every minute after, logs what it removed and notes it
in the current recording. Pure logic on file lists with an injected clock: no sleeps."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from console.recorder import RunRecorder, RunSpec
from console.retention import (
    LIVE_NAME, RecordingFile, RetentionPolicy, apply_retention, list_live_recordings, plan_removals,
)

NOW = 1_800_000_000.0  # an injected wall clock, s since the epoch
DAY = 86400.0
MB = 1_000_000


def f(name: str, mb: float, days_old: float) -> RecordingFile:
    return RecordingFile(name, int(mb * MB), NOW - days_old * DAY)


def names(files) -> list[str]:
    return [x.name for x in files]


def test_the_newest_recordings_within_the_size_budget_are_kept_and_every_older_one_goes() -> None:
    files = [f("a", 400, 5), f("b", 400, 4), f("c", 400, 3), f("d", 100, 2), f("e", 400, 1)]
    policy = RetentionPolicy(max_bytes=1000 * MB)
    # newest first: e 400, d 500, c 900 (kept), b 1300 (over: goes), and a, older, too,
    # even though a small old file might have fit: "the newest N GB", not a packing
    assert names(plan_removals(files, policy, NOW)) == ["a", "b"]
    assert plan_removals(files, RetentionPolicy(max_bytes=2000 * MB), NOW) == []


def test_recordings_older_than_the_age_limit_go() -> None:
    files = [f("old", 1, 8.5), f("week", 1, 6.9), f("new", 1, 0.1)]
    assert names(plan_removals(files, RetentionPolicy(max_age_s=7 * DAY), NOW)) == ["old"]
    both = RetentionPolicy(max_bytes=int(1.5 * MB), max_age_s=7 * DAY)  # both limits: either removes
    assert names(plan_removals(files, both, NOW)) == ["old", "week"]


def test_the_recording_being_written_is_never_removed_but_counts_against_the_budget() -> None:
    files = [f("older", 100, 3), f("current", 900, 10)]  # a day-long run: old by mtime... and huge
    policy = RetentionPolicy(max_bytes=950 * MB, max_age_s=1 * DAY)
    removed = plan_removals(files, policy, NOW, protected={"current"})
    assert names(removed) == ["older"]  # the current one stays; its 900 MB leave no room for more
    # files another console may be writing (modified within busy_s) stay too
    busy = [f("other-console", 500, 10 / DAY), f("old", 500, 3)]
    assert names(plan_removals(busy, RetentionPolicy(max_bytes=100 * MB), NOW, busy_s=60.0)) == ["old"]


def test_the_policy_of_the_serve_options() -> None:
    assert RetentionPolicy.from_options(None, None) is None  # nothing asked: keep everything
    policy = RetentionPolicy.from_options(keep_gb=10, keep_days=7)
    assert policy == RetentionPolicy(max_bytes=10 * 1000 * MB, max_age_s=7 * DAY)
    assert policy.describe() == "the newest 10 GB, at most 7 days old"
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            RetentionPolicy.from_options(keep_gb=bad)
        with pytest.raises(ValueError):
            RetentionPolicy.from_options(keep_days=bad)


def _touch(path: Path, size: int, mtime_s: float) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\0" * size)
    os.utime(path, (mtime_s, mtime_s))
    return path


def test_only_the_console_s_own_live_recordings_are_candidates(tmp_path: Path) -> None:
    old = NOW - 30 * DAY
    live = _touch(tmp_path / "20260101-120000-grub-ct-mpc.rrd", 10, old)
    again = _touch(tmp_path / "20260101-120000-grub-ct-mpc-2.rrd", 10, old)
    kept = [
        _touch(tmp_path / "thesis-vs-tuned.rrd", 10, old),  # saved here under a name of one's own
        _touch(tmp_path / "experiments" / "king-louie-steps" / "20260101-120000-x.rrd", 10, old),
        _touch(tmp_path / "theta" / "20260101-120000-a.json", 10, old),
        _touch(tmp_path / "20260101-120000-notes.txt", 10, old),
    ]
    (tmp_path / "20260101-130000-link-grub.rrd").symlink_to(kept[0])  # a link: not ours to remove
    assert sorted(names(list_live_recordings(tmp_path))) == sorted([live.name, again.name])
    removed = apply_retention(tmp_path, RetentionPolicy(max_age_s=DAY), NOW)
    assert sorted(names(removed)) == sorted([live.name, again.name])
    assert not live.exists() and not again.exists()
    assert all(p.exists() for p in kept) and (tmp_path / "20260101-130000-link-grub.rrd").is_symlink()
    assert LIVE_NAME.fullmatch("20261218-101840-king-louie-ct-mpc.rrd")


def test_a_file_that_cannot_be_removed_is_skipped_and_the_rest_go(tmp_path: Path) -> None:
    a = _touch(tmp_path / "20260101-120000-grub-ct-mpc.rrd", 10, NOW - 9 * DAY)
    b = _touch(tmp_path / "20260102-120000-grub-ct-mpc.rrd", 10, NOW - 8 * DAY)

    def remove(path: Path) -> None:
        if path == a:
            raise PermissionError("read-only")
        path.unlink()

    assert names(apply_retention(tmp_path, RetentionPolicy(max_age_s=DAY), NOW, remove=remove)) == [b.name]
    assert a.exists() and not b.exists()


# -- in the live recorder ------------------------------------------------------------------


class Clock:
    """A wall clock the test moves."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def append(rec: RunRecorder, t0: float, n: int = 30) -> None:
    for k in range(n):
        rec.append(t0 + k / 300.0, np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(2),
                   100.0, 50.0, 0.0)


def test_the_recorder_removes_old_recordings_when_a_run_starts_and_every_period_after(tmp_path: Path) -> None:
    from test_live_recording import texts_of

    clock = Clock(time.time())
    old = [_touch(tmp_path / f"2026010{k}-120000-grub-ct-mpc.rrd", 2 * MB, clock.t - age * DAY)
           for k, age in enumerate((9.5, 9.0, 8.5 - 10.0 / DAY), start=1)]  # the third: 10 s within
    mine = _touch(tmp_path / "mine.rrd", 2 * MB, clock.t - 30 * DAY)
    rec = RunRecorder(tmp_path, log_urdf=False, retention=RetentionPolicy(max_age_s=8.5 * DAY),
                      retention_period_s=60.0, wall_clock=clock)
    spec = RunSpec(plant="grub", controller="ct-mpc", joint_names=("grub_joint",), input_names=("p+", "p-"),
                   pressures=True, started_wall_s=clock.t, control_rate_hz=300.0)
    rec.start_run(spec)
    append(rec, 0.0)
    rec.flush()  # the run's file opens: retention runs at once
    status = rec.status()
    current = status.current
    assert [p.exists() for p in old] == [False, False, True]  # 9.5 and 9 days old: gone; the third kept
    assert mine.exists() and (tmp_path / current).exists()
    assert (status.removed_files, status.removed_bytes) == (2, 4 * MB)
    assert status.last_removed == (old[0].name, old[1].name)
    assert status.retention == "at most 8.5 days old"

    clock.t += 30.0  # the third one is over 8.5 days old now, but the next pass is a minute after the first
    append(rec, 0.1)
    rec.flush()
    assert old[2].exists()
    clock.t += 31.0
    append(rec, 0.2)
    rec.flush()
    assert not old[2].exists() and (tmp_path / current).exists()
    assert rec.status().removed_files == 3
    rec.close()
    notes = texts_of(tmp_path / current, "events/retention")  # what was removed, in the recording itself
    assert len(notes) == 2 and old[0].name in notes[0] and old[2].name in notes[1]
    assert "at most 8.5 days old" in notes[0]


def test_without_a_policy_nothing_is_ever_removed(tmp_path: Path) -> None:
    ancient = _touch(tmp_path / "20000101-000000-grub-ct-mpc.rrd", MB, 0.0)
    rec = RunRecorder(tmp_path, log_urdf=False)
    rec.start_run(RunSpec(plant="grub", controller="ct-mpc", joint_names=("grub_joint",),
                          input_names=("p+", "p-"), pressures=True, started_wall_s=time.time()))
    append(rec, 0.0)
    rec.close()
    assert ancient.exists() and rec.status().removed_files == 0 and rec.status().retention is None
