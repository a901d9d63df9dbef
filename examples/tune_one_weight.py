"""Tune one MPC weight by hand: sweep the tracking weight alpha on King Louie's step experiment.

What ``softarm tune`` does with Optuna over many keys, here for one key by a plain grid, so the
mechanics show: each candidate runs the shipped ``king-louie-steps`` experiment (CT-MPC, links
2-4, 40 deg steps) with ``--set controllers.0.weights.alpha=VALUE``, shortened, and the mean
RMS tracking error over the links decides. The thesis's value is alpha = 10.

    python examples/tune_one_weight.py [--alphas 3 10 30] [--duration 4]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from console.experiments.runner import run_experiment
from console.experiments.schema import load_experiment

EXPERIMENT = "king-louie-steps"


def mean_rms_deg(alpha: float, duration_s: float, out_dir: Path) -> float:
    """The mean RMS error (deg) over the tuned run's links with tracking weight ``alpha``."""
    experiment = load_experiment(EXPERIMENT, [f"controllers.0.weights.alpha={alpha}", f"duration_s={duration_s}"])
    experiment = experiment.model_copy(update={"controllers": experiment.controllers[:1]})  # the CT-MPC run only
    doc = run_experiment(experiment, out_dir, record=False, plots=False)
    links = doc["runs"][0]["links"].values()
    return sum(link["rms_error_deg"] for link in links) / len(links)


def main(argv: list[str] | None = None) -> int:
    """Print each candidate's mean RMS error and the best alpha."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--alphas", type=float, nargs="+", default=[3.0, 10.0, 30.0])
    parser.add_argument("--duration", type=float, default=4.0, help="simulated seconds per run (default %(default)s)")
    args = parser.parse_args(argv)

    scores = {}
    with tempfile.TemporaryDirectory() as out:
        for alpha in args.alphas:
            scores[alpha] = mean_rms_deg(alpha, args.duration, Path(out))
            print(f"alpha = {alpha:8.3g}: mean RMS error {scores[alpha]:.2f} deg")
    best = min(scores, key=scores.get)
    print(f"best alpha {best:g} ({scores[best]:.2f} deg); "
          f"the full search: softarm tune {EXPERIMENT} --space console/tuning/spaces/{EXPERIMENT}.toml")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
