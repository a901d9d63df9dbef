"""The published results: run the shipped experiments, keep small summaries, render their tables.

The docs' "Experiments and results" page shows, for every entry of :data:`RESULTS`, a table of
our numbers beside the thesis's. They are never typed: this script runs the experiment (or
reads the ``metrics.json`` a run left in ``recordings/experiments/<slug>/``), keeps what the
page shows in a small committed summary, ``docs/results/<slug>.json``, and the docs build
(``scripts/docs_hooks.py``) renders each table from its summary with :func:`render`. The
experiments' outputs themselves (plots, recordings, a few MB each) are not committed; the
summaries are, so that ``make docs`` works offline in seconds from a fresh clone.

    python scripts/results.py                  # summarize the metrics.json files there; run the missing ones
    python scripts/results.py --run            # run every experiment again first (tens of minutes)
    python scripts/results.py --run grub-mrac  # just these (slugs of RESULTS)
    python scripts/results.py --list           # the slugs and the command each one stands for

The thesis's numbers come from the experiment's own ``[thesis] rows`` (its TOML), matched as the
experiment's printed table matches them (:func:`console.experiments.runner.format_table`): by the
run's label, else its controller name, and only for the run's payload and goal kind.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controllers.metrics import LINK_METRIC_NAMES, metric_heading

REPO_ROOT = Path(__file__).resolve().parents[1]
SUMMARY_DIR = REPO_ROOT / "docs" / "results"
"""Where the committed summaries live (one ``<slug>.json`` per entry of :data:`RESULTS`)."""
RUNS_DIR = REPO_ROOT / "recordings" / "experiments"
"""Where the experiments' outputs go (``<slug>/metrics.json``; not committed)."""

METRICS: tuple[tuple[str, str], ...] = tuple(
    (name, metric_heading(name)) for name in LINK_METRIC_NAMES if name != "rise_time_90_s"
)
"""The per-link metrics the docs' tables show (keys of metrics.json), with their column heads."""



@dataclass(frozen=True)
class Result:
    """One published table: a shipped experiment, the overrides of its run, a title."""

    slug: str
    experiment: str
    overrides: tuple[str, ...] = ()
    title: str = ""
    thesis: bool = True  # False: the overrides leave the thesis's protocol, so its numbers are not shown beside

    @property
    def command(self) -> str:
        """The command line that reproduces the run."""
        return " ".join(["softarm experiment", self.experiment, *(f"--set {o}" for o in self.overrides)])


RESULTS: tuple[Result, ...] = (
    Result("model-accuracy", "model-accuracy", title="Model accuracy of the linearizations (Fig 3.2)"),
    Result("baxter-steps", "baxter-steps", title="Baxter, three joints, TS/FS/CT-MPC and NL-CTL (Table 3.2)"),
    Result("robustness-mass", "robustness-mass", title="Link masses and inertias off by up to 100 % (Fig 3.4)"),
    Result("robustness-kd", "robustness-kd", title="K_d three times the true one (Fig 3.5)"),
    Result("baxter-7dof", "baxter-7dof", title="Baxter, all seven joints, CT-MPC (Fig 3.7)"),
    Result("king-louie-steps", "king-louie-steps", title="King Louie under CT-MPC (Fig 3.8)"),
    Result("grub-inertia", "grub-inertia", title="The Grub's inertia estimated online (Fig 4.1)"),
    Result("grub-inertia-sweep", "grub-inertia-sweep", title="The Grub's model inertia fixed (Table 4.1)"),
    Result("grub-mrac", "grub-mrac", title="The Grub, 3 lb at the end, unknown (Table 4.2)"),
    Result("king-louie-mrac", "king-louie-mrac", title="King Louie, 3 lb unknown, steps (Table 4.3)"),
    Result("king-louie-mrac-0lb", "king-louie-mrac", ("plant.payload_kg=0",),
           title="King Louie without payload, steps (Table 4.3)"),
    Result("king-louie-mrac-sine", "king-louie-mrac", ("goal.kind=sine",),
           title="King Louie, 3 lb unknown, sine (Fig 4.12)"),
    Result("king-louie-mrac-hold", "king-louie-mrac",
           ("goal.n_steps=1", "goal.hold_s=60", "duration_s=60", "adaptation.warmup_s=0"),
           title="King Louie, 3 lb unknown, one goal held from theta = 0 (Sec 4.2.3)", thesis=False),
    Result("pick-and-place", "pick-and-place", title="Pick and place, 3 lb from 90 s to 210 s (Fig 4.11)"),
    Result("grub-goal", "grub-goal", title="Out of the box: the Grub, the thesis's weights and the tuned ones"),
    Result("king-louie-goal", "king-louie-goal", title="Out of the box: King Louie, all four links"),
    Result("baxter-goal", "baxter-goal", title="Out of the box: Baxter, all seven joints"),
    Result("king-louie-mrac-tuned", "king-louie-mrac-tuned",
           title="King Louie, 3 lb unknown, every controller on the tuned weights", thesis=False),
)
"""Every published result, in the page's order: the one list of what the docs show."""


def result(slug: str) -> Result:
    """The entry of :data:`RESULTS` named ``slug`` (KeyError naming the known ones)."""
    for r in RESULTS:
        if r.slug == slug:
            return r
    raise KeyError(f"no published result {slug!r}; known: {', '.join(r.slug for r in RESULTS)}")


# -- summaries ------------------------------------------------------------------------------


def _round(value: Any) -> Any:
    """``value`` as a summary keeps it: a float as it is (the tables round it as the experiments'
    printed tables do, so a summary's numbers print as the run printed them), NaN as None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def thesis_values(doc: dict, run: dict) -> dict[tuple[int, str], float]:
    """The thesis's numbers for ``run`` of metrics.json ``doc``, by (link, metric).

    As the printed table matches them: a row of the run's payload (within 0.01 kg) and goal
    kind (rows that name neither always match), by the run's label first, else its controller.
    """
    payload = doc["runs"][0]["payload_kg"] if doc.get("runs") else None
    rows = [
        r for r in doc.get("thesis", {}).get("rows", [])
        if (r.get("payload_kg") is None or payload is None or abs(r["payload_kg"] - payload) < 0.01)
        and (r.get("goal") is None or r["goal"] == doc.get("goal_kind"))
    ]
    by_label = {(r["link"], r["metric"]): r["value"] for r in rows if r["controller"] == run["label"]}
    by_name = {(r["link"], r["metric"]): r["value"] for r in rows if r["controller"] == run["controller"]}
    return {**by_name, **by_label}


def summarize(entry: Result, doc: dict) -> dict:
    """What the docs show of one experiment's metrics.json ``doc``: small, committed.

    Per run and link, each metric of :data:`METRICS` as ``[ours, thesis or None]``; the
    estimators' and adaptive laws' summaries, the end effector's, the predictions of
    model-accuracy; the thesis's source and note; the command that reproduces it.
    """
    runs = []
    for run in doc.get("runs", []):
        thesis = thesis_values(doc, run) if entry.thesis else {}
        links = {
            link: {key: [_round(values.get(key)), thesis.get((int(link), key))]
                   for key, _ in METRICS if key in values}
            for link, values in run["links"].items()
        }
        out: dict[str, Any] = {
            "label": run["label"], "controller": run["controller"], "payload_kg": _round(run["payload_kg"]),
            "links": links,
            "step_time_us": {k: _round(run["solve_time_us"][k]) for k in ("median", "p99")},
            "solver_failures": run["solver_failures"],
        }
        if "estimator" in run:
            out["estimator"] = {k: _round(v) for k, v in run["estimator"].items()}
        if "adaptation" in run:
            ad = run["adaptation"]
            out["adaptation"] = {"law": ad["law"],
                                 "theta_settling_5pct_s": _round(ad["theta_settling_5pct_s"]),
                                 "theta_end_of_hold_settling_5pct_s": _round(ad["theta_end_of_hold_settling_5pct_s"])}
        if "end_effector" in run:
            ee = run["end_effector"]
            out["end_effector"] = {"final_distance_m": _round(ee["final_distance_m"]),
                                   "max_distance_m": _round(ee["max_distance_m"]),
                                   "time_to_within_m": ee["time_to_within_m"],
                                   "time_to_within_s": [_round(v) for v in ee["time_to_within_s"]]}
        runs.append(out)
    summary: dict[str, Any] = {
        "slug": entry.slug, "experiment": entry.experiment, "overrides": list(entry.overrides),
        "title": entry.title, "command": entry.command, "plant": doc["plant"], "goal_kind": doc.get("goal_kind"),
        "thesis_source": doc.get("thesis", {}).get("source", "") if entry.thesis else "",
        "thesis_note": doc.get("thesis", {}).get("note", "") if entry.thesis else "",
        "runs": runs,
    }
    if doc.get("predictions"):
        summary["predictions"] = [
            {"method": p["method"], "start_s": p["start_s"],
             "links": {k: {m: _round(v) for m, v in link.items()} for k, link in p["links"].items()}}
            for p in doc["predictions"]
        ]
    return summary


# -- rendering ------------------------------------------------------------------------------


def fmt(value: float | None) -> str:
    """A number as the experiments print it (3 significant digits; ``-`` for none)."""
    if value is None:
        return "-"
    return f"{value:.3g}" if abs(value) < 100 else f"{value:.0f}"


def _cell(pair: list) -> str:
    ours, thesis = pair
    return fmt(ours) + (f" ({fmt(thesis)})" if thesis is not None else "")


def render(summary: dict) -> str:
    """The Markdown of one summary: its title, what it reproduces, the table(s), the notes."""
    lines = [f"### {summary['title']}", ""]
    source = f" Thesis: {summary['thesis_source']}." if summary["thesis_source"] else ""
    lines += [f"`{summary['command']}` on `{summary['plant']}`.{source}", ""]
    if summary.get("predictions"):
        links = list(summary["predictions"][0]["links"])
        lines.append("| method | from (s) | " + " | ".join(f"link {k}: max / end error (deg)" for k in links) + " |")
        lines.append("|---|---|" + "---|" * len(links))
        for p in summary["predictions"]:
            cells = " | ".join(f"{fmt(v['max_error_deg'])} / {fmt(v['end_error_deg'])}" for v in p["links"].values())
            lines.append(f"| {p['method'].upper()} | {fmt(p['start_s'])} | {cells} |")
        return "\n".join(lines) + "\n"
    present = [(k, h) for k, h in METRICS if any(k in link for r in summary["runs"] for link in r["links"].values())]
    lines.append("| controller | link | " + " | ".join(h for _, h in present) + " | step (us, median / p99) |")
    lines.append("|---|---|" + "---|" * len(present) + "---|")
    for r in summary["runs"]:
        for link, values in r["links"].items():
            cells = " | ".join(_cell(values[k]) if k in values else "-" for k, _ in present)
            st = r["step_time_us"]
            lines.append(f"| {r['label']} | {link} | {cells} | {fmt(st['median'])} / {fmt(st['p99'])} |")
    notes = []
    for r in summary["runs"]:
        if "estimator" in r:
            e = r["estimator"]
            within = "never" if e["time_to_within_5pct_s"] is None else f"from {fmt(e['time_to_within_5pct_s'])} s"
            notes.append(f"{r['label']}: inertia {e['initial_kg_m2']:.4f} -> {e['final_kg_m2']:.4f} kg m^2 "
                         f"(true {e['true_kg_m2']:.4f}), within 5 % {within}")
        if "adaptation" in r:
            a = r["adaptation"]
            settle = "never" if a["theta_settling_5pct_s"] is None else f"in {fmt(a['theta_settling_5pct_s'])} s"
            holds = a["theta_end_of_hold_settling_5pct_s"]
            notes.append(f"{r['label']} ({a['law']}): theta settles to 5 % {settle}"
                         + ("" if holds is None else f", its end-of-hold values in {fmt(holds)} s"))
        if "end_effector" in r:
            ee = r["end_effector"]
            times = ", ".join("never" if t is None else f"{fmt(t)} s" for t in ee["time_to_within_s"])
            notes.append(f"{r['label']}: end effector {100 * ee['final_distance_m']:.1f} cm from the goal at the end "
                         f"(at most {100 * ee['max_distance_m']:.1f} cm); within {100 * ee['time_to_within_m']:.0f} cm "
                         f"after each goal change: {times}")
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    if summary["thesis_note"]:
        lines += ["", f"*{summary['thesis_note']}*"]
    return "\n".join(lines) + "\n"


def load_summary(slug: str, directory: Path = SUMMARY_DIR) -> dict:
    """The committed summary ``<directory>/<slug>.json`` (FileNotFoundError naming the command to make it)."""
    path = directory / f"{slug}.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run `python scripts/results.py --run {slug}`")
    return json.loads(path.read_text())


# -- running --------------------------------------------------------------------------------


def run(entry: Result, out_dir: Path) -> dict:
    """Run ``entry``'s experiment with its overrides into ``out_dir`` (metrics.json; no plots or
    recordings); metrics.json's content."""
    from console.experiments.runner import run_experiment
    from console.experiments.schema import load_experiment

    experiment = load_experiment(entry.experiment, list(entry.overrides))
    return run_experiment(experiment, out_dir, record=False, plots=False)


def write_summary(entry: Result, doc: dict, directory: Path = SUMMARY_DIR) -> Path:
    """Write ``summarize(entry, doc)`` to ``<directory>/<slug>.json``; its path."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{entry.slug}.json"
    path.write_text(json.dumps(summarize(entry, doc), indent=1) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    """Summarize (and with ``--run`` first run) the published results; the exit status."""
    parser = argparse.ArgumentParser(prog="scripts/results.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("slugs", nargs="*", help="entries of RESULTS (default: all)")
    parser.add_argument("--run", action="store_true", help="run the experiments again, even where metrics.json exists")
    parser.add_argument("--list", action="store_true", help="print the slugs and their commands")
    args = parser.parse_args(argv)
    if args.list:
        for r in RESULTS:
            print(f"{r.slug:22} {r.command}")
        return 0
    try:
        entries = [result(s) for s in args.slugs] if args.slugs else list(RESULTS)
    except KeyError as err:
        print(f"scripts/results.py: {err.args[0]}", file=sys.stderr)
        return 2
    for entry in entries:
        metrics = RUNS_DIR / entry.slug / "metrics.json"
        if args.run or not metrics.is_file():
            start = time.monotonic()
            print(f"{entry.slug}: {entry.command} ...", flush=True)
            doc = run(entry, metrics.parent)
            print(f"{entry.slug}: ran in {time.monotonic() - start:.0f} s", flush=True)
        else:
            doc = json.loads(metrics.read_text())
        print(f"{entry.slug}: wrote {write_summary(entry, doc).relative_to(REPO_ROOT)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO_ROOT))
    sys.exit(main())
