"""Stand-in trial evaluations for tests/test_tuning.py: they run in the pool's spawned
workers (importable there: the workers get this process's sys.path), each logging its
call (alpha and the worker's pid) to the file named by $SOFTARM_TEST_TUNING_LOG so the
test can count the runs and find the workers."""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

FOREVER_S = 3600.0  # longer than any trial timeout of the tests: only the study can end such a trial


def _alpha(doc: dict) -> float:
    value = doc["controllers"][0]["weights"]["alpha"]
    return float(value[0] if isinstance(value, (list, tuple)) else value)


def _log(alpha: float) -> int:
    """Append this call to the log (one write: lines of concurrent workers never mix); the
    number of calls logged so far, this one included."""
    with open(os.environ["SOFTARM_TEST_TUNING_LOG"], "a") as f:
        f.write(f"{alpha!r} {os.getpid()}\n")
    return len(calls())


def calls(path: str | Path | None = None) -> list[tuple[float, int]]:
    """The calls logged (in ``path``, by default $SOFTARM_TEST_TUNING_LOG): (alpha, worker pid) each."""
    path = Path(path if path is not None else os.environ["SOFTARM_TEST_TUNING_LOG"])
    if not path.exists():
        return []
    return [(float(a), int(p)) for a, p in (line.split() for line in path.read_text().splitlines() if line)]


def _run(alpha: float, links=(2, 3, 4)) -> dict:
    rms = 1.0 + abs(math.log(alpha / 20.0))  # best at alpha = 20
    return {"links": {str(link): {"rms_error_deg": rms, "overshoot_pct": 1.0} for link in links}}


def misbehaving(doc: dict, out_dir: str | None) -> dict:
    """alpha > 60: the worker dies; 40 < alpha <= 60: never returns; alpha < 3: raises."""
    alpha = _alpha(doc)
    _log(alpha)
    if alpha > 60:
        os._exit(3)
    if alpha > 40:
        time.sleep(FOREVER_S)
    if alpha < 3:
        raise ValueError("the plant exploded")
    return _run(alpha)


def stalling(doc: dict, out_dir: str | None) -> dict:
    """In the first run the first two calls (the first batch of two workers) return and every
    later one never does (a trial in progress that only Ctrl-C of the study can end); in the
    resumed run ($SOFTARM_TEST_TUNING_RESUMED set) every call returns. The next batch is only
    asked after the first is told, so which calls return does not depend on timing."""
    alpha = _alpha(doc)
    n = _log(alpha)
    if not os.environ.get("SOFTARM_TEST_TUNING_RESUMED") and n > 2:
        time.sleep(FOREVER_S)
    return _run(alpha)


def interrupting(doc: dict, out_dir: str | None) -> dict:
    """:func:`stalling`, and the first of the stalled calls to start presses Ctrl-C: SIGINT to
    the study's process ($SOFTARM_TEST_TUNING_STUDY_PID). The marker file is created
    exclusively: two workers that start together cannot both miss the press nor both press."""
    alpha = _alpha(doc)
    n = _log(alpha)
    if os.environ.get("SOFTARM_TEST_TUNING_RESUMED") or n <= 2:
        return _run(alpha)
    try:
        os.close(os.open(os.environ["SOFTARM_TEST_TUNING_LOG"] + ".interrupted", os.O_CREAT | os.O_EXCL))
        os.kill(int(os.environ["SOFTARM_TEST_TUNING_STUDY_PID"]), signal.SIGINT)
    except FileExistsError:
        pass  # the other worker of the batch pressed it
    time.sleep(FOREVER_S)
    return _run(alpha)


def payload_sensitive(doc: dict, out_dir: str | None) -> dict:
    """rms = 1 + |log(alpha / 20)| + payload_kg + seed / 10: the worst variation is the
    heaviest payload on the highest seed."""
    alpha = _alpha(doc)
    extra = float(doc["plant"].get("payload_kg", 0.0)) + int(doc.get("seed", 0)) / 10.0
    run = _run(alpha)
    for link in run["links"].values():
        link["rms_error_deg"] += extra
    return run
