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
