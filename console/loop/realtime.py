"""Real-time scheduling for the control loop's thread, where the machine allows it.

:func:`make_realtime` is called by the loop thread itself as it starts (Linux applies a
scheduling policy and a CPU affinity to the calling thread): it asks for ``SCHED_FIFO``
at :data:`FIFO_PRIORITY` (above every ordinary process, below the kernel's own
real-time threads), else a nice level of :data:`NICE_LEVEL`, else stays as it is; and,
on a machine with two or more CPUs, pins the thread to the last one. A lab computer may
refuse both without ``CAP_SYS_NICE`` (or an ``rtprio`` limit in
``/etc/security/limits.conf``): the console runs all the same and says what it got,
e.g. ``"fifo 50, cpu 1"``, ``"nice -10, cpu 1"`` or ``"normal: no permission, cpu 1"``
(``GET /api/loop``'s ``scheduler``, and the start-up banner).

The kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by
default) keeps a runaway FIFO thread from taking its CPU whole; the loop sleeps between
ticks in any case.
"""

from __future__ import annotations

import logging
import os

__all__ = ["FIFO_PRIORITY", "NICE_LEVEL", "make_realtime", "loop_cpu"]

logger = logging.getLogger(__name__)

FIFO_PRIORITY = 50
"""The SCHED_FIFO priority asked for (1..99; the middle, as ros2_control's examples use)."""
NICE_LEVEL = -10
"""The nice level asked for when SCHED_FIFO is refused."""


def loop_cpu() -> int | None:
    """The CPU the loop thread is pinned to: the last this process may use, when it may use two or more."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return allowed[-1] if len(allowed) >= 2 else None


def make_realtime(*, fifo: bool = True, pin: bool = True) -> str:
    """Give the calling thread the best scheduling the machine allows; returns what it got."""
    policy = "normal"
    if fifo and hasattr(os, "SCHED_FIFO"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
            policy = f"fifo {FIFO_PRIORITY}"
        except (PermissionError, OSError) as err:
            logger.info("SCHED_FIFO refused (%s); trying nice %d", err, NICE_LEVEL)
    if policy == "normal":
        try:
            current = os.getpriority(os.PRIO_PROCESS, 0)
            if current > NICE_LEVEL:
                os.setpriority(os.PRIO_PROCESS, 0, NICE_LEVEL)  # on Linux, PRIO_PROCESS 0: this thread
            policy = f"nice {NICE_LEVEL}"
        except (PermissionError, OSError):
            policy = "normal: no permission"
    cpu = loop_cpu() if pin else None
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            policy += f", cpu {cpu}"
        except OSError:
            pass
    logger.info("control loop thread scheduling: %s", policy)
    return policy
