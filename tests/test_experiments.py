"""Headless experiments: the file format, overrides, outputs and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from console.experiments.runner import format_table, run_experiment
from console.experiments.schema import ExperimentError, load_experiment, named_experiments
from console.recording import read_series

SHIPPED = named_experiments()


def test_the_thesis_experiments_ship_with_softarm() -> None:
    for name in ("model-accuracy", "baxter-steps", "robustness-mass", "robustness-kd", "baxter-7dof", "king-louie-steps"):
        assert name in SHIPPED


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_every_shipped_experiment_is_valid_and_has_the_common_keys(name: str) -> None:
    doc = tomllib.loads(SHIPPED[name].read_text())
    for dotted in ("seed", "duration_s", "plant.payload_kg", "goal.amplitude_deg"):
        node = doc
        for part in dotted.split("."):
            assert part in node, f"{name}: {dotted} missing"
            node = node[part]
    experiment = load_experiment(name)
    assert experiment.name == name
    # every key can be overridden with --set
    assert load_experiment(name, ["seed=5", "duration_s=0.5", "plant.payload_kg=0.2", "goal.amplitude_deg=10"]).seed == 5


def test_unknown_experiment_names_the_shipped_ones() -> None:
    with pytest.raises(ExperimentError, match="baxter-steps"):
        load_experiment("baxter-step")


def test_malformed_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration_s = [1,\n')
    with pytest.raises(ExperimentError, match="not valid TOML"):
        load_experiment(bad)
    typo = tmp_path / "typo.toml"
    typo.write_text(SHIPPED["baxter-steps"].read_text().replace("hold_s", "hold_time_s"))
    with pytest.raises(ExperimentError, match="unknown key 'goal.hold_time_s'"):
        load_experiment(typo)


@pytest.mark.parametrize(
    "override, message",
    [
        ("plant.payload_kgs=1", "unknown key 'plant.payload_kgs'"),
        ("seed=-1", "seed"),
        ("duration_s=nan", "duration_s"),
        ("plant.payload_kg=-0.5", "plant.payload_kg"),
        ("plant.name=nightcrawler", "plant.name"),
        ("controllers.0.weights.alpha=-3", "alpha"),
        ("controllers.7.name=ct-mpc", "controllers.7"),
        ("seed", "KEY=VALUE"),
    ],
)
def test_bad_overrides_name_the_key(override: str, message: str) -> None:
    with pytest.raises(ExperimentError, match=message):
        experiment = load_experiment("baxter-steps", [override])
        # some errors surface only when the run is set up (weights are per controller)
        run_experiment(experiment, Path("/nonexistent-not-written"), record=False)


def test_nan_or_negative_weights_are_refused_before_anything_runs(tmp_path: Path) -> None:
    with pytest.raises(ExperimentError, match="gamma.*finite"):
        load_experiment("baxter-steps", ["controllers.2.weights.gamma=inf"])
    in_file = tmp_path / "nan.toml"
    in_file.write_text(SHIPPED["baxter-steps"].read_text().replace('name = "ct-mpc"', 'name = "ct-mpc"\nweights = { beta = nan }'))
    with pytest.raises(ExperimentError, match="beta"):
        load_experiment(in_file)
    negative = load_experiment("baxter-steps", ["controllers.2.weights.alpha=-1", "tuning.trials=0"])
    with pytest.raises(ExperimentError, match="alpha"):
        run_experiment(negative, tmp_path / "out", record=False)
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_a_run_writes_the_contracted_outputs(tmp_path: Path) -> None:
    experiment = load_experiment(
        "baxter-steps",
        ["duration_s=1.5", "goal.hold_s=0.75", "goal.n_steps=2", "tuning.trials=0",
         'controllers=[{name = "ct-mpc", label = "CT-MPC"}, {name = "integrator"}]'],
    )
    doc = run_experiment(experiment, tmp_path)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(doc))
    assert on_disk["experiment"] == "baxter-steps" and on_disk["plant"] == "baxter"
    assert [r["label"] for r in on_disk["runs"]] == ["CT-MPC", "INTEGRATOR"]
    run = on_disk["runs"][0]
    assert set(run) >= {"controller", "label", "payload_kg", "links", "solve_time_us", "solver_failures", "recording"}
    assert set(run["links"]) == {"1", "2", "3"}
    for link in run["links"].values():
        assert set(link) >= {"rms_error_deg", "goal_error_deg", "rise_time_90_s", "rise_time_95_s",
                             "settling_time_5pct_s", "overshoot_pct"}
    assert set(run["solve_time_us"]) == {"median", "p99", "max"}
    assert run["solver_failures"] == 0
    # the recording holds the run: the same angles the metrics were computed from
    t, q_deg = read_series(tmp_path / run["recording"], "plant/q_deg")
    assert len(t) == int(1.5 * 300) and q_deg.shape[1] == 3
    assert np.abs(q_deg[-1] - 0.0).max() < 20.0
    assert (tmp_path / "responses.png").stat().st_size > 10_000
    table = format_table(doc)
    assert "CT-MPC" in table and "(0.11)" in table  # Table 3.2 beside ours


def test_model_accuracy_compares_the_linearizations_with_the_nonlinear_model(tmp_path: Path) -> None:
    doc = run_experiment(load_experiment("model-accuracy"), tmp_path)
    methods = {p["method"] for p in doc["predictions"]}
    assert methods == {"ts", "fs", "ct"}
    assert len(doc["predictions"]) == 9  # three methods, three horizons
    first = [p for p in doc["predictions"] if p["start_s"] == 0.05]
    for p in first:  # 150 ms of open-loop prediction: links 1 and 2 stay within a few degrees
        assert p["links"]["1"]["max_error_deg"] < 5.0 and p["links"]["2"]["max_error_deg"] < 5.0
        # link 3 is light and driven by the shoulder: holding its coupling fixed (CT)
        # over 150 ms costs most there, as the thesis's horizons of 0.1 s avoid
        assert p["links"]["3"]["max_error_deg"] < 30.0
    assert (tmp_path / "predictions.png").exists()
    assert "TS" in format_table(doc)


def test_cli_lists_and_reports_bad_input() -> None:
    listed = subprocess.run([sys.executable, "-m", "console.cli", "experiment", "--list"],
                            capture_output=True, text=True, check=True)
    assert "baxter-steps" in listed.stdout
    bad = subprocess.run([sys.executable, "-m", "console.cli", "experiment", "baxter-steps", "--set", "goal.amplitud_deg=3"],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    assert "unknown key 'goal.amplitud_deg'" in bad.stderr


# -- Chapter 4 -----------------------------------------------------------------------------


def test_the_adaptive_experiments_ship_with_softarm() -> None:
    for name in ("grub-inertia", "grub-inertia-sweep", "grub-mrac", "king-louie-mrac", "pick-and-place"):
        assert name in SHIPPED


def test_grub_inertia_estimates_reach_the_true_inertia_and_say_when(tmp_path: Path) -> None:
    """Fig 4.1 shortened: every estimator settles at 0.089 kg m^2 (3 lb at the CoM)."""
    doc = run_experiment(load_experiment("grub-inertia", ["duration_s=5"]), tmp_path, record=False)
    by_label = {r["label"]: r["estimator"] for r in doc["runs"]}
    for label in ("LS", "RLS", "MHE"):
        est = by_label[label]
        assert est["initial_kg_m2"] == pytest.approx(0.047, abs=1e-3)
        assert est["final_kg_m2"] == pytest.approx(est["true_kg_m2"], rel=0.05)
        assert est["time_to_within_5pct_s"] is not None and est["time_to_within_5pct_s"] < 3.0
    # the regression needs the payload's gravity: with the nominal model's it is biased
    assert by_label["RLS, nominal gravity"]["final_kg_m2"] > 2 * by_label["RLS"]["true_kg_m2"]
    assert (tmp_path / "estimates.png").stat().st_size > 10_000
    assert "within 5% from" in format_table(doc)


def test_an_adaptive_experiment_warms_theta_up_saves_it_and_starts_from_it(tmp_path: Path) -> None:
    """theta_{m=0}: settled without payload, saved beside the outputs, the run
    starts from it; the recording holds q_ref and theta; the table shows the
    thesis's rows for this payload."""
    experiment = load_experiment(
        "king-louie-mrac",
        ["duration_s=2", "adaptation.warmup_s=2", "goal.hold_s=1",
         'controllers=[{name = "ct-mpc", label = "Nominal"}, {name = "mrac-mpc", label = "MRAC/MPC"}]'],
    )
    doc = run_experiment(experiment, tmp_path)
    mrac = doc["runs"][1]
    assert "adaptation" in mrac and "adaptation" not in doc["runs"][0]
    start = mrac["adaptation"]["theta_start"]
    saved = json.loads((tmp_path / start).read_text())
    assert saved["plant"] == "king-louie" and saved["regressor"] == [list(c) for c in experiment_layout()]
    assert any(v != 0.0 for link in saved["theta"] for v in link)  # the warm-up did adapt
    t, q_ref = read_series(tmp_path / mrac["recording"], "adaptive/q_ref_deg")
    _, theta = read_series(tmp_path / mrac["recording"], "adaptive/theta")
    assert q_ref.shape == (len(t), 3) and theta.shape[0] == len(t)
    # the run started from the saved theta: its first sample is (about) the file's
    start = 0
    for link, saved_link in zip(("2", "3", "4"), saved["theta"]):
        names = mrac["adaptation"]["links"][link]["parameters"]  # theta's elements, then the composite law's
        first = theta[0, start : start + len(saved_link)]
        assert np.abs(first - saved_link).max() <= 0.05 * (np.abs(saved_link).max() + 1e-9)
        start += len(names)
    assert (tmp_path / "adaptation.png").stat().st_size > 10_000
    table = format_table(doc)
    assert "(14.3)" in table  # Table 4.3, nominal, 3 lb, link 2 RMS
    assert "theta settles" in table


def experiment_layout():
    from controllers.regressor import KING_LOUIE_PHI

    return KING_LOUIE_PHI[1:]


def test_a_theta_file_of_another_plant_is_refused_before_the_run(tmp_path: Path) -> None:
    grub = tmp_path / "grub.json"
    grub.write_text(json.dumps({"format": "softarm-theta/1", "plant": "grub", "joints": ["grub_joint"],
                                "regressor": [["g[1]"]], "theta": [[0.1]]}))
    experiment = load_experiment(
        "king-louie-mrac", ["duration_s=1", f'adaptation.theta_file="{grub}"', "adaptation.warmup_s=0",
                            'controllers=[{name = "mrac-mpc"}]'],
    )
    with pytest.raises(ExperimentError, match="theta of plant 'grub', not 'king-louie'"):
        run_experiment(experiment, tmp_path / "out")


def test_the_inertia_sweep_fixes_each_controllers_model_inertia(tmp_path: Path) -> None:
    """Table 4.1's knob: the model's inertia is what the label says, gravity kept."""
    experiment = load_experiment("grub-inertia-sweep", ["duration_s=1"])
    from console.experiments.runner import _controller, _setup

    setup = _setup(experiment)
    for section in experiment.controllers[:4]:
        ctl = _controller(setup, section, 0.01, 30, None)
        assert ctl.model.mass_matrix(np.zeros(1))[0, 0] == pytest.approx(section.model_inertia_kg_m2)
        assert ctl.model.gravity(np.array([0.5])) == pytest.approx(setup.nominal.gravity(np.array([0.5])))


def test_a_sine_experiment_reports_rms_and_passes_the_goal_to_q_ref(tmp_path: Path) -> None:
    """Fig 4.12's rows: RMS only, and the adaptive reference model passed through."""
    experiment = load_experiment(
        "king-louie-mrac",
        ["duration_s=2", "goal.kind=\"sine\"", "goal.period_s=2", "adaptation.warmup_s=0",
         'controllers=[{name = "ct-mpc", label = "Nominal"}, {name = "mrac-mpc", label = "MRAC/MPC"}]'],
    )
    doc = run_experiment(experiment, tmp_path)
    for run in doc["runs"]:
        assert set(run["links"]) == {"2", "3", "4"}
        assert all(set(m) == {"rms_error_deg"} and m["rms_error_deg"] > 0 for m in run["links"].values())
    t, q_ref = read_series(tmp_path / doc["runs"][1]["recording"], "adaptive/q_ref_deg")
    _, goal = read_series(tmp_path / doc["runs"][1]["recording"], "goal/q_deg")
    assert np.allclose(q_ref, goal[:, 1:4])
    assert "(25.3)" in format_table(doc)  # Table 4.3, nominal, sine, 3 lb, link 2
