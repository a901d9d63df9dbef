"""The loop's clocks: the wall clock of a real-time run, and a simulated one.

A runtime reads time only through its clock (a callable returning seconds). In
``softarm serve`` that is :func:`time.perf_counter`; tests, experiments and benchmarks
give it a :class:`SimClock`, which moves only when told, and drive the very same loop
iteration by iteration with :meth:`console.runtime.Runtime.advance`: no thread, no sleep,
the same result on a loaded machine as on an idle one.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["Clock", "SimClock"]

Clock = Callable[[], float]
"""A monotonic clock in seconds."""


class SimClock:
    """A clock that stands still until :meth:`advance` moves it.

    Args:
        t0_s: its time at the start, s.
    """

    def __init__(self, t0_s: float = 0.0) -> None:
        self._t_s = float(t0_s)

    def __call__(self) -> float:
        return self._t_s

    def advance(self, dt_s: float) -> None:
        """Move it ``dt_s`` seconds on (a negative step is refused: time does not go back)."""
        if not dt_s >= 0.0:
            raise ValueError(f"a clock moves forward only, got {dt_s} s")
        self._t_s += float(dt_s)
