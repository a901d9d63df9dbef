"""What every HTTP answer of the console shares: the error body and JSON-safe numbers.

A refused request gets ``{"detail": "<what was wrong>"}`` (:class:`ErrorResponse`, one
model for every router, so the OpenAPI document names one schema); numbers that may be
NaN or infinite (a diverged state) go out as ``null`` (:func:`finite_list`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from plant.interface import Fault

__all__ = ["ErrorResponse", "finite_list", "fault_names"]


class ErrorResponse(BaseModel):
    """What every refused request gets back."""

    detail: str = Field(description="what was wrong, in words")


def finite_list(values: Any) -> list[float | None]:
    """A JSON-safe flat list: NaN/inf (a diverged state) become null."""
    return [float(v) if math.isfinite(v) else None for v in np.asarray(values, dtype=float).reshape(-1)]


def fault_names(faults: Fault) -> list[str]:
    """The names of the :class:`plant.interface.Fault` flags set in ``faults``."""
    return [str(f.name) for f in Fault if f and f in faults]
