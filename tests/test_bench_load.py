"""``softarm bench --load`` (console.bench_load) on a short run: it serves, loads, measures and
reports every field. No timing is judged (the machine is shared): only that the numbers are
there, consistent and finite, and that the load really reached the server."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from console.bench_load import LoadConfig, format_load_bench
from console.cli import build_parser, load_bench_config

pytestmark = pytest.mark.realtime  # the loop, its loads and its clients in processes of their own, on the wall clock

PHASE_KEYS = {
    "wall_s", "control_rate_hz", "rate_hz", "ticks", "ticks_written", "ticks_due", "deadlines_met",
    "deadline_misses", "skipped_ticks", "jitter", "start_latency", "latency", "step_time", "loop_rate_hz",
    "real_time_factor", "overruns", "worst", "server_cpu_pct", "load_average_1min", "reference_sleeper",
    "histogram_bin_us", "histograms",
}
LOAD_KEYS = PHASE_KEYS | {
    "requests", "request_rate_hz", "request_errors", "request_error_samples", "requests_by_kind",
    "request_latency_ms", "ws_frame_rates_hz", "ws_frame_bytes_mean", "ws_errors", "viser_messages_per_s",
    "viser_error", "telemetry_clients_on_server",
}


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> tuple[dict, str]:
    """One 3 s load run (and a 2 s idle baseline) through the CLI's handler, its JSON and its table."""
    out = tmp_path_factory.mktemp("bench") / "load.json"
    args = build_parser().parse_args(["bench", "--load", "--duration", "3", "--baseline-s", "2", "--json", str(out)])
    import contextlib
    import io

    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        status = args.handler(args)
    assert status == 0, printed.getvalue()
    return json.loads(Path(out).read_text()), printed.getvalue()


def test_both_phases_report_every_field(bench) -> None:
    doc, _table = bench
    assert set(doc["idle"]) == PHASE_KEYS
    assert set(doc["load"]) == LOAD_KEYS
    assert doc["config"]["duration_s"] == 3.0 and doc["config"]["baseline_s"] == 2.0
    for phase in ("idle", "load"):
        p = doc[phase]
        assert p["rate_hz"] == 300.0  # King Louie under CT-MPC
        assert p["ticks"] > 0 and p["ticks_written"] > 0
        assert p["ticks_due"] == p["ticks_written"] + p["skipped_ticks"]
        assert 0.0 <= p["deadlines_met"] <= 1.0
        assert p["deadline_misses"] <= p["ticks_written"]
        for key in ("jitter", "start_latency", "latency", "step_time"):
            s = p[key]
            assert s is not None and 0 <= s["p50_us"] <= s["p99_us"] <= s["max_us"], (phase, key)
        assert p["control_rate_hz"] > 0 and math.isfinite(p["control_rate_hz"])
        assert p["worst"] and p["worst"][0]["mode"] == "ct-mpc"
        ref = p["reference_sleeper"]
        assert ref["wakes"] > 0 and ref["p99_us"] <= ref["max_us"]
        assert 0.0 <= ref["late_by_a_period"] <= 1.0 and 0.0 <= ref["stalled_fraction"] <= 1.0
    for key, value in doc["ratio"].items():
        assert value is None or (math.isfinite(value) and value >= 0), key


def test_the_load_reached_the_server(bench) -> None:
    doc, _table = bench
    load = doc["load"]
    assert load["request_errors"] == 0, load["request_error_samples"]
    assert load["requests"] > 0 and load["request_rate_hz"] > 0
    assert set(load["requests_by_kind"]) == {"GET /api/state", "GET /api/gains", "PATCH /api/gains", "GET /api/goal"}
    assert len(load["ws_frame_rates_hz"]) == 3 and all(r > 0 for r in load["ws_frame_rates_hz"])
    assert load["ws_errors"] == [] and load["viser_error"] is None
    assert load["viser_messages_per_s"] > 0
    # the server saw the three telemetry clients at the asked rate, while the load ran
    clients = load["telemetry_clients_on_server"]
    assert len(clients) == 3 and all(c["rate_hz"] == 30.0 and c["sent"] > 0 for c in clients)
    assert 0 < load["request_latency_ms"]["p50"] <= load["request_latency_ms"]["p99"] <= load["request_latency_ms"]["max"]


def test_the_table_names_every_row_and_the_verdict(bench) -> None:
    doc, table = bench
    assert table == format_load_bench(doc) + f"\n\nwrote {table.rsplit('wrote ', 1)[1].strip()}\n"
    for label in ("control rate, Hz", "deadlines met, %", "deadline misses", "skipped ticks", "tick jitter",
                  "start latency", "latency (command written)", "controller step", "physics loop",
                  "server process CPU", "machine load average", "reference sleeper", "API requests/s", "API latency", "API errors",
                  "WS frames/s per client", "viser messages/s", "idle (2 s)", "load (3 s)", "load/idle"):
        assert label in table, label
    assert "the 99.9 % target" in table


def test_the_cli_defaults_are_the_issues_numbers() -> None:
    args = build_parser().parse_args(["bench", "--load"])
    resolved = load_bench_config(args)
    assert args.load and resolved.duration_s == 60.0 and resolved.baseline_s == 20.0
    cfg = LoadConfig()
    assert (cfg.clients, cfg.ws_rate_hz, cfg.request_rate_hz, cfg.plant, cfg.controller) == (
        3, 30.0, 50.0, "king-louie", "ct-mpc")


def test_the_extra_loads_run_through_the_load_phase_and_are_gone_after() -> None:
    """--cpu-hogs and --chromium: the processes run while the phase does, none is left after."""
    from console.bench_load import _ExtraLoads

    cfg = LoadConfig(cpu_hogs=2, chromium=True, extra_settle_s=0.5)
    with _ExtraLoads(cfg, "about:blank") as loads:
        procs = list(loads._procs)  # noqa: SLF001
        assert len(procs) == 3 and all(p.poll() is None for p in procs)
        assert any("chromium" in str(p.args[0]) for p in procs)
    assert all(p.poll() is not None for p in procs)
    args = build_parser().parse_args(["bench", "--load", "--cpu-hogs", "1", "--chromium"])
    resolved = load_bench_config(args)
    assert (resolved.cpu_hogs, resolved.chromium) == (1, True)


def test_the_servers_command_keeps_a_token_that_starts_with_a_dash() -> None:
    """One random token in 64 starts with '-': the bench's console must still start with it
    (a separate ``--token -x...`` is read by argparse as a missing value)."""
    from console.bench_load import BenchServer

    server = BenchServer(LoadConfig(plant="grub", controller="open-loop"))
    server.token = "-" + "x" * 31
    args = build_parser().parse_args(server.serve_args())
    assert args.token == server.token and (args.plant, args.controller) == ("grub", "open-loop")
