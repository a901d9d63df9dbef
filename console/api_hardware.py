"""The real robot's connection and watchdog over HTTP: ``/api/hardware``.

With ``softarm serve --hardware FILE.toml`` the plant is a
:class:`plant.hardware.plant.HardwarePlant`: ``GET /api/hardware`` answers its
connection state, the watchdog's state and reason, and each topic's message
rate, age and latency (receive time minus stamp); ``POST /api/hardware/clear``
releases a latched safe state once its cause is gone (409 while it persists).
On a simulated plant both answer 404.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field

from console.api_common import ErrorResponse
from console.runtime import Runtime

__all__ = ["hardware_router"]

_SIMULATED = {404: {"model": ErrorResponse, "description": "the plant is simulated: no hardware"}}


class ClearResponse(BaseModel):
    cleared: bool = Field(description="whether the latched safe state was released")
    reason: str = Field(description="why not, when it was not (empty when cleared)")


def hardware_router(runtime: Runtime) -> APIRouter:
    router = APIRouter(tags=["hardware"])

    @router.get("/api/hardware", response_model=dict[str, Any], responses=_SIMULATED)
    def hardware() -> dict[str, Any]:
        """Connection, watchdog (fault, reason, causes, safe state) and per-topic rate_hz, age_ms
        and latency_ms of the real robot."""
        status = runtime.hardware_status()
        if status is None:
            raise HTTPException(404, "the plant is simulated: start `softarm serve --hardware FILE.toml`")
        return status

    @router.post("/api/hardware/clear", response_model=ClearResponse,
                 responses={**_SIMULATED, 409: {"model": ErrorResponse, "description": "the fault's cause persists"}})
    def clear() -> ClearResponse:
        """Release the watchdog's latched safe state; refused (409) while its cause persists.
        Control resumes at the next tick, the pressures rising at the hardware file's rate limit."""
        if not runtime.hardware:
            raise HTTPException(404, "the plant is simulated: there is no hardware watchdog")
        ok, why = runtime.clear_hardware_fault()
        if not ok:
            raise HTTPException(409, f"the hardware fault is not cleared: {why}")
        return ClearResponse(cleared=True, reason="")

    return router
