"""Read a recording's metrics: what a run did, recomputed from its .rrd file alone.

Every console run and every experiment run is a rerun recording. This reads one back without
the server: the run's meta (plant, controller), its length and entities, and the step metrics
recomputed from ``plant/q_deg`` against ``goal/q_deg``, as ``softarm recordings show FILE``
prints them. Without a file it first records a short King Louie experiment to read.

    python examples/read_recording_metrics.py [FILE.rrd]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from console.recording import recording_metrics, recording_summary


def record_one(out_dir: Path) -> Path:
    """Record a 3 s run of the king-louie-steps experiment (CT-MPC, a step every second) into
    ``out_dir``; its file."""
    from console.experiments.runner import run_experiment
    from console.experiments.schema import load_experiment

    experiment = load_experiment("king-louie-steps", ["duration_s=3", "goal.hold_s=1"])
    experiment = experiment.model_copy(update={"controllers": experiment.controllers[:1]})
    doc = run_experiment(experiment, out_dir, record=True, plots=False)
    return out_dir / doc["runs"][0]["recording"]


def main(argv: list[str] | None = None) -> int:
    """Print the recording's summary and its per-link metrics."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", nargs="?", type=Path, help="a .rrd recording (default: record one first)")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as scratch:
        path = args.file or record_one(Path(scratch))
        summary = recording_summary(path)
        meta = summary["meta"]
        print(f"{path.name}: {meta.get('plant')} / {meta.get('controller')}, {summary['duration_s']:.2f} s, "
              f"{summary['samples']} samples, {summary['size_bytes'] / 1e3:.0f} kB")
        metrics = recording_metrics(path)
        print(f"goal: {metrics['goal_kind']}; RMS tracking error per joint, deg: "
              + ", ".join(f"{joint} {rms:.2f}" for joint, rms in metrics["joints"].items()))
        for link, values in metrics["links"].items():
            shown = ", ".join(f"{key} {value:.3g}" for key, value in values.items()
                              if isinstance(value, float))
            print(f"link {link}: {shown}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
