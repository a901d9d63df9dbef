"""`softarm tune` (console/tuning): the space file's checks, the study on real experiments
(no worse than the defaults, reproducible, a console preset out), failures recorded and not
fatal, resuming after Ctrl-C without repeating finished trials, and Ray giving the process
pool's results for the same seeds."""

from __future__ import annotations

import csv
import math
import json
import textwrap
from pathlib import Path

import optuna
import pytest

import tuning_fakes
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


def test_an_interrupted_study_resumes_without_repeating_finished_trials(tmp_path, monkeypatch):
    log = tmp_path / "calls.log"
    monkeypatch.setenv("SOFTARM_TEST_TUNING_LOG", str(log))
    space = small_space(tmp_path)
    opts = TuneOptions(trials=8, workers=2, sampler="random", seed=1, final_runs=False)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_tuning(space, out, opts, evaluate=tuning_fakes.interrupting)
    assert json.loads((out / "tune.json").read_text())["state"] == "interrupted"
    study = optuna.load_study(study_name="softarm-tune", storage=f"sqlite:///{out / 'study.db'}")
    finished = {t.number: t.params["controller.weights.alpha"] for t in study.trials
                if t.state == optuna.trial.TrialState.COMPLETE}
    cut_off = [t.params["controller.weights.alpha"] for t in study.trials
               if t.state == optuna.trial.TrialState.RUNNING]
    assert len(finished) == 2 and len(cut_off) == 2  # the first batch told, the second cut off
    # the calls before the resume: the cut-off batch's second trial may not have started (loaded machine)
    before = [float(x) for x in log.read_text().split()]
    monkeypatch.setenv("SOFTARM_TEST_TUNING_RESUMED", "1")  # the fake's trials return from now on
    status = run_tuning(space, out, opts, evaluate=tuning_fakes.interrupting)  # the same command again
    assert status["state"] == "done" and status["trials_done"] == 8 and status["trials_failed"] == 0
    after = [float(x) for x in log.read_text().split()][len(before):]
    assert len(after) == 8 - len(finished)
    for alpha in finished.values():
        assert alpha in before and alpha not in after  # finished before the interruption: not run again
    for alpha in cut_off:
        assert after.count(alpha) == 1  # cut off: run again, once, with the same parameters
    study = optuna.load_study(study_name="softarm-tune", storage=f"sqlite:///{out / 'study.db'}")
    again = {t.number: t.params["controller.weights.alpha"] for t in study.trials if t.number in finished}
    assert again == finished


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
