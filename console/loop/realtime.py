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

__all__ = ["FIFO_PRIORITY", "HELPER_PRIORITY", "NICE_LEVEL", "make_realtime", "raise_helpers", "loop_cpu"]

logger = logging.getLogger(__name__)

FIFO_PRIORITY = 50
"""The SCHED_FIFO priority asked for (1..99; the middle, as ros2_control's examples use)."""
HELPER_PRIORITY = 40
"""The SCHED_FIFO priority of the loop process's other threads (the robot's bridge, the requests,
the board, the recorder), below the loop thread's: see :func:`raise_helpers`."""
NICE_LEVEL = -10
"""The nice level asked for when SCHED_FIFO is refused."""


def loop_cpu() -> int | None:
    """The CPU the loop thread is pinned to: the last this process may use, when it may use two or more."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return allowed[-1] if len(allowed) >= 2 else None


def raise_helpers() -> str | None:
    """Give the calling thread (the loop process's main thread, before it starts any other)
    SCHED_FIFO at :data:`HELPER_PRIORITY`, which every thread it starts inherits; returns
    what it got, or None when refused.

    Why: the loop thread must take the interpreter lock from whichever thread of its
    process holds it. Were that thread of normal priority, on a CPU shared with a busy
    browser or a CPU-bound job, it would run slowly while holding the lock and the
    real-time loop would wait behind it (a priority inversion). Measured through the
    emulator with a CPU hog and Chromium beside the console: 85 % of deadlines met with
    only the loop thread real-time."""
    if not hasattr(os, "SCHED_FIFO"):
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HELPER_PRIORITY))
        return f"fifo {HELPER_PRIORITY}"
    except (PermissionError, OSError):
        return None


def make_realtime(*, fifo: bool = True, pin: bool = True, priority: int = FIFO_PRIORITY) -> str:
    """Give the calling thread the best scheduling the machine allows; returns what it got
    (with the SCHED_FIFO priority the process's other threads run at, when they do)."""
    helpers = _fifo_priority()
    policy = "normal"
    if fifo and hasattr(os, "SCHED_FIFO"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            policy = f"fifo {priority}"
        except (PermissionError, OSError) as err:
            logger.info("SCHED_FIFO refused (%s); trying nice %d", err, NICE_LEVEL)
    if policy == "normal":
        try:
            if hasattr(os, "SCHED_OTHER"):  # out of an inherited SCHED_FIFO it could not keep
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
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
    if helpers is not None:
        policy += f"; its process's other threads fifo {helpers}"
    logger.info("control loop thread scheduling: %s", policy)
    return policy


def _fifo_priority() -> int | None:
    """The calling thread's SCHED_FIFO priority, None when it is not SCHED_FIFO."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            return os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        pass
    return None
