"""What happened in the loop, as the loop says it: :class:`LoopEvent` and the :class:`EventLog`.

The loop publishes an event at the moment it carries a change out: new MPC weights or
adaptive gains swapped in between two ticks, a goal started or stopped, the adaptive law
switched, a payload attached or detached, the e-stop engaged or cleared, a controller
fault, solver failures, a fault of the loop itself. The run recorder logs them
(``events/<kind>`` of a recording) and the 3D view marks the gain changes on its charts
from them: neither diffs snapshots to find out what changed. Each event has a sequence
number; a consumer keeps the last it has seen and asks for the ones after it.

An event keeps the old and new weights or gains it is about, and says what differs only
when asked (:meth:`LoopEvent.text`): the loop thread does not format diffs.
"""

from __future__ import annotations

import collections
import json
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["EVENT_KINDS", "LoopEvent", "EventLog", "deg_list", "weights_text", "model_diff"]

EVENT_KINDS = ("gains", "adaptive_gains", "goal", "law", "payload", "estop", "fault", "solver")
"""The kinds of event the loop publishes (a recording's ``events/<kind>``, with ``run``)."""


def deg_list(rad: Any) -> str:
    """Angles in rad as a list of degrees, ``"0.00, 20.00"``."""
    return ", ".join(f"{v:.2f}" for v in np.rad2deg(np.asarray(rad, dtype=float)))


def weights_text(weights: Any) -> str:
    """MPC weights as one line of JSON, per gain a list per joint."""
    try:
        return json.dumps({k: [round(float(x), 6) for x in v] for k, v in weights.model_dump().items()})
    except Exception:  # noqa: BLE001
        return repr(weights)


def model_diff(old: Any, new: Any) -> str:
    """The fields of two pydantic models that differ, ``name: old -> new``."""
    try:
        a, b = old.model_dump(mode="json"), new.model_dump(mode="json")
    except Exception:  # noqa: BLE001
        return repr(new)
    changed = [f"{k}: {json.dumps(a.get(k))} -> {json.dumps(v)}" for k, v in b.items() if a.get(k) != v]
    return "; ".join(changed) or "(no change)"


@dataclass(frozen=True)
class LoopEvent:
    """One change the loop carried out.

    Attributes:
        seq: its number (increasing, from 1).
        t_s: sim time at which it took effect, s.
        kind: one of :data:`EVENT_KINDS`.
        message: what happened, in words.
        level: a log level ("INFO", "WARN", "ERROR", "CRITICAL").
        old, new: the weights or gains before and after (gains, adaptive_gains), else None.
    """

    seq: int
    t_s: float
    kind: str
    message: str
    level: str = "INFO"
    old: Any = None
    new: Any = None

    def text(self) -> str:
        """The message, with what changed (formatted now, in the caller's thread)."""
        if self.new is None:
            return self.message
        return f"{self.message}: {model_diff(self.old, self.new) if self.old is not None else weights_text(self.new)}"


class EventLog:
    """The last ``capacity`` events (thread-safe): the loop appends, anyone reads.

    Args:
        capacity: how many are kept (a consumer that falls further behind loses the oldest).
    """

    def __init__(self, capacity: int = 256) -> None:
        self._events: collections.deque[LoopEvent] = collections.deque(maxlen=capacity)
        self._lock = threading.Lock()
        self._seq = 0

    def emit(self, t_s: float, kind: str, message: str, *, level: str = "INFO", old: Any = None,
             new: Any = None) -> LoopEvent:
        """Append an event; returns it."""
        with self._lock:
            self._seq += 1
            event = LoopEvent(self._seq, float(t_s), kind, message, level, old, new)
            self._events.append(event)
        return event

    @property
    def last_seq(self) -> int:
        """The newest event's number (0 before the first)."""
        return self._seq

    def since(self, seq: int) -> tuple[LoopEvent, ...]:
        """The events after number ``seq``, oldest first."""
        with self._lock:
            if not self._events or self._events[-1].seq <= seq:
                return ()
            return tuple(e for e in self._events if e.seq > seq)

    def recent(self, n: int) -> tuple[LoopEvent, ...]:
        """The newest ``n`` events, oldest first."""
        with self._lock:
            return tuple(self._events)[-n:] if n > 0 else ()
