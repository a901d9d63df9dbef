"""The ``softarm`` command line.

Subcommands (each an ``add_<name>_parser`` function that registers its
arguments and a handler)::

    softarm serve [--plant grub|king-louie|baxter] [--controller ct-mpc|open-loop|...]
                  [--host 127.0.0.1] [--token TOKEN | --no-token] [--allow-host NAME ...]
                  [--port 8000] [--viser-port 8080]
                  [--recordings-dir DIR] [--no-record] [--record-rate control|physics]
                  [--keep-recordings-gb GB] [--keep-recordings-days DAYS] [-v]
    softarm experiment NAME_OR_FILE [--out DIR] [--set KEY=VALUE ...] [--list]
    softarm bench [--json FILE] [--ticks N] [--quick]
    softarm bench --load [--duration 60] [--baseline-s 20] [--cpu-hogs N] [--chromium] [--json FILE]
    softarm bench --bridge [--plant king-louie] [--controller ct-mpc] [--duration 20] [--json FILE]
    softarm bench --estop [--readers 60] [--tries 20] [--json FILE]
    softarm bench --soak [--plant grub] [--duration 600] [--cpu-hogs N] [--chromium] [--json FILE]
    softarm recordings list [DIR]          (default DIR: recordings/)
    softarm recordings show FILE [--json]
    softarm recordings compare A.rrd B.rrd [--labels A,B] [--viewer auto|native|web|none] [--json]
    softarm emulate-hardware --plant grub|king-louie|baxter [--port 9090] [--config FILE.toml]
                  [--seed N] [--max-rate HZ] [--ros-version 1|2] [--stats-every S]
    softarm estop [--reason TEXT]         (engages the e-stop of every console you run)
    softarm tune EXPERIMENT --space SPACE.toml [--trials N] [--workers N] [--ray ADDRESS]
                  [--sampler tpe|random|grid|cmaes] [--seed N] [--out DIR] [--no-final]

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

from controllers.catalog import LIVE_MODES
from plant.names import PLANT_NAMES

__all__ = ["main", "build_parser"]

RECORD_RATE_CHOICES = ("control", "physics")  # console.recorder.RECORD_RATES (no numpy yet; a test compares)


SWITCH_INTERVAL_S = 0.001
"""The GIL switch interval of the console's processes (Python's default is 5 ms): the
1 kHz loop thread wakes on time while the viewer, the servers or the rosbridge
client compute; the emulator's physics and publishers share it the same way."""


def _cmd_serve(args: argparse.Namespace) -> int:
    """Run the console until Ctrl-C / SIGTERM."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)

    from console.access import TOKEN_ENV, AccessError, AccessPolicy, serve_token

    given = args.token or os.environ.get(TOKEN_ENV)
    try:  # before anything starts: a console on the network without a token never comes up
        token = serve_token(args.host, given, no_token=args.no_token)
        AccessPolicy.for_serve(args.host, token, allow_hosts=args.allow_host)  # a bad --allow-host
    except AccessError as err:
        print(f"softarm serve: {err}", file=sys.stderr, flush=True)
        return 2

    from console.retention import RetentionPolicy

    try:
        retention = RetentionPolicy.from_options(args.keep_recordings_gb, args.keep_recordings_days)
    except ValueError as err:
        print(f"softarm serve: --keep-recordings-gb/--keep-recordings-days: {err}", file=sys.stderr, flush=True)
        return 2

    from console.loop.process import LoopStartError
    from console.serve import PortInUseError, ServeUrls, serve

    if args.hardware:  # the real robot of a hardware file: its file checked before anything starts
        from plant.hardware.config import HardwareConfigError, load_hardware_config
        from plant.hardware.kinematics import SensorKinematics

        try:
            config = load_hardware_config(args.hardware)
            if args.calibration:
                SensorKinematics.for_plant(config.plant, config).load_calibration(args.calibration)
        except (HardwareConfigError, ValueError, OSError) as err:
            print(f"softarm serve: {err}", file=sys.stderr, flush=True)
            return 2
        args.plant = config.plant

    def on_ready(urls: ServeUrls, runtime) -> None:
        where = f" (the real robot of {args.hardware})" if args.hardware else ""
        print(f"softarm console: {args.plant}{where}, controller {args.controller}", flush=True)
        # a token softarm serve made is printed in the page's URL (the operator has no other way to
        # learn it); one the operator gave is never echoed (logs are read by others)
        page = urls.operator_url if token is not None and not given else urls.console_url
        print(f"  operator page: {page}", flush=True)
        print(f"  3D view:       {urls.viser_url}{' (view-only; the operator page passes the token)' if token else ''}",
              flush=True)
        print(f"  API docs:      {urls.docs_url}", flush=True)
        if args.no_record:
            print("  recordings:    off (--no-record)", flush=True)
        else:
            keeps = f"keeps {retention.describe()}" if retention is not None else "keeps every one"
            print(f"  recordings:    {args.recordings_dir}/ (a row per {'control tick' if args.record_rate == 'control' else 'physics step'}; {keeps})", flush=True)
        print(f"  control loop:  process {runtime.loop_pid}, scheduling {runtime.snapshot().scheduler}", flush=True)
        if token is not None:
            how = ("open the operator page's URL above" if not given
                   else "open the operator page with ?token=<your token>, or type it in the page")
            print(f"  operator token required for every change (view-only without it): {how}, or send it as "
                  "'Authorization: Bearer <token>'", flush=True)
        else:
            print("  no operator token (--no-token): every page of this computer's users may change the plant",
                  flush=True)
        print("Press Ctrl-C to stop.", flush=True)

    try:
        serve(
            args.plant, controller=args.controller, host=args.host, port=args.port,
            viser_port=args.viser_port, on_ready=on_ready, token=token,
            recordings_dir=args.recordings_dir, record=not args.no_record, record_rate=args.record_rate,
            keep_recordings_gb=args.keep_recordings_gb, keep_recordings_days=args.keep_recordings_days,
            hardware_file=args.hardware,
            calibration_file=args.calibration, allow_hosts=args.allow_host,
        )
    except PortInUseError as err:
        print(f"softarm serve: {err}", file=sys.stderr, flush=True)
        return 1
    except LoopStartError as err:
        print(f"softarm serve: {err}", file=sys.stderr, flush=True)
        return 2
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
    p.add_argument("--plant", choices=PLANT_NAMES, default="king-louie", help="plant to start with")
    p.add_argument(
        "--controller", choices=LIVE_MODES, default="ct-mpc",
        help="control mode to start with; open-loop: the sliders set the inputs (default: %(default)s)",
    )
    p.add_argument(
        "--host", default="127.0.0.1",
        help="interface to listen on (default: %(default)s); beyond loopback every read needs the token too",
    )
    p.add_argument(
        "--token", default=None, metavar="TOKEN",
        help="operator token (at least 16 characters; default: $SOFTARM_TOKEN, else a random one made at start "
        "and printed in the operator page's URL): every change over HTTP or in viser needs it; reading stays "
        "open on loopback and needs it beyond",
    )
    p.add_argument(
        "--no-token", action="store_true",
        help="no operator token (loopback only): every page this computer's users open may change the plant",
    )
    p.add_argument(
        "--allow-host", action="append", default=[], metavar="NAME",
        help="accept requests for this Host name too (repeatable), e.g. the lab PC's name on the network; "
        "loopback names and --host are always accepted, any other Host gets 403 (DNS rebinding)",
    )
    p.add_argument(
        "--port", type=int, default=8000, help="REST API and operator page port (default: %(default)s)"
    )
    p.add_argument(
        "--viser-port",
        type=int,
        default=8080,
        help="viser port; the next free one is taken if busy (default: %(default)s)",
    )
    p.add_argument(
        "--recordings-dir", metavar="DIR", default=os.environ.get("SOFTARM_RECORDINGS_DIR", "recordings"),
        help="where each run's rerun recording goes (default: $SOFTARM_RECORDINGS_DIR or %(default)s)",
    )
    p.add_argument("--no-record", action="store_true", help="do not record the runs")
    p.add_argument(
        "--record-rate", choices=RECORD_RATE_CHOICES, default="control",
        help="a recorded row per control tick (control, the default) or per physics step the loop reads "
        "(physics: the arm between ticks too, about three times the size)",
    )
    p.add_argument(
        "--keep-recordings-gb", type=float, default=None, metavar="GB",
        help="keep the newest GB gigabytes of live recordings and remove older ones (default: keep all; "
        "the one being written is never removed, nor experiments and tuning studies)",
    )
    p.add_argument(
        "--keep-recordings-days", type=float, default=None, metavar="DAYS",
        help="remove live recordings older than DAYS days (default: keep all)",
    )
    p.add_argument(
        "--hardware", metavar="FILE.toml", default=None,
        help="drive the real robot of this hardware file over rosbridge (plant/hardware/examples/; the plant "
        "comes from the file); `softarm emulate-hardware` stands in for the robot",
    )
    p.add_argument("--calibration", metavar="FILE.json", default=None,
                   help="zero-pose calibration of the IMU or trackers (with --hardware)")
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


def load_bench_config(args: argparse.Namespace):
    """`softarm bench --load`'s LoadConfig from the command line (60 s under load by default)."""
    from console.bench_load import LoadConfig

    return LoadConfig(duration_s=60.0 if args.duration is None else args.duration, baseline_s=args.baseline_s,
                      cpu_hogs=args.cpu_hogs, chromium=args.chromium)


def _cmd_bench_load(args: argparse.Namespace) -> int:
    """The control loop's deadlines with the console idle and under a browser's load."""
    from pathlib import Path

    from tqdm import tqdm

    from console.bench_load import format_load_bench, run_load_bench

    cfg = load_bench_config(args)
    bars: list[tqdm] = []

    def on_phase(name: str, length_s: float):
        for bar in bars:
            bar.close()
        bar = tqdm(total=round(length_s, 1), desc=f"{name:>5}", unit="s", file=sys.stderr,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s {postfix}")
        bars.append(bar)

        def progress(elapsed_s: float, loop: dict) -> None:
            bar.update(round(elapsed_s, 1) - bar.n)
            if loop:
                bar.set_postfix_str(f"misses {loop.get('deadline_misses')} skipped {loop.get('skipped_ticks')}")

        return progress

    try:
        doc = run_load_bench(cfg, json_path=Path(args.json) if args.json else None, on_phase=on_phase)
    except (RuntimeError, ValueError) as err:
        print(f"softarm bench --load: {err}", file=sys.stderr)
        return 1
    finally:
        for bar in bars:
            bar.close()
    print(format_load_bench(doc))
    if args.json:
        print(f"\nwrote {args.json}")
    return 0


def _cmd_bench_bridge(args: argparse.Namespace) -> int:
    """The control loop through rosbridge to the emulator, beside the simulator."""
    from pathlib import Path

    from tqdm import tqdm

    from console.bench_bridge import BridgeBenchConfig, format_bridge_bench, run_bridge_bench

    sys.setswitchinterval(SWITCH_INTERVAL_S)  # as `softarm serve` runs its loop

    try:
        cfg = BridgeBenchConfig(plant=args.plant or "king-louie", controller=args.controller or "ct-mpc",
                                duration_s=20.0 if args.duration is None else args.duration)
    except ValueError as err:
        print(f"softarm bench --bridge: {err}", file=sys.stderr)
        return 2
    bars: dict[str, tqdm] = {}

    def on_progress(phase: str, elapsed_s: float, length_s: float) -> None:
        if phase not in bars:
            for bar in bars.values():
                bar.close()
            bars[phase] = tqdm(total=round(length_s), desc=f"{phase:>9}", unit="s", file=sys.stderr,
                               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} s")
        bar = bars[phase]
        bar.update(round(elapsed_s) - bar.n)

    try:
        doc = run_bridge_bench(cfg, json_path=Path(args.json) if args.json else None, on_progress=on_progress)
    except Exception as err:  # noqa: BLE001 - the emulator, the bridge: say what failed
        print(f"softarm bench --bridge: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    finally:
        for bar in bars.values():
            bar.close()
    print(format_bridge_bench(doc))
    if args.json:
        print(f"\nwrote {args.json}")
    return 0


def _bench_report(table: str, doc: dict, json_path: str | None) -> int:
    """Print a benchmark's table and, with ``--json``, write its results there."""
    import json

    print(table)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(doc, f, indent=2)
        print(f"\nwrote {json_path}")
    return 0


def _cmd_bench_estop(args: argparse.Namespace) -> int:
    """The REST e-stop's latency with the API busy (console.bench_estop)."""
    from console.bench_estop import EStopBenchConfig, format_estop_bench, run_estop_bench

    try:
        doc = run_estop_bench(EStopBenchConfig(readers=args.readers, tries=args.tries))
    except (RuntimeError, ValueError) as err:
        print(f"softarm bench --estop: {err}", file=sys.stderr)
        return 1
    return _bench_report(format_estop_bench(doc), doc, args.json)


def _cmd_bench_soak(args: argparse.Namespace) -> int:
    """Minutes through the emulator under load: watchdog latches, topic gaps, the robot killed."""
    from console.bench_soak import SoakConfig, format_soak_bench, run_soak_bench

    cfg = SoakConfig(plant=args.plant or "grub", controller=args.controller or "ct-mpc",
                     duration_s=600.0 if args.duration is None else args.duration,
                     cpu_hogs=args.cpu_hogs, chromium=args.chromium)
    last = [-60.0]

    def progress(elapsed_s: float, seen: dict) -> None:
        if elapsed_s - last[0] >= 60.0:
            last[0] = elapsed_s
            print(f"  {elapsed_s:5.0f} s: {seen['latches']} latches so far", file=sys.stderr, flush=True)

    try:
        doc = run_soak_bench(cfg, progress)
    except (RuntimeError, OSError) as err:
        print(f"softarm bench --soak: {err}", file=sys.stderr)
        return 1
    return _bench_report(format_soak_bench(doc), doc, args.json)


def _cmd_bench(args: argparse.Namespace) -> int:
    """Controller step times and simulator speed, side by side in one run."""
    from pathlib import Path

    if sum((args.load, args.bridge, args.estop, args.soak)) > 1:
        print("softarm bench: --load, --bridge, --estop and --soak are separate benchmarks; pick one", file=sys.stderr)
        return 2
    if args.estop:
        return _cmd_bench_estop(args)
    if args.soak:
        return _cmd_bench_soak(args)
    if args.load:
        return _cmd_bench_load(args)
    if args.bridge:
        return _cmd_bench_bridge(args)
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
    p.add_argument(
        "--load", action="store_true",
        help="instead: run `softarm serve` (King Louie, CT-MPC) and measure its control deadlines idle and under "
        "3 telemetry WebSocket clients, a viser client and 50 API requests/s (console.bench_load)",
    )
    p.add_argument(
        "--bridge", action="store_true",
        help="instead: the console's control loop on the simulator, then through rosbridge to the hardware "
        "emulator in its own process; deadlines, sensor and command latency side by side (console.bench_bridge)",
    )
    p.add_argument(
        "--estop", action="store_true",
        help="instead: run `softarm serve` and time POST /api/estop with --readers reads in flight, beside a "
        "read from the worker pool (console.bench_estop)",
    )
    p.add_argument("--cpu-hogs", type=int, default=0, metavar="N",
                   help="--load: N CPU-bound processes beside the console through the load phase (default: 0)")
    p.add_argument("--chromium", action="store_true",
                   help="--load: Debian's headless Chromium showing the operator page (its 3D view) through the load phase")
    p.add_argument(
        "--soak", action="store_true",
        help="instead: `softarm serve --hardware` on the emulator (a shipped hardware file) for --duration (600 s) "
        "beside --cpu-hogs/--chromium: watchdog latches, topic gaps, then the robot killed (console.bench_soak)",
    )
    p.add_argument("--readers", type=int, default=60, help="--estop: reads kept in flight (default: %(default)s)")
    p.add_argument("--tries", type=int, default=20, help="--estop: e-stops timed (default: %(default)s)")
    p.add_argument("--plant", choices=PLANT_NAMES, help="--bridge: the robot (king-louie); --soak: (grub)")
    p.add_argument("--controller", help="--bridge: the control mode (ct-mpc)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="--load: seconds under load (60); --bridge: seconds per phase (20)")
    p.add_argument("--baseline-s", type=float, default=20.0, metavar="S",
                   help="--load: seconds of the idle baseline, measured first (default: %(default)s)")
    p.set_defaults(handler=_cmd_bench)


def _cmd_recordings_list(args: argparse.Namespace) -> int:
    """Every .rrd under DIR, newest first, one line each."""
    from pathlib import Path

    from console.recording import format_size, list_recordings

    directory = Path(args.dir)
    try:
        rows = list_recordings(directory)
    except FileNotFoundError:
        print(f"softarm recordings list: {directory}: no such directory", file=sys.stderr)
        return 2
    if not rows:
        print(f"no recordings (.rrd) under {directory}")
        return 0
    width = max(len("recording"), *(len(r["path"]) for r in rows))
    header = f"{'recording':<{width}}  {'size':>9}  {'duration':>9}  {'plant':<11} {'controller':<14} label"
    print(header)
    print("-" * len(header))
    for r in rows:
        if r["error"]:
            print(f"{r['path']:<{width}}  {format_size(r['size_bytes']):>9}  {'-':>9}  unreadable: {r['error']}")
            continue
        duration = f"{r['duration_s']:.2f} s"
        print(f"{r['path']:<{width}}  {format_size(r['size_bytes']):>9}  {duration:>9}  "
              f"{r['plant'] or '-':<11} {r['controller'] or '-':<14} {r['label'] or '-'}")
    print(f"\n{len(rows)} recording(s) under {directory}")
    return 0


def _cmd_recordings_show(args: argparse.Namespace) -> int:
    """A recording's summary and the step metrics recomputed from it."""
    import json
    from pathlib import Path

    from console.recording import RecordingError, format_size, recording_metrics, recording_summary

    path = Path(args.file)
    try:
        doc = recording_metrics(path)
        error = None
    except RecordingError as err:
        error = err
        try:  # a recording without q and goal still has a summary
            doc = {**recording_summary(path), "goal_kind": None, "links": {}}
        except RecordingError:
            print(f"softarm recordings show: {err}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps({**doc, "metrics_error": None if error is None else str(error)}, indent=2))
        return 0
    print(f"recording: {doc['path']} ({format_size(doc['size_bytes'])})")
    for key, value in doc["meta"].items():
        print(f"  {key + ':':<16} {value if not isinstance(value, (dict, list)) else json.dumps(value)}")
    print(f"  {'duration:':<16} {doc['duration_s']:.3f} s")
    print(f"  {'samples:':<16} {doc['samples']}")
    print("entities:")
    width = max((len(e) for e in doc["entities"]), default=0)
    for entity, info in doc["entities"].items():
        names = f"  ({', '.join(info['names'])})" if info["names"] else ""
        print(f"  {entity:<{width}}  {info['columns']:>3} column(s){names}")
    if error is not None:
        print(f"metrics: {error}")
        return 0
    if not doc["links"]:
        print("metrics: no goal moves in this recording")
        return 0
    from controllers.metrics import LINK_METRIC_NAMES, metric_heading

    print(f"metrics recomputed from the file (goal: {doc['goal_kind']}):")
    # the metrics' catalog, in its order: those the file gives (a sine's links have the RMS only)
    columns = [(name, metric_heading(name)) for name in LINK_METRIC_NAMES
               if any(name in m for m in doc["links"].values())]
    widths = [max(len(heading), 9) for _, heading in columns]
    print(f"  {'link':>4}" + "".join(f"  {heading:>{w}}" for (_, heading), w in zip(columns, widths)))
    for link, m in doc["links"].items():
        cells = ("-" if m.get(name) is None else f"{m[name]:.3f}" for name, _ in columns)
        print(f"  {link:>4}" + "".join(f"  {cell:>{w}}" for cell, w in zip(cells, widths)))
    return 0


def _cmd_recordings_compare(args: argparse.Namespace) -> int:
    """Two recordings' metrics side by side, and both in rerun's viewer on a shared timeline."""
    import json
    import tempfile
    from pathlib import Path

    from console.recording import RecordingError, compare_recordings, format_comparison, write_comparison

    a, b = Path(args.a), Path(args.b)
    labels = tuple(args.labels.split(",", 1)) if args.labels else ("A", "B")
    if len(labels) != 2 or not all(label.strip() for label in labels):
        print("softarm recordings compare: --labels wants two names: A,B", file=sys.stderr)
        return 2
    labels = (labels[0].strip(), labels[1].strip())
    try:
        doc = compare_recordings(a, b)
    except RecordingError as err:
        print(f"softarm recordings compare: {err}", file=sys.stderr)
        return 2
    viewer = args.viewer or ("none" if args.json else "auto")
    out = Path(args.out) if args.out else None
    if viewer != "none" or out is not None:
        out = out or Path(tempfile.gettempdir()) / "softarm-compare" / f"{a.stem}--{b.stem}.rrd"
        write_comparison(a, b, out, labels=labels, align=args.align)
    if args.json:
        print(json.dumps({**doc, "comparison_file": None if out is None else str(out)}, indent=2))
    else:
        print(format_comparison(doc, labels))
        for side in ("a", "b"):
            if doc[side]["metrics_error"]:
                print(f"{labels[side == 'b']}: {doc[side]['metrics_error']}")
        if out is not None:
            print(f"\nboth in one file (first samples at t = 0: --align {args.align}): {out}")
    if viewer == "none":
        return 0
    return _open_comparison(out, viewer)


def _open_comparison(path, viewer: str) -> int:
    """Open the comparison file in rerun: its native viewer (a window; ``auto`` when there is a
    display), or its web viewer on 127.0.0.1 until Ctrl-C."""
    import os
    import signal
    import subprocess
    from pathlib import Path

    from console.api_recordings import RerunViewerError, RerunWebViewer, _rerun_command

    if viewer == "auto":
        viewer = "native" if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or sys.platform in (
            "darwin", "win32") else "web"
    if viewer == "native":
        try:
            subprocess.Popen([*_rerun_command(), str(path)], stdin=subprocess.DEVNULL, start_new_session=True)
        except OSError as err:
            print(f"softarm recordings compare: cannot start rerun: {err}; open {path} with `rerun`", file=sys.stderr)
            return 1
        print(f"opened in rerun's viewer (rerun {path})")
        return 0
    web = RerunWebViewer()
    try:
        url, _port, _grpc = web.open(Path(path).resolve())
    except RerunViewerError as err:
        print(f"softarm recordings compare: {err}", file=sys.stderr)
        return 1
    print(f"rerun's web viewer: {url}\nPress Ctrl-C to stop it.", flush=True)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM too: stop the viewer, then exit
    try:
        while True:
            signal.pause()
    except KeyboardInterrupt:
        pass
    finally:
        web.close()
    return 0


def add_recordings_parser(subparsers: argparse._SubParsersAction) -> None:
    """``softarm recordings list|show|compare``: review rerun recordings without the server."""
    p = subparsers.add_parser(
        "recordings",
        help="list rerun recordings, show one with its metrics recomputed, or compare two",
        description="Review the .rrd recordings of runs and experiments without the server.",
    )
    sub = p.add_subparsers(dest="recordings_command", metavar="ACTION", required=True)
    ls = sub.add_parser(
        "list", parents=[_common_options()], help="every .rrd under DIR, newest first",
        description="List every .rrd under DIR (recursively), newest first: size, duration, plant, "
        "controller and label. Exit status 2 when DIR does not exist.",
    )
    ls.add_argument("dir", nargs="?", default="recordings", metavar="DIR",
                    help="folder to search (default: %(default)s/)")
    ls.set_defaults(handler=_cmd_recordings_list)
    show = sub.add_parser(
        "show", parents=[_common_options()], help="a recording's summary and its step metrics",
        description="Print a recording's meta/run fields, duration, samples and entities, and the step "
        "metrics (RMS, q_goal error, rise 95%%, settle 5%%, overshoot) recomputed from plant/q_deg and "
        "goal/q_deg for the links whose goal moves. Exit status 2 when FILE is not a recording.",
    )
    show.add_argument("file", metavar="FILE", help="a .rrd recording")
    show.add_argument("--json", action="store_true", help="print the summary and metrics as JSON")
    show.set_defaults(handler=_cmd_recordings_show)
    compare = sub.add_parser(
        "compare", parents=[_common_options()], help="two recordings' metrics side by side, both in rerun",
        description="Print two recordings' metrics side by side (plant, controller, the weights at the start, "
        "the step metrics of each moving link, every joint's RMS tracking error, step times, deadline misses, "
        "events), write both into one .rrd on a shared timeline (each run's first sample at t = 0) laid out to "
        "compare them, and open it in rerun's viewer. Exit status 2 when a FILE is not a recording.",
    )
    compare.add_argument("a", metavar="A.rrd", help="the first recording")
    compare.add_argument("b", metavar="B.rrd", help="the second recording")
    compare.add_argument("--labels", metavar="A,B", default=None,
                         help="what to call them in the table and the viewer (default: A,B)")
    compare.add_argument("--out", metavar="FILE.rrd", default=None,
                         help="where the comparison file goes (default: a file in the system's temporary folder)")
    compare.add_argument("--align", choices=("start", "none"), default="start",
                         help="start: both runs from t = 0; none: their sim times as recorded (default: %(default)s)")
    compare.add_argument("--viewer", choices=("auto", "native", "web", "none"), default=None,
                         help="native: rerun's window; web: rerun's web viewer on 127.0.0.1 until Ctrl-C; auto: "
                         "native with a display, else web; none: no viewer (default: auto, none with --json)")
    compare.add_argument("--json", action="store_true", help="print both sides' metrics and the rows as JSON")
    compare.set_defaults(handler=_cmd_recordings_compare)


def _cmd_emulate_hardware(args: argparse.Namespace) -> int:
    """Serve a robot's rosbridge topics over the simulator until Ctrl-C / SIGTERM."""
    import signal
    import threading

    sys.setswitchinterval(SWITCH_INTERVAL_S)  # the physics and the publishers share the GIL
    from pathlib import Path

    from plant.hardware.emulator import EmulatorError, HardwareEmulator, default_config_path, load_config

    path = Path(args.config) if args.config else default_config_path(args.plant)
    try:
        config = load_config(path)
        port = config.rosbridge.port if args.port is None else args.port
        emulator = HardwareEmulator(args.plant, config, port=port, seed=args.seed,
                                    max_publish_hz=args.max_rate, ros_version=args.ros_version)
        emulator.start()
    except (EmulatorError, OSError, ValueError) as err:
        print(f"softarm emulate-hardware: {err}", file=sys.stderr, flush=True)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"softarm hardware emulator: {args.plant} ({path})", flush=True)
    print(f"  rosbridge v2 on {emulator.url}", flush=True)
    for name, topic in emulator.stats()["topics"].items():
        print(f"  publishes {name} [{topic['type']}] at {topic['target_hz']:g} Hz "
              f"(configured {topic['configured_hz']:g} Hz)", flush=True)
    for name, type_ in emulator.topic_names().items():
        if name not in emulator.stats()["topics"]:
            print(f"  listens to {name} [{type_}]", flush=True)
    print("Press Ctrl-C to stop.", flush=True)
    try:
        while not stop.wait(args.stats_every or None):
            print(emulator.format_stats(), flush=True)
    finally:
        emulator.stop()
    print(emulator.format_stats(), flush=True)
    print("softarm hardware emulator stopped.", flush=True)
    return 0


def add_emulate_hardware_parser(subparsers: argparse._SubParsersAction) -> None:
    """``softarm emulate-hardware``: a robot's rosbridge server, backed by the simulator."""
    p = subparsers.add_parser(
        "emulate-hardware",
        parents=[_common_options()],
        help="serve a robot's ROS topics over rosbridge (WebSocket), backed by the simulator",
        description="Stand in for a lab robot: simulate the plant in real time (1 kHz) and serve its sensor "
        "and command topics over the rosbridge v2 protocol on 127.0.0.1, as named in its hardware file. "
        "Faults are injected at run time by publishing JSON on /emulator/fault (std_msgs/String), e.g. "
        '{"fault": "drop", "topic": "/vive/tracker_hand", "duration_s": 1.0}.',
    )
    p.add_argument("--plant", choices=PLANT_NAMES, required=True, help="the robot to emulate")
    p.add_argument(
        "--port", type=int, default=None,
        help="rosbridge port on 127.0.0.1 (default: the hardware file's rosbridge.port, 9090 if absent; 0: any free)",
    )
    p.add_argument(
        "--config", metavar="FILE.toml", default=None,
        help="hardware file (default: plant/hardware/examples/<plant>.toml)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise (default: %(default)s)")
    p.add_argument(
        "--max-rate", type=float, default=500.0, metavar="HZ",  # plant.hardware.emulator.DEFAULT_MAX_PUBLISH_HZ
        help="cap on every sensor topic's publish rate; the boards' 1 kHz is not quite sustained "
        "in Python (default: %(default)s)",
    )
    p.add_argument("--ros-version", type=int, choices=(1, 2), default=1,
                   help="header stamps as ROS 1 (secs, nsecs, seq) or ROS 2 (sec, nanosec) (default: %(default)s)")
    p.add_argument(
        "--stats-every", type=float, default=0.0, metavar="S",
        help="print the achieved rates every S seconds (default: only on exit)",
    )
    p.set_defaults(handler=_cmd_emulate_hardware)


def _cmd_tune(args: argparse.Namespace) -> int:
    """Search an experiment's gains on the simulator (console.tuning)."""
    from pathlib import Path

    from tqdm import tqdm

    from console.tuning.report import format_comparison
    from console.tuning.space import SpaceError, load_space
    from console.tuning.study import StudyError, TuneOptions, run_tuning

    try:
        opts = TuneOptions(trials=args.trials, workers=args.workers, sampler=args.sampler, seed=args.seed,
                           ray=args.ray, final_runs=not args.no_final)
        space = load_space(args.experiment, args.space)
    except (SpaceError, ValueError) as err:
        print(f"softarm tune: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("tuning") / Path(args.experiment).stem
    n_var = len(space.robust.combinations())
    print(f"tuning {space.controller_label} of {args.experiment}: {len(space.params)} parameters, "
          f"{opts.trials} trials x {n_var} run(s), {opts.workers} worker(s) on "
          f"{'Ray ' + opts.ray if opts.ray else 'a local process pool'}; minimizing {space.objective.text()}"
          + (f", {', '.join(c.text() for c in space.objective.constraints)}" if space.objective.constraints else "")
          + f"\nstudy: {out / 'study.db'} (run the same command again to resume)", file=sys.stderr)
    bar = tqdm(total=opts.trials, desc="trials", unit="trial", file=sys.stderr)

    def on_progress(status: dict) -> None:
        bar.update(status["trials_done"] - bar.n)
        best = status["best"]
        if best:
            bar.set_postfix_str(f"best {best['value']:.4g} (trial {best['trial']}), failed {status['trials_failed']}")

    try:
        status = run_tuning(space, out, opts, on_progress=on_progress)
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: the finished trials are kept in {out / 'study.db'}; run the same command to go on",
              file=sys.stderr)
        return 130
    except (StudyError, RuntimeError) as err:
        bar.close()
        print(f"softarm tune: {err}", file=sys.stderr)
        return 1
    bar.close()
    best, defaults = status["best"], status["defaults"]
    if best is None:
        print("no trial finished; see trials.csv for the errors")
        return 1
    print(f"best: trial {best['trial']}, objective {best['value']:.4g}"
          + ("" if best["feasible"] else " (NO trial met the constraints)")
          + (f" against {defaults['value']:.4g} with the defaults (trial 0)" if defaults else ""))
    for name, value in best["params"].items():
        print(f"  {name} = {value:.6g}")
    final = status.get("final") or {}
    if final.get("comparison"):
        print("\nthe full experiment, defaults -> tuned:")
        print(format_comparison(final))
    print(f"\nwrote {out}/: trials.csv, objective.png, slices.png"
          + (", importance.png" if final.get("importance") else "")
          + (", best-preset.toml" if final.get("preset") else "")
          + (", defaults/ and best/ (full runs, the best's recording)" if final.get("comparison") else ""))
    return 0


def add_tune_parser(subparsers: argparse._SubParsersAction) -> None:
    """``softarm tune``: search gains on many simulated runs."""
    from console.tuning.study import SAMPLERS

    p = subparsers.add_parser(
        "tune",
        parents=[_common_options()],
        help="search an experiment's gains on the simulator (Optuna), locally or on Ray",
        description="Search the keys of a space file (ranges, log scales, integers) for the lowest objective "
        "(a metric of metrics.json, per link or overall, with constraints), each trial a seeded simulated "
        "experiment; optionally worst-cased over seeds and plant variations. The study persists in "
        "OUT/study.db: the same command resumes it. Writes trials.csv, plots, best-preset.toml and full "
        "runs of the defaults and the best into OUT.",
    )
    p.add_argument("experiment", help="a shipped experiment name or a TOML file")
    p.add_argument("--space", required=True, metavar="SPACE.toml",
                   help="what to search (console/tuning/spaces/ has one per shipped experiment)")
    p.add_argument("--trials", type=int, default=30, help="trials in all, the defaults included (%(default)s)")
    p.add_argument("--workers", type=int, default=2, help="trials run at once (%(default)s)")
    p.add_argument("--ray", metavar="ADDRESS", help="run the trials as Ray tasks: 'local' starts a local Ray "
                   "instance, else the address of a running cluster (needs softarm[ray])")
    p.add_argument("--sampler", choices=SAMPLERS, default="tpe", help="Optuna's sampler (%(default)s)")
    p.add_argument("--seed", type=int, default=0, help="the sampler's seed (%(default)s)")
    p.add_argument("--out", metavar="DIR", help="output folder (default tuning/<experiment>)")
    p.add_argument("--no-final", action="store_true", help="skip the full runs of the defaults and the best")
    p.set_defaults(handler=_cmd_tune)


def _version() -> str:
    """The installed distribution's version (pyproject.toml's), for ``softarm --version``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("softarm")
    except PackageNotFoundError:  # a source tree that was never installed
        return "(not installed)"


def _cmd_estop(args: argparse.Namespace) -> int:
    """Engage the e-stop of every console this user runs, straight at its loop process."""
    from console.loop.process import engage_estop_everywhere

    said = engage_estop_everywhere(args.reason)
    if not said:
        print("softarm estop: no console of yours is running", file=sys.stderr)
        return 1
    for line in said:
        print(line)
    return 0 if all("e-stop engaged" in line for line in said) else 1


def add_estop_parser(subparsers: argparse._SubParsersAction) -> None:
    """``softarm estop``: the e-stop from a terminal, whatever the browser or the UI is doing."""
    p = subparsers.add_parser(
        "estop",
        parents=[_common_options()],
        help="engage the e-stop of every console you run (straight at its control loop)",
        description="Engage the emergency stop of every `softarm serve` this user runs, over its control loop "
        "process's local socket: it acts within one control period even while the console's web server is "
        "busy or stopped. Clearing it needs the operator page (and its token).",
    )
    p.add_argument("--reason", default="softarm estop", help="shown with the e-stop (default: %(default)s)")
    p.set_defaults(handler=_cmd_estop)


def build_parser() -> argparse.ArgumentParser:
    """The ``softarm`` argument parser with all subcommands."""
    parser = argparse.ArgumentParser(
        prog="softarm", description="Lab console for pneumatic soft robot arms."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    add_serve_parser(subparsers)
    add_experiment_parser(subparsers)
    add_bench_parser(subparsers)
    add_recordings_parser(subparsers)
    add_emulate_hardware_parser(subparsers)
    add_tune_parser(subparsers)
    add_estop_parser(subparsers)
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
