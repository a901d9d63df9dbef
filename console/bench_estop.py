"""``softarm bench --estop``: does the REST e-stop act at once while the API is busy?

It starts the console as ``softarm serve`` does (:class:`console.bench_load` 's server: its
own process, free loopback ports, a token), puts ``readers`` reads in flight at all times
(each reader loops over the API's heaviest reads: ``GET /api/recordings``,
``GET /api/loop?histograms=true``, ``GET /openapi.json`` and ``GET /api/state``), and then,
``tries`` times, times ``POST /api/estop`` from sending to its answer (the route answers once
the control loop has taken the stop) and releases it again. Beside each e-stop, under the
same load, it times ``GET /api/estop``, which runs in the server's worker pool as every
sync route does: the ratio of the two is what the e-stop would cost if it waited behind
the reads. The readers run in a process of their own, and the e-stop is timed from a client
of its own, so that what is timed is the server's answer, not the bench's queue of answers to
parse. Reported: median and worst of both, how long the loop process took to take each
stop once it got it (the answer's ``latency_ms``), and whether every answer said "engaged".
"""

from __future__ import annotations

import asyncio
import statistics
import time
from dataclasses import dataclass
from typing import Any

import httpx

from console.bench_load import LoadConfig, BenchServer

__all__ = ["EStopBenchConfig", "run_estop_bench", "format_estop_bench"]

_READS = ("/api/recordings", "/api/loop?histograms=true", "/openapi.json", "/api/state")


@dataclass(frozen=True)
class EStopBenchConfig:
    """What ``softarm bench --estop`` measures.

    Attributes:
        plant, controller: what the console runs (King Louie under CT-MPC, as ``make serve``).
        readers: reads kept in flight at all times (60: more than the server's 40 worker threads).
        tries: e-stops timed.
        settle_s: how long the load runs before the first e-stop, and between two.
    """

    plant: str = "king-louie"
    controller: str = "ct-mpc"
    readers: int = 60
    tries: int = 20
    settle_s: float = 0.5

    def __post_init__(self) -> None:
        if self.readers < 0 or self.tries < 1 or self.settle_s < 0:
            raise ValueError("readers >= 0, tries >= 1 and settle_s >= 0, please")


def _spread_ms(values: list[float]) -> dict[str, float]:
    return {"median_ms": statistics.median(values) * 1e3, "worst_ms": max(values) * 1e3, "n": len(values)}


async def _read_until(base_url: str, headers: dict, readers: int, stop: Any, count: Any) -> None:
    """``readers`` reads in flight until ``stop`` is set, each completed one counted in ``count``."""
    limits = httpx.Limits(max_connections=readers + 8, max_keepalive_connections=readers + 8)
    async with httpx.AsyncClient(base_url=base_url, timeout=60.0, limits=limits, headers=headers) as client:
        async def reader(i: int) -> None:
            k = i
            while not stop.is_set():
                try:
                    await client.get(_READS[k % len(_READS)])
                except httpx.HTTPError:  # the server stopping under us at the end
                    return
                with count.get_lock():
                    count.value += 1
                k += 1

        await asyncio.gather(*(reader(i) for i in range(readers)))


def _readers_process(base_url: str, headers: dict, readers: int, stop: Any, count: Any) -> None:
    """The readers' process: their client work (parsing 60 answers at a time) must not queue the
    e-stop's answer in the timing process."""
    asyncio.run(_read_until(base_url, headers, readers, stop, count))


def _measure(server: BenchServer, cfg: EStopBenchConfig) -> dict[str, Any]:
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    stop, count = ctx.Event(), ctx.Value("q", 0)
    readers = ctx.Process(target=_readers_process, name="softarm-bench-readers", daemon=True,
                          args=(server.base_url, dict(server.headers), cfg.readers, stop, count))
    readers.start()
    estop_s, taken_s, pooled_s, engaged = [], [], [], 0
    try:
        deadline = time.monotonic() + 60.0
        while cfg.readers and count.value < cfg.readers and time.monotonic() < deadline:
            time.sleep(0.05)  # every reader has had an answer: all of them are in flight
        time.sleep(cfg.settle_s)
        with httpx.Client(base_url=server.base_url, timeout=60.0, headers=server.headers) as client:
            for _ in range(cfg.tries):
                t0 = time.perf_counter()
                answer = client.post("/api/estop", json={"reason": "bench"})
                estop_s.append(time.perf_counter() - t0)
                body = answer.json() if answer.status_code == 200 else {}
                engaged += body.get("engaged") is True
                if body.get("latency_ms") is not None:
                    taken_s.append(body["latency_ms"] / 1e3)
                t0 = time.perf_counter()
                client.get("/api/estop")
                pooled_s.append(time.perf_counter() - t0)
                client.post("/api/estop/clear")
                time.sleep(cfg.settle_s)
    finally:
        stop.set()
        readers.join(30.0)
        if readers.is_alive():
            readers.terminate()
            readers.join(5.0)
    estop, pooled = _spread_ms(estop_s), _spread_ms(pooled_s)
    return {
        "estop": estop, "pooled_read": pooled, "engaged_answers": engaged, "reads_completed": int(count.value),
        "taken_by_the_loop": _spread_ms(taken_s) if taken_s else None,
        "ratio_median": pooled["median_ms"] / estop["median_ms"] if estop["median_ms"] > 0 else None,
    }


def run_estop_bench(cfg: EStopBenchConfig) -> dict[str, Any]:
    """Start the console, measure, stop it; the results as a JSON-ready dict."""
    with BenchServer(LoadConfig(plant=cfg.plant, controller=cfg.controller)) as server:
        result = _measure(server, cfg)
    return {"config": {"plant": cfg.plant, "controller": cfg.controller, "readers": cfg.readers,
                       "tries": cfg.tries}, **result}


def format_estop_bench(doc: dict[str, Any]) -> str:
    """The results as a short table."""
    c = doc["config"]
    e, p = doc["estop"], doc["pooled_read"]
    lines = [
        f"REST e-stop with {c['readers']} reads in flight ({c['plant']}, {c['controller']}, {c['tries']} tries)",
        f"{'':28} {'median':>9} {'worst':>9}",
        f"{'POST /api/estop (answered)':28} {e['median_ms']:7.1f} ms {e['worst_ms']:7.1f} ms",
    ]
    taken = doc.get("taken_by_the_loop")
    if taken is not None:  # the request's wait in the loop process, from its arrival there
        lines.append(f"{'  of which the loop took':28} {taken['median_ms']:7.2f} ms {taken['worst_ms']:7.2f} ms")
    lines += [
        f"{'GET /api/estop (worker pool)':28} {p['median_ms']:7.1f} ms {p['worst_ms']:7.1f} ms",
        f"pooled / e-stop (median): {doc['ratio_median']:.1f}x; engaged answers {doc['engaged_answers']}/{c['tries']}; "
        f"{doc['reads_completed']} reads completed meanwhile",
    ]
    return "\n".join(lines)
