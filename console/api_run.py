"""Run control and the shipped demo scripts over HTTP: ``/api/run`` and ``/api/goal/demos``.

Run control (issue 5): ``POST /api/run/pause`` freezes the simulation (physics,
controller and goal script stand still in sim time), ``POST /api/run/start``
runs it again; ``POST /api/reset`` (in :mod:`console.app`) puts the plant back
at rest and the e-stop lives at ``/api/estop``. The demos are the goal scripts
of ``console/demos`` (:func:`console.goal.demo_scripts`): a pick-and-place
cycle whose ``grasp``/``release`` lines attach and detach the payload on the
simulated arm; ``POST /api/goal/demos/{name}`` switches to the controller the
demo names and starts it.
"""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, ConfigDict, Field

from console.api_common import ErrorResponse, StrictBool
from console.control import EStopEngagedError
from console.goal import demo_scripts, parse_goal_text
from console.runtime import Runtime, Snapshot

__all__ = ["run_router", "RunResponse", "DemoResponse"]


class GoalEventResponse(BaseModel):
    t_s: float = Field(description="sim time at which it was carried out, s")
    kind: Literal["grasp", "release"]
    payload_kg: float = Field(description="the payload attached (0 for release), kg")


class RunResponse(BaseModel):
    paused: bool = Field(description="whether the simulation is paused (sim time stands still)")
    t_s: float = Field(description="sim time now, s")
    estop: bool = Field(description="whether the emergency stop is engaged (pausing is refused then)")
    payload_kg: float = Field(description="the payload the simulated arm carries now, kg")
    last_goal_event: GoalEventResponse | None = Field(
        description="the goal script's last grasp or release, carried out at its sim time"
    )


class DemoResponse(BaseModel):
    name: str
    controller: str | None = Field(description="the controller the demo runs under (switched to on start)")
    text: str = Field(description="the goal script, in the text format of controllers.goals")


class DemoStartRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    repeat: StrictBool = Field(True, description="start over at the end of the cycle (a looping demo)")


def _run_response(snap: Snapshot) -> RunResponse:
    event = snap.last_goal_event
    return RunResponse(
        paused=snap.paused, t_s=float(snap.measurement.t_s), estop=snap.estop, payload_kg=snap.payload_kg,
        last_goal_event=None if event is None else GoalEventResponse(
            t_s=event.t_s, kind=event.kind, payload_kg=event.payload_kg),
    )


def run_router(runtime: Runtime) -> APIRouter:
    """The run-control and demo endpoints of ``runtime``."""
    router = APIRouter()
    refused = {409: {"model": ErrorResponse, "description": "the emergency stop is engaged"}}

    @router.get("/api/run", response_model=RunResponse, tags=["run control"])
    def run_state() -> RunResponse:
        """Whether the simulation runs or is paused, and the last payload event of the goal script."""
        return _run_response(runtime.snapshot())

    @router.post("/api/run/pause", response_model=RunResponse, responses=refused, tags=["run control"])
    def pause() -> RunResponse:
        """Freeze the simulation: physics, controller ticks and the goal script stand still in sim
        time and the plant holds its input, until POST /api/run/start. Refused (409) while the
        e-stop is engaged; engaging the e-stop resumes a paused simulation."""
        runtime.pause()
        return _run_response(runtime.snapshot())

    @router.post("/api/run/start", response_model=RunResponse, tags=["run control"])
    def start() -> RunResponse:
        """Run the simulation (again) from where it stands; a running one is left as it is."""
        runtime.resume()
        return _run_response(runtime.snapshot())

    @router.get("/api/goal/demos", response_model=list[DemoResponse], tags=["control"])
    def demos() -> list[DemoResponse]:
        """The goal scripts shipped for the current plant (King Louie and the Grub: pick-and-place)."""
        return [DemoResponse(name=d.name, controller=d.controller, text=d.text)
                for d in demo_scripts(runtime.plant).values()]

    @router.post("/api/goal/demos/{name}", response_model=DemoResponse,
                 responses={404: {"model": ErrorResponse, "description": "no such demo for this plant"}, **refused},
                 tags=["control"])
    def start_demo(name: str, body: DemoStartRequest | None = None) -> DemoResponse:
        """Switch to the demo's controller and start its script now (looping unless repeat=false)."""
        demo = demo_scripts(runtime.plant).get(name)
        if demo is None:
            known = ", ".join(demo_scripts(runtime.plant)) or "none"
            raise HTTPException(404, f"no demo {name!r} for {runtime.plant}; known: {known}")
        script = parse_goal_text(demo.text, runtime.info)
        if runtime.estop_status().engaged:  # before the controller switch: refuse the demo whole
            raise EStopEngagedError("demo refused: the emergency stop is engaged; POST /api/estop/clear first")
        if demo.controller is not None and demo.controller in runtime.controller_names:
            runtime.set_controller(demo.controller)
        runtime.start_goal("text", script, repeat=True if body is None else body.repeat)
        return DemoResponse(name=demo.name, controller=demo.controller, text=demo.text)

    return router
