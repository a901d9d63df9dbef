"""``softarm bench --estop`` (console.bench_estop) on a short run: every e-stop was answered
"engaged" while the reads were in flight, and each says how long the loop took to take it.
No timing is judged (the machine is shared)."""

from __future__ import annotations

import pytest

from console.bench_estop import EStopBenchConfig, format_estop_bench, run_estop_bench

pytestmark = pytest.mark.realtime  # the loop, its loads and its clients in processes of their own, on the wall clock


def test_a_short_run_reports_every_stop_and_the_loops_part_of_it() -> None:
    doc = run_estop_bench(EStopBenchConfig(readers=8, tries=3, settle_s=0.2))
    assert doc["engaged_answers"] == 3 and doc["reads_completed"] > 0
    for key in ("estop", "pooled_read", "taken_by_the_loop"):
        spread = doc[key]
        assert spread["n"] == 3 and 0.0 <= spread["median_ms"] <= spread["worst_ms"], key
    assert doc["taken_by_the_loop"]["worst_ms"] <= doc["estop"]["worst_ms"]  # a part of the whole wait
    table = format_estop_bench(doc)
    for label in ("POST /api/estop (answered)", "of which the loop took", "GET /api/estop (worker pool)",
                  "engaged answers 3/3"):
        assert label in table, label
