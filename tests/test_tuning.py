"""`softarm tune` (console/tuning): the space file's checks, the study on real experiments
(no worse than the defaults, reproducible, a console preset out), failures recorded and not
fatal, Ctrl-C stopping a study at once (however the process was started) and the study
resuming without repeating finished trials, and Ray giving the process pool's results for
the same seeds."""

from __future__ import annotations

import contextlib
import csv
import math
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest

import tuning_fakes
from conftest import REPO_ROOT, process_alive, wait_until
from console.cli import main
from console.presets import Preset, PresetStore, check_preset
from console.runtime import Runtime
from console.tuning import SPACES_DIR
from console.tuning.execution import evaluate_experiment
from console.tuning.objective import score_run
from console.tuning.space import SpaceError, load_space
from console.tuning.study import TuneOptions, run_tuning

# A short King Louie step response: CT-MPC's alpha on links 2-4 (one value), 6 s trials.
SMALL = """
controller = "CT-MPC"
[trial]
duration_s = {duration}
timeout_s = {timeout}
[params."controller.weights.alpha"]
low = 1.0
high = 100.0
log = true
{extra}
[objective]
metric = "rms_error_deg"
constraints = ["overshoot_pct < 25"]
"""


def space_file(tmp_path: Path, text: str, name: str = "space.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def small_space(tmp_path: Path, duration: float = 6.0, extra: str = "", timeout: float = 120.0):
    text = SMALL.format(duration=duration, extra=extra, timeout=timeout)
    return load_space("king-louie-steps", space_file(tmp_path, text))


# -- the space file ------------------------------------------------------------------------
BAD_SPACES = {
    "unknown weight": ('[params."controller.weights.alpah"]\nlow = 1.0\nhigh = 2.0\n[objective]\n'
                       'metric = "rms_error_deg"', "unknown weight 'alpah'"),
    "unknown experiment key": ('[params.horizn]\nlow = 10\nhigh = 40\ndefault = 35\n[objective]\n'
                               'metric = "rms_error_deg"', "unknown key 'horizn'"),
    "empty range": ('[params.horizon]\nlow = 40\nhigh = 40\n[objective]\nmetric = "rms_error_deg"',
                    "empty range"),
    "no such metric": ('[params.horizon]\nlow = 10\nhigh = 40\n[objective]\nmetric = "rms_eror_deg"',
                       "'rms_eror_deg' is no metric"),
    "constraint on no metric": ('[params.horizon]\nlow = 10\nhigh = 40\n[objective]\nmetric = "rms_error_deg"\n'
                                'constraints = ["speed < 3"]', "'speed' is no metric"),
    "no objective": ('[params.horizon]\nlow = 10\nhigh = 40', "[objective] is missing"),
    "default outside": ('[params.horizon]\nlow = 10\nhigh = 20\n[objective]\nmetric = "rms_error_deg"',
                        "value 35 lies outside"),
    "unknown run": ('controller = "PID"\n[params.horizon]\nlow = 10\nhigh = 40\n[objective]\n'
                    'metric = "rms_error_deg"', "the experiment's runs are"),
    "robust on no plant key": ('[params.horizon]\nlow = 10\nhigh = 40\n[objective]\nmetric = "rms_error_deg"\n'
                               '[robust]\npayload_lbs = [0, 1]', "not a [plant] key"),
}


@pytest.mark.parametrize("case", list(BAD_SPACES))
def test_a_bad_space_is_refused_before_any_trial_runs(tmp_path, capsys, case):
    text, message = BAD_SPACES[case]
    path = space_file(tmp_path, text)
    with pytest.raises(SpaceError) as info:
        load_space("king-louie-steps", path)
    assert message in str(info.value)
    out = tmp_path / "out"
    assert main(["tune", "king-louie-steps", "--space", str(path), "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # nothing ran, nothing written


def test_the_shipped_spaces_load_with_the_thesis_defaults_as_trial_0():
    steps = load_space("king-louie-steps", SPACES_DIR / "king-louie-steps.toml")
    assert steps.controller_label == "CT-MPC" and steps.links == (2, 3, 4)
    assert steps.defaults()["controller.weights.alpha[3]"] == 10.0  # Sec 3.4.2
    assert steps.defaults()["controller.weights.gamma"] == 5e-5
    assert [c["label"] for c in steps.experiment_doc["controllers"]] == ["CT-MPC"]  # only the tuned run
    assert steps.experiment_doc["duration_s"] == 12.0 and steps.full_doc["duration_s"] == 24.0
    mrac = load_space("king-louie-mrac", SPACES_DIR / "king-louie-mrac.toml")
    assert mrac.controller_label == "MRAC/MPC" and mrac.defaults()["controller.options.gamma"] == 300.0


# -- real studies ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    """A 6-trial random search on 6 s King Louie runs, 2 workers, with the final full runs."""
    tmp = tmp_path_factory.mktemp("study")
    space = small_space(tmp)
    status = run_tuning(space, tmp / "out", TuneOptions(trials=6, workers=2, sampler="random", seed=3))
    return space, tmp / "out", status


def test_a_small_sweep_finds_gains_no_worse_than_the_defaults(study_dir):
    space, out, status = study_dir
    assert status["state"] == "done" and status["trials_done"] == 6 and status["trials_failed"] == 0
    assert status["defaults"]["trial"] == 0 and status["defaults"]["params"] == {"controller.weights.alpha": 10.0}
    assert status["best"]["value"] <= status["defaults"]["value"]
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert len(rows) == 6 and {r["state"] for r in rows} == {"COMPLETE"}
    assert min(float(r["objective"]) for r in rows if r["feasible"] == "True") == pytest.approx(status["best"]["value"])
    # the full runs: the tuned gains are no worse on the full experiment either, and recorded
    cmp = status["final"]["comparison"]
    mean = {k: sum(cmp[str(link)]["rms_error_deg"][k] for link in space.links) / 3 for k in ("defaults", "best")}
    assert mean["best"] <= mean["defaults"] + 1e-9
    assert (out / status["final"]["recording"]).stat().st_size > 10_000
    for name in ("objective.png", "slices.png", "best/metrics.json", "defaults/responses.png", "tune.json"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "tune.json").read_text())["state"] == "done"


def test_the_best_trial_reproduces_and_its_preset_loads_into_the_console(study_dir):
    space, out, status = study_dir
    best = status["best"]
    run = evaluate_experiment(space.trial_doc(best["params"]), None)  # the same seeded run, in this process
    assert score_run(run, space.objective, space.links).value == pytest.approx(best["value"], rel=1e-9)
    store = PresetStore(out)
    preset = store.read("best-preset")
    assert isinstance(preset, Preset) and preset.plant == "king-louie" and preset.controller == "ct-mpc"
    alpha = best["params"]["controller.weights.alpha"]
    assert preset.weights["alpha"] == pytest.approx([10.0, alpha, alpha, alpha])  # link 1 untouched
    rt = Runtime("king-louie", warm_up=False)
    weights, adaptive = check_preset(rt, preset)
    assert weights.alpha[1] == pytest.approx(alpha) and adaptive is None


# -- failures, interruption ------------------------------------------------------------------
def test_failed_and_crashed_trials_are_recorded_and_the_study_goes_on(tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTARM_TEST_TUNING_LOG", str(tmp_path / "calls.log"))
    space = small_space(tmp_path, extra="grid = [2.0, 20.0, 50.0, 80.0]\n", timeout=2.0)
    status = run_tuning(space, tmp_path / "out", TuneOptions(trials=5, workers=2, sampler="grid", final_runs=False),
                        evaluate=tuning_fakes.misbehaving)
    rows = {float(r["controller.weights.alpha"]): r for r in csv.DictReader((tmp_path / "out" / "trials.csv").open())}
    assert rows[2.0]["state"] == "FAIL" and "ValueError: the plant exploded" in rows[2.0]["error"]
    assert rows[50.0]["state"] == "FAIL" and "timed out after 2 s" in rows[50.0]["error"]
    assert rows[80.0]["state"] == "FAIL" and "the worker died" in rows[80.0]["error"]
    assert rows[20.0]["state"] == rows[10.0]["state"] == "COMPLETE"
    assert status["trials_failed"] == 3 and status["best"]["params"] == {"controller.weights.alpha": 20.0}


# How SIGINT reaches a study: Python's KeyboardInterrupt (a terminal's Ctrl-C), or ignored, as
# a shell starts a script's background job (`softarm tune ... &`) and as some CI runners start
# the tests; Ctrl-C must stop the study either way.
SIGINT_INHERITED = {"default": signal.default_int_handler, "ignored": signal.SIG_IGN}


@pytest.fixture(params=list(SIGINT_INHERITED))
def sigint_as(request):
    """This process's SIGINT set as the parameter names for the test, then put back."""
    previous = signal.signal(signal.SIGINT, SIGINT_INHERITED[request.param])
    yield request.param
    signal.signal(signal.SIGINT, previous)


def _trials(out: Path, state) -> dict[int, float]:
    study = optuna.load_study(study_name="softarm-tune", storage=f"sqlite:///{out / 'study.db'}")
    return {t.number: t.params["controller.weights.alpha"] for t in study.trials if t.state == state}


def _check_resumed(before: list[tuple[float, int]], log: Path, finished: dict[int, float],
                   cut_off: dict[int, float], trials: int) -> None:
    """After the resume: the finished trials were not run again, the cut-off ones once each."""
    after = [alpha for alpha, _pid in tuning_fakes.calls(log)[len(before):]]
    assert len(after) == trials - len(finished)
    for alpha in finished.values():
        assert alpha in [a for a, _ in before] and alpha not in after  # finished before Ctrl-C: not run again
    for alpha in cut_off.values():
        assert after.count(alpha) == 1  # cut off: run again, once, with the same parameters


def test_an_interrupted_study_resumes_without_repeating_finished_trials(tmp_path, monkeypatch, sigint_as):
    log = tmp_path / "calls.log"
    monkeypatch.setenv("SOFTARM_TEST_TUNING_LOG", str(log))
    monkeypatch.setenv("SOFTARM_TEST_TUNING_STUDY_PID", str(os.getpid()))  # where the fake presses Ctrl-C
    # the fake's returning trials take microseconds; a study deaf to Ctrl-C fails in 1.5 minutes, not 6
    space = small_space(tmp_path, timeout=30.0)
    opts = TuneOptions(trials=8, workers=2, sampler="random", seed=1, final_runs=False)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_tuning(space, out, opts, evaluate=tuning_fakes.interrupting)
    assert json.loads((out / "tune.json").read_text())["state"] == "interrupted"
    assert signal.getsignal(signal.SIGINT) is SIGINT_INHERITED[sigint_as]  # put back as it was
    finished = _trials(out, optuna.trial.TrialState.COMPLETE)
    cut_off = _trials(out, optuna.trial.TrialState.RUNNING)
    assert len(finished) == 2 and len(cut_off) == 2  # the first batch told, the second cut off (not timed out)
    # the calls before the resume: the cut-off batch's second trial may not have started (loaded machine)
    before = tuning_fakes.calls(log)
    stalled = {pid for _alpha, pid in before[2:]}
    wait_until(lambda: not any(process_alive(pid) for pid in stalled), "the cut-off trials' workers to be gone", 30.0)
    monkeypatch.setenv("SOFTARM_TEST_TUNING_RESUMED", "1")  # the fake's trials return from now on
    status = run_tuning(space, out, opts, evaluate=tuning_fakes.interrupting)  # the same command again
    assert status["state"] == "done" and status["trials_done"] == 8 and status["trials_failed"] == 0
    _check_resumed(before, log, finished, cut_off, trials=8)
    assert {n: a for n, a in _trials(out, optuna.trial.TrialState.COMPLETE).items() if n in finished} == finished


# `softarm tune` (console.cli.main, its console script's entry point) in a process of its own,
# the trials' evaluation replaced by a fake as the tests do in process (run_tuning's evaluate)
SOFTARM_TUNE_WITH_FAKE = (
    "import functools, sys, tuning_fakes; import console.tuning.study as study; "
    "study.run_tuning = functools.partial(study.run_tuning, evaluate=getattr(tuning_fakes, sys.argv[1])); "
    "from console.cli import main; sys.exit(main(sys.argv[2:]))"
)
SIGINT_EXIT_S = 30.0  # a study told to stop exits within moments; its trials time out after 120 s


@contextlib.contextmanager
def softarm_tune(args: list[str], env: dict, stderr: Path, sigint) -> Iterator[subprocess.Popen]:
    """``softarm ARGS[1:]`` with the fake evaluation named ``args[0]``, started with SIGINT at
    ``sigint`` (SIG_DFL: Python's KeyboardInterrupt). Its stderr goes to a file, not a pipe (its
    workers inherit it: the command's exit, not theirs, is what counts); it gets a process group
    of its own, killed on the way out so that a failed test leaves none of its workers running."""
    with stderr.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-c", SOFTARM_TUNE_WITH_FAKE, *args], cwd=stderr.parent,
                                env=env, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, sigint))
    try:
        yield proc
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass  # the command and all its workers are gone
        proc.wait()


@pytest.mark.parametrize("inherited", list(SIGINT_INHERITED))
def test_ctrl_c_stops_softarm_tune_within_seconds_and_the_same_command_resumes(tmp_path, inherited):
    """SIGINT while both workers run a trial that never returns: the command exits (130), its
    workers gone, long before the trial timeout; the same command then finishes the study."""
    space = space_file(tmp_path, SMALL.format(duration=6.0, extra="", timeout=120.0))
    out, log, stderr = tmp_path / "out", tmp_path / "calls.log", tmp_path / "stderr.txt"
    args = ["stalling", "tune", "king-louie-steps", "--space", str(space), "--out", str(out),
            "--trials", "4", "--workers", "2", "--sampler", "random", "--no-final"]
    env = {**os.environ, "SOFTARM_TEST_TUNING_LOG": str(log),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO_ROOT / "tests"), os.environ.get("PYTHONPATH")]))}
    sigint = signal.SIG_IGN if inherited == "ignored" else signal.SIG_DFL

    with softarm_tune(args, env, stderr, sigint) as proc:
        wait_until(lambda: len(tuning_fakes.calls(log)) >= 4 or proc.poll() is not None,
                   "both trials of the second batch to run", timeout_s=180.0, poll_s=0.1)
        assert proc.poll() is None, stderr.read_text()
        stalled = {pid for _alpha, pid in tuning_fakes.calls(log)[2:]}
        proc.send_signal(signal.SIGINT)  # to the command alone, as `kill -INT` does
        pressed = time.monotonic()
        try:
            proc.wait(timeout=SIGINT_EXIT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"softarm tune ({inherited} SIGINT) still runs {SIGINT_EXIT_S:g} s after SIGINT")
        print(f"softarm tune ({inherited} SIGINT) exited {time.monotonic() - pressed:.2f} s after SIGINT")
        assert proc.returncode == 130, stderr.read_text()
        wait_until(lambda: not any(process_alive(pid) for pid in stalled), "the cut-off trials' workers to be gone", 30.0)
    assert "run the same command to go on" in stderr.read_text()
    assert json.loads((out / "tune.json").read_text())["state"] == "interrupted"
    finished = _trials(out, optuna.trial.TrialState.COMPLETE)
    cut_off = _trials(out, optuna.trial.TrialState.RUNNING)
    assert len(finished) == 2 and len(cut_off) == 2

    before = tuning_fakes.calls(log)
    with softarm_tune(args, {**env, "SOFTARM_TEST_TUNING_RESUMED": "1"}, stderr, sigint) as proc:
        assert proc.wait(timeout=300) == 0, stderr.read_text()  # the same command again
    status = json.loads((out / "tune.json").read_text())
    assert status["state"] == "done" and status["trials_done"] == 4 and status["trials_failed"] == 0
    _check_resumed(before, log, finished, cut_off, trials=4)


def test_a_killed_softarm_tune_leaves_no_worker_behind(tmp_path):
    """SIGKILL gives the study no chance to stop its pool: the workers notice their study is
    gone and exit, their trials cut off (resumable as after Ctrl-C)."""
    space = space_file(tmp_path, SMALL.format(duration=6.0, extra="", timeout=120.0))
    out, log, stderr = tmp_path / "out", tmp_path / "calls.log", tmp_path / "stderr.txt"
    args = ["stalling", "tune", "king-louie-steps", "--space", str(space), "--out", str(out),
            "--trials", "4", "--workers", "2", "--sampler", "random", "--no-final"]
    env = {**os.environ, "SOFTARM_TEST_TUNING_LOG": str(log),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO_ROOT / "tests"), os.environ.get("PYTHONPATH")]))}
    with softarm_tune(args, env, stderr, signal.SIG_DFL) as proc:
        wait_until(lambda: len(tuning_fakes.calls(log)) >= 4 or proc.poll() is not None,
                   "both trials of the second batch to run", timeout_s=180.0, poll_s=0.1)
        assert proc.poll() is None, stderr.read_text()
        stalled = {pid for _alpha, pid in tuning_fakes.calls(log)[2:]}
        proc.kill()
        proc.wait(timeout=30)
        wait_until(lambda: not any(process_alive(pid) for pid in stalled), "the orphaned workers to exit", 30.0)


def test_resuming_with_another_space_is_refused(tmp_path, study_dir):
    space, out, _ = study_dir
    other = small_space(tmp_path, duration=5.0)
    with pytest.raises(RuntimeError, match="another experiment, space"):
        run_tuning(other, out, TuneOptions(trials=6, workers=2, sampler="random", seed=3))


# -- Ray --------------------------------------------------------------------------------------
def test_ray_local_gives_the_process_pools_results_for_the_same_seeds(tmp_path):
    pytest.importorskip("ray")
    space = small_space(tmp_path, duration=3.0)
    opts = dict(trials=4, workers=2, sampler="tpe", seed=7, final_runs=False)
    pool = run_tuning(space, tmp_path / "pool", TuneOptions(**opts))
    ray = run_tuning(space, tmp_path / "ray", TuneOptions(**opts, ray="local"))
    assert ray["executor"] == "ray local" and pool["executor"] == "process pool"

    def trials(folder):
        return [(r["controller.weights.alpha"], r["objective"]) for r in csv.DictReader((folder / "trials.csv").open())]

    assert trials(tmp_path / "ray") == trials(tmp_path / "pool")
    assert ray["best"] == pool["best"]


@pytest.mark.parametrize("aggregate, expected_extra", [("worst", 1.2 + 0.1), ("mean", 0.6 + 0.05)])
def test_robust_tuning_scores_each_candidate_over_every_seed_and_payload(tmp_path, aggregate, expected_extra):
    extra = f'[robust]\nseeds = [0, 1]\npayload_kg = [0.0, 1.2]\naggregate = "{aggregate}"\n'
    text = SMALL.format(duration=6.0, extra="", timeout=120.0).replace("[objective]", extra + "[objective]")
    space = load_space("king-louie-steps", space_file(tmp_path, text))
    assert len(space.robust.combinations()) == 4
    docs = [space.trial_doc({"controller.weights.alpha": 20.0}, c) for c in space.robust.combinations()]
    assert sorted((d["seed"], d["plant"]["payload_kg"]) for d in docs) == [(0, 0.0), (0, 1.2), (1, 0.0), (1, 1.2)]
    status = run_tuning(space, tmp_path / "out", TuneOptions(trials=3, workers=2, sampler="random", final_runs=False),
                        evaluate=tuning_fakes.payload_sensitive)
    defaults = status["defaults"]  # alpha = 10: 1 + log(2) on the nominal arm
    assert defaults["value"] == pytest.approx(1.0 + math.log(2.0) + expected_extra)
    study = optuna.load_study(study_name="softarm-tune", storage=f"sqlite:///{tmp_path / 'out' / 'study.db'}")
    assert len(study.trials[0].user_attrs["variation_values"]) == 4
