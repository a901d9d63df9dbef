"""Stand-in trial evaluations for tests/test_tuning.py: they run in the pool's spawned
workers (importable there: the workers get this process's sys.path), each logging its
call to the file named by $SOFTARM_TEST_TUNING_LOG so the test can count the runs."""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path


def _alpha(doc: dict) -> float:
    value = doc["controllers"][0]["weights"]["alpha"]
    return float(value[0] if isinstance(value, (list, tuple)) else value)


def _log(alpha: float) -> None:
    with open(os.environ["SOFTARM_TEST_TUNING_LOG"], "a") as f:
        f.write(f"{alpha!r}\n")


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
        time.sleep(3600)
    if alpha < 3:
        raise ValueError("the plant exploded")
    return _run(alpha)


def interrupting(doc: dict, out_dir: str | None) -> dict:
    """In the first run, the trials after the first two (the second batch) never return, and
    the first of them to start presses Ctrl-C in the study's process; in the resumed run
    ($SOFTARM_TEST_TUNING_RESUMED set) every call returns. The marker file is created
    exclusively: two workers that start together cannot both miss the press (a count of the
    calls read after both had logged did, in CI) nor both press."""
    alpha = _alpha(doc)
    _log(alpha)
    if os.environ.get("SOFTARM_TEST_TUNING_RESUMED"):
        return _run(alpha)
    calls = Path(os.environ["SOFTARM_TEST_TUNING_LOG"]).read_text().split()
    if len(calls) > 2:
        try:
            os.close(os.open(os.environ["SOFTARM_TEST_TUNING_LOG"] + ".interrupted", os.O_CREAT | os.O_EXCL))
            os.kill(os.getppid(), signal.SIGINT)
        except FileExistsError:
            pass  # the other worker of the batch pressed it
        time.sleep(3600)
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
