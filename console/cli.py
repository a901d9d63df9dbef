"""The ``softarm`` command line.

Subcommands (each an ``add_<name>_parser`` function that registers its
arguments and a handler)::

    softarm serve [--plant grub|king-louie|baxter] [--controller ct-mpc|open-loop|...]
                  [--host 127.0.0.1] [--port 8000] [--viser-port 8080] [-v]
    softarm experiment NAME_OR_FILE [--out DIR] [--set KEY=VALUE ...] [--list]
    softarm bench [--json FILE] [--ticks N] [--quick]

Heavy modules (numpy, viser, uvicorn) are imported inside the handlers, after
:func:`main` has set the process environment (one BLAS thread: the loop's
matrices are tiny and BLAS threads only add latency).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

__all__ = ["main", "build_parser"]

PLANT_CHOICES = ("grub", "king-louie", "baxter")  # plant.PLANT_NAMES, without importing numpy yet
# console.control.CONTROL_MODES, without importing numpy yet (a test checks they agree)
CONTROLLER_CHOICES = (
    "open-loop", "ct-mpc", "fs-mpc", "ts-mpc", "integrator", "mrac-mpc", "mrac-direct", "composite-mpc",
    "ls-mpc", "rls-mpc", "mhe-mpc",
)


def _cmd_serve(args: argparse.Namespace) -> int:
    """Run the console until Ctrl-C / SIGTERM."""
    # A shorter GIL switch interval lets the 1 kHz loop thread wake on time while
    # the viewer and the servers compute (the default is 5 ms).
    sys.setswitchinterval(0.001)

    from console.serve import PortInUseError, ServeUrls, serve

    def on_ready(urls: ServeUrls) -> None:
        print(f"softarm console: {args.plant}, controller {args.controller}", flush=True)
        print(f"  operator page: {urls.console_url}", flush=True)
        print(f"  3D view:       {urls.viser_url}", flush=True)
        print(f"  API docs:      {urls.docs_url}", flush=True)
        print("Press Ctrl-C to stop.", flush=True)

    try:
        serve(
            args.plant, controller=args.controller, host=args.host, port=args.port,
            viser_port=args.viser_port, on_ready=on_ready,
        )
    except PortInUseError as err:
        print(f"softarm serve: {err}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print("softarm console: stop forced.", file=sys.stderr, flush=True)
        return 130
    print("softarm console stopped.", flush=True)
    return 0


def _common_options() -> argparse.ArgumentParser:
    """Options every subcommand takes."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    return common


def add_serve_parser(subparsers: argparse._SubParsersAction) -> None:
    """``softarm serve``: the live console (REST API, operator page, 3D view)."""
    p = subparsers.add_parser(
        "serve",
        parents=[_common_options()],
        help="run the live console: REST API, operator page and viser 3D view",
        description="Simulate a plant in real time and serve the operator page, the REST API "
        "(docs at /docs) and the viser 3D view, until Ctrl-C.",
    )
    p.add_argument("--plant", choices=PLANT_CHOICES, default="king-louie", help="plant to start with")
    p.add_argument(
        "--controller", choices=CONTROLLER_CHOICES, default="ct-mpc",
        help="control mode to start with; open-loop: the sliders set the inputs (default: %(default)s)",
    )
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: %(default)s)")
    p.add_argument(
        "--port", type=int, default=8000, help="REST API and operator page port (default: %(default)s)"
    )
    p.add_argument(
        "--viser-port",
        type=int,
        default=8080,
        help="viser port; the next free one is taken if busy (default: %(default)s)",
    )
    p.set_defaults(handler=_cmd_serve)


def _cmd_experiment(args: argparse.Namespace) -> int:
    """Run a headless experiment, print its table, write its outputs."""
    from pathlib import Path

    from tqdm import tqdm

    from console.experiments.runner import format_table, run_experiment
    from console.experiments.schema import ExperimentError, load_experiment, named_experiments

    if args.list:
        for name, path in named_experiments().items():
            print(f"{name:20} {path}")
        return 0
    if not args.name:
        print("softarm experiment: give NAME_OR_FILE, or --list", file=sys.stderr)
        return 2
    try:
        experiment = load_experiment(args.name, args.set)
    except ExperimentError as err:
        print(f"softarm experiment: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("recordings") / "experiments" / experiment.name
    bars: dict[str, tqdm] = {}

    def progress(label: str, done: int, total: int) -> None:
        bar = bars.get(label)
        if bar is None:
            bar = bars[label] = tqdm(total=total, desc=f"{label:>16}", unit="tick", leave=True, file=sys.stderr)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    try:
        doc = run_experiment(experiment, out, progress=progress, record=not args.no_record)
    except ExperimentError as err:
        print(f"softarm experiment: {err}", file=sys.stderr)
        return 2
    print(format_table(doc))
    print(f"\nwrote {out / 'metrics.json'} and the plots and recordings beside it")
    return 0


def add_experiment_parser(subparsers: argparse._SubParsersAction) -> None:
    """``softarm experiment``: a headless experiment from a TOML file or a shipped name."""
    p = subparsers.add_parser(
        "experiment",
        parents=[_common_options()],
        help="run a headless experiment and print its table beside the thesis's",
        description="Run a headless experiment (a shipped name, see --list, or a TOML file): prints a "
        "table with the thesis's numbers beside ours and writes metrics.json, PNG plots and one rerun "
        "recording per run into --out.",
    )
    p.add_argument("name", nargs="?", metavar="NAME_OR_FILE", help="a shipped experiment name or a TOML file")
    p.add_argument("--out", metavar="DIR", help="output folder (default: recordings/experiments/NAME)")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override a key by its dotted path, e.g. --set seed=3 --set plant.payload_kg=1.36 (repeatable)",
    )
    p.add_argument("--list", action="store_true", help="list the shipped experiments")
    p.add_argument("--no-record", action="store_true", help="skip the .rrd recordings")
    p.set_defaults(handler=_cmd_experiment)


def _cmd_bench(args: argparse.Namespace) -> int:
    """Controller step times and simulator speed, side by side in one run."""
    from pathlib import Path

    from console.bench import HEADER, format_bench, format_row, run_bench

    print(HEADER, flush=True)
    doc = run_bench(
        ticks=args.ticks, json_path=Path(args.json) if args.json else None,
        on_row=lambda row: print(format_row(row), flush=True),
        **({"baxter_joints": (1, 3, 7)} if args.quick else {}),
    )
    print("\n".join(format_bench(doc).splitlines()[len(doc["controllers"]) + 1 :]))
    if args.json:
        print(f"\nwrote {args.json}")
    return 0


def add_bench_parser(subparsers: argparse._SubParsersAction) -> None:
    """``softarm bench``: medians and ratios of the controllers' step times."""
    p = subparsers.add_parser(
        "bench",
        parents=[_common_options()],
        help="time TS/FS/CT-MPC steps and the simulator, side by side in one run",
        description="Time the full control step (linearize + discretize + build + solve) of TS-, FS- and "
        "CT-MPC on Baxter with 1 to 7 joints (T_c = 20) and King Louie (T_c = 35), per QP backend, in closed "
        "loop against the simulator; print medians, p99s, solver time and the FS/CT and TS/CT ratios, and "
        "the simulator's real-time factor per plant.",
    )
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--ticks", type=int, default=400, help="control ticks per configuration (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="Baxter with 1, 3 and 7 joints only")
    p.set_defaults(handler=_cmd_bench)


def build_parser() -> argparse.ArgumentParser:
    """The ``softarm`` argument parser with all subcommands."""
    parser = argparse.ArgumentParser(
        prog="softarm", description="Lab console for pneumatic soft robot arms."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    add_serve_parser(subparsers)
    add_experiment_parser(subparsers)
    add_bench_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``softarm`` console script; returns the exit status."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return int(args.handler(args))


if __name__ == "__main__":
    sys.exit(main())
