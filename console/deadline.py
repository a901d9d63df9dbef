"""Deadline accounting of the control loop: how late each control tick starts and ends.

Every control tick k has a *due* wall time: the wall time at which the physics
step it runs on (the last one at or before sim time ``k / rate``) is due in real
time (:class:`console.runtime.Runtime` ties physics step s to wall time
``anchor + s * dt``). For each tick whose command reaches the plant,
:class:`DeadlineTracker` records

- the *start latency*: how late the controller step began (start - due);
- the *latency* (completion): how late the command was written (written - due).
  A tick whose command is written more than one control period after it was due
  is a **deadline miss** (the next tick is then due already);
- the *jitter* of the tick period: the interval between the starts of this tick
  and the previous one minus the interval between their due times (the nominal
  period, on the physics grid: 3 or 4 ms at 300 Hz over 1 kHz physics; several
  periods across skipped ticks). Signed it is start_latency_k - start_latency_(k-1);
  its absolute value is what the statistics report;
- the controller's step time.

Kept: counts since the statistics were reset; the worst ``worst_n`` latencies with
their sim time and what ran (mode, start latency, step time); the last
``window_s`` of wall time in preallocated ring buffers, for rolling percentiles;
and cumulative histograms (``HISTOGRAM_BIN_US`` bins) of all four quantities since
the reset, so that percentiles over any longer stretch (a benchmark's minute) are
exact to one bin width. Recording a tick writes a few floats into numpy arrays and
allocates nothing, except when a tick enters the worst-N list.

Not thread-safe on its own: :class:`console.control.ClosedLoop` records under its
lock and copies the raw state under it (:meth:`DeadlineTracker.copy`), and the
percentiles (nearest rank) are computed from that copy outside it (:func:`summarize`).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = [
    "HISTOGRAM_BIN_US",
    "HISTOGRAM_BINS",
    "HISTOGRAM_KEYS",
    "WINDOW_S",
    "WORST_N",
    "Spread",
    "WorstTick",
    "DeadlineStats",
    "DeadlineTracker",
    "histogram_percentile_us",
    "histogram_spread",
    "summarize",
]

WINDOW_S = 5.0
"""Length of the rolling window of the percentiles, wall seconds."""
WORST_N = 10
"""How many of the worst latencies are kept."""
HISTOGRAM_BIN_US = 20.0
"""Width of a histogram bin, us."""
HISTOGRAM_BINS = 1000
"""Bins per histogram (0 .. 20 ms); the last one also holds everything beyond."""
HISTOGRAM_KEYS = ("start_latency", "latency", "jitter", "step_time")
"""The quantities with a histogram (each in us; jitter as its absolute value)."""


@dataclass(frozen=True)
class Spread:
    """Median, 99th percentile and largest value of a quantity, us."""

    p50_us: float
    p99_us: float
    max_us: float


@dataclass(frozen=True)
class WorstTick:
    """One of the worst ticks: how late its command was written, when, and what ran.

    Attributes:
        latency_us: command written minus due, us.
        start_latency_us: controller step started minus due, us.
        step_time_us: the controller step's wall time, us.
        t_s: sim time of the tick.
        mode: the control mode that ran it.
        wall_s: the wall clock (the loop's ``perf_counter``) when the command was written.
    """

    latency_us: float
    start_latency_us: float
    step_time_us: float
    t_s: float
    mode: str
    wall_s: float


@dataclass(frozen=True)
class DeadlineStats:
    """The deadline accounting of the control loop (see the module docstring).

    Attributes:
        period_us: the nominal control period (the deadline after due), us.
        window_s: length of the rolling window, wall seconds.
        ticks: ticks whose command was written since the statistics were reset.
        misses: of those, the ones written more than one period after due.
        window_ticks: ticks written within the last ``window_s``.
        window_misses: misses within the last ``window_s``.
        start_latency: spread of the start latency over the window (None without ticks).
        latency: spread of the completion latency over the window.
        jitter: spread of |tick period - nominal period| over the window (None before
            two ticks).
        step_time: spread of the controller's step time over the window.
        worst: the worst ``WORST_N`` latencies since the reset, worst first.
        histograms: per quantity of :data:`HISTOGRAM_KEYS`, counts per
            ``HISTOGRAM_BIN_US`` bin since the reset (the last bin: everything beyond).
    """

    period_us: float
    window_s: float
    ticks: int
    misses: int
    window_ticks: int
    window_misses: int
    start_latency: Spread | None
    latency: Spread | None
    jitter: Spread | None
    step_time: Spread | None
    worst: tuple[WorstTick, ...]
    histograms: Mapping[str, np.ndarray]


@dataclass(frozen=True)
class _Copy:
    """The tracker's raw state, copied under the caller's lock."""

    period_s: float
    window_s: float
    ticks: int
    misses: int
    stamps: np.ndarray
    values: np.ndarray  # (4, m): start latency, latency, |jitter|, step time, seconds
    worst: tuple[WorstTick, ...]
    histograms: dict[str, np.ndarray]


class DeadlineTracker:
    """Records control ticks (see the module docstring); the caller holds a lock around it.

    Args:
        period_s: the nominal control period: a command written more than this after
            its tick was due is a miss.
        window_s: the rolling window of the percentiles, wall seconds.
        worst_n: how many of the worst latencies to keep.
    """

    def __init__(self, period_s: float, *, window_s: float = WINDOW_S, worst_n: int = WORST_N) -> None:
        if not (period_s > 0.0 and window_s > 0.0 and worst_n >= 1):
            raise ValueError(f"period_s, window_s must be > 0 and worst_n >= 1, got {period_s}, {window_s}, {worst_n}")
        self.period_s = float(period_s)
        self.window_s = float(window_s)
        self.worst_n = int(worst_n)
        # Ticks never come faster than the nominal rate, so this many cover the window.
        capacity = int(math.ceil(window_s / period_s)) + 16
        self._stamps = np.full(capacity, -math.inf)
        self._values = np.zeros((4, capacity))
        self._hist = np.zeros((4, HISTOGRAM_BINS), dtype=np.int64)
        self._next = 0
        self.ticks = 0
        self.misses = 0
        self._prev_start_latency_s: float | None = None
        self._worst: list[WorstTick] = []
        self._worst_keys: list[float] = []  # -latency, ascending: bisect keeps the worst first

    def record(self, due_s: float, start_s: float, step_s: float, done_s: float, t_s: float, mode: str) -> bool:
        """One tick whose command was written at ``done_s`` (wall seconds; due at ``due_s``,
        its controller step began at ``start_s`` and took ``step_s``; sim time ``t_s``).
        Returns whether it missed its deadline."""
        start_latency = start_s - due_s
        latency = done_s - due_s
        prev = self._prev_start_latency_s
        jitter = abs(start_latency - prev) if prev is not None else math.nan
        self._prev_start_latency_s = start_latency
        missed = latency > self.period_s
        self.ticks += 1
        self.misses += missed
        i = self._next
        self._stamps[i] = done_s
        values = self._values
        values[0, i] = start_latency
        values[1, i] = latency
        values[2, i] = jitter
        values[3, i] = step_s
        self._next = (i + 1) % self._stamps.shape[0]
        hist = self._hist
        top = HISTOGRAM_BINS - 1
        scale = 1e6 / HISTOGRAM_BIN_US
        hist[0, min(max(int(start_latency * scale), 0), top)] += 1
        hist[1, min(max(int(latency * scale), 0), top)] += 1
        if jitter == jitter:  # not NaN: the first tick after a reset has no previous one
            hist[2, min(int(jitter * scale), top)] += 1
        hist[3, min(max(int(step_s * scale), 0), top)] += 1
        if len(self._worst) < self.worst_n or latency * 1e6 > self._worst[-1].latency_us:
            self._keep_worst(WorstTick(latency * 1e6, start_latency * 1e6, step_s * 1e6, float(t_s), mode, done_s))
        return bool(missed)

    def copy(self) -> _Copy:
        """The raw state (call under the caller's lock; cheap: a few array copies)."""
        return _Copy(
            self.period_s, self.window_s, self.ticks, self.misses, self._stamps.copy(), self._values.copy(),
            tuple(self._worst), self.histograms_copy(),
        )

    def histograms_copy(self) -> dict[str, np.ndarray]:
        """Copies of the histograms (call under the caller's lock; a few microseconds)."""
        return {key: self._hist[k].copy() for k, key in enumerate(HISTOGRAM_KEYS)}

    @property
    def worst(self) -> tuple[WorstTick, ...]:
        """The worst ticks so far, worst first."""
        return tuple(self._worst)

    def _keep_worst(self, tick: WorstTick) -> None:
        key = -tick.latency_us
        i = bisect.bisect_right(self._worst_keys, key)
        self._worst_keys.insert(i, key)
        self._worst.insert(i, tick)
        del self._worst_keys[self.worst_n :], self._worst[self.worst_n :]


def _spreads(values: np.ndarray) -> list[Spread | None]:
    """One :class:`Spread` per row of ``values`` (seconds), NaN left out; None for a row
    without a finite value. Nearest-rank percentiles from one sort of all rows (a sort of
    a few thousand values is several times cheaper than ``np.percentile``'s partitions)."""
    ordered = np.sort(values, axis=1)  # NaN sort last
    counts = np.isfinite(values).sum(axis=1)
    out: list[Spread | None] = []
    for row, n in zip(ordered, counts):
        if n == 0:
            out.append(None)
            continue
        p50 = row[max(int(math.ceil(0.50 * n)) - 1, 0)]
        p99 = row[max(int(math.ceil(0.99 * n)) - 1, 0)]
        out.append(Spread(float(p50) * 1e6, float(p99) * 1e6, float(row[n - 1]) * 1e6))
    return out


def summarize(raw: _Copy, now_s: float) -> DeadlineStats:
    """The statistics of a :meth:`DeadlineTracker.copy` taken at wall time ``now_s``
    (computed outside the lock)."""
    recent = raw.stamps > now_s - raw.window_s
    values = raw.values[:, recent]
    start_latency, latency, jitter, step_time = _spreads(values)
    return DeadlineStats(
        period_us=raw.period_s * 1e6,
        window_s=raw.window_s,
        ticks=raw.ticks,
        misses=raw.misses,
        window_ticks=int(values.shape[1]),
        window_misses=int(np.count_nonzero(values[1] > raw.period_s)),
        start_latency=start_latency,
        latency=latency,
        jitter=jitter,
        step_time=step_time,
        worst=raw.worst,
        histograms=raw.histograms,
    )


def histogram_percentile_us(counts: np.ndarray | list[int], q: float) -> float | None:
    """The ``q``-th percentile (0..100) of a :data:`HISTOGRAM_BIN_US` histogram, us: the upper
    edge of the bin where the cumulative count reaches ``q`` percent (so never an
    underestimate by more than nothing, nor an overestimate by more than one bin).
    None for an empty histogram; the last bin's edge for values beyond the range."""
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    if total == 0:
        return None
    rank = max(1, int(math.ceil(q / 100.0 * total)))
    index = int(np.searchsorted(np.cumsum(counts), rank))
    return (index + 1) * HISTOGRAM_BIN_US


def histogram_spread(counts: np.ndarray | list[int]) -> Spread | None:
    """p50, p99 and max of a histogram (each the upper edge of its bin), or None when empty."""
    p50 = histogram_percentile_us(counts, 50.0)
    if p50 is None:
        return None
    return Spread(p50, histogram_percentile_us(counts, 99.0), histogram_percentile_us(counts, 100.0))  # type: ignore[arg-type]
