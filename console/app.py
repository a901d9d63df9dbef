"""The console's REST API and operator page: :func:`create_app`.

Every endpoint talks to a :class:`~console.runtime.Runtime` through its
thread-safe methods, so a request never blocks the physics loop for longer than
a copy (a controller is built in the request's thread; it runs in the loop's).
Bad input is answered with 422 and ``{"detail": "<readable message>"}`` (one
string, naming the field, the element and the limit), and the simulation goes
on as before; an open-loop command while a controller drives the plant gets
409. Note that Python's JSON parser accepts ``NaN`` and ``Infinity`` literals
in request bodies: every float field here refuses them (the gains are checked
by their own schema, :mod:`controllers.gains`, which refuses them too; the
adaptive gains by :class:`controllers.adaptive.AdaptiveGains`). Numbers are
strict (:data:`console.api_common.StrictNumber`, and the gain schemas alike):
``true`` is not 1 and ``"1.5"`` not 1.5; integers and booleans likewise. Every
error answer, the framework's own (malformed JSON, a body that is no object or
not JSON, 404, 405) included, is ``{"detail": str}`` (:class:`ErrorResponse`),
declared on every operation of the OpenAPI document; a body over 64 KiB gets 413
before it is read (:mod:`console.request_limits`). A request for
the adaptive controller's law while none runs gets 409; an unknown theta file
404, a theta file of another plant or regressor 422 (theta untouched). While the
emergency stop is engaged (``POST /api/estop``, latched until ``POST /api/estop/clear``)
open-loop commands and new goals get 409. With an operator token
(``create_app(..., token=...)``, :mod:`console.access`) a state-changing request
without it gets 401 before anything else is looked at; presets and the gains reset
are in :mod:`console.api_presets`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
from importlib import resources
from typing import Annotated, Any, Literal

import swagger_ui_bundle
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.utils import is_body_allowed_for_status_code
from starlette.exceptions import HTTPException as StarletteHTTPException
from pydantic import BaseModel, ConfigDict, Field, ValidationError, WithJsonSchema, create_model

from controllers.adaptive import ADAPTIVE_LAWS, AdaptiveGains
from controllers.catalog import LIVE_MODES
from controllers.goals import MAX_SCRIPT_CHARS, MAX_SCRIPT_LINES, MIN_CYCLE_S, GoalScript
from plant import LB_KG, PLANT_NAMES

from console.control import (
    AdaptiveInactiveError,
    ControllerActiveError,
    EStopEngagedError,
    adaptive_gain_fields,
    adaptive_gains_dict,
    all_gain_fields,
    weights_dict,
)
from console.goal import LiveGoal, build_sine, build_steps, parse_goal_text, resolve_joints
from console.access import AccessPolicy, install_access, install_operator_token
from console.api_presets import presets_router
from console.api_recordings import RerunWebViewer, recordings_router
from console.presets import PresetStore
from console.api_common import (
    ERROR_RESPONSES,
    ErrorResponse,
    StrictBool,
    StrictInt,
    StrictNumber,
    fault_names,
    finite_list,
    validation_message,
)
from console.api_experiments import ExperimentJobs, experiments_router
from console.api_tuning import TuningJobs, tuning_router
from console.api_hardware import hardware_router
from console.api_run import run_router
from console.request_limits import RequestSizeLimit
from console.runtime import EStopStatus, LoopNotRespondingError, Runtime, ThetaFile, ThetaNotFoundError
from console.telemetry import telemetry_router

__all__ = ["create_app"]

logger = logging.getLogger(__name__)

_ESTOP_WAIT_S = 5.0  # how long POST /api/estop waits for the loop to take it (it takes it within a tick)

_WEB_MEDIA_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}
_MODE_ENUM = {"enum": list(LIVE_MODES)}  # a mode field's values in the OpenAPI document (validated by the runtime)


class HealthResponse(BaseModel):
    status: str = Field(description='"ok" while the physics loop runs, else "stopped"')
    plant: str
    loop_rate_hz: float = Field(description="physics steps per wall second over the last second")
    real_time_factor: float = Field(description="simulated seconds per wall second")
    overruns: int = Field(description="ticks in which the loop dropped a backlog")
    t_s: float = Field(description="simulated time, s")
    viser_url: str | None = Field(description="URL of the viser 3D view")
    controller: str = Field(description='the control mode: "open-loop" or a controller name',
                            json_schema_extra=_MODE_ENUM)
    control_rate_hz: float = Field(description="control ticks per wall second over the last second (0 in open loop)")
    estop: bool = Field(False, description="whether the emergency stop is engaged (latched until cleared)")
    loop_fault: str | None = Field(
        None, description="the control loop's last unexpected exception; it put the plant in its safe state and "
        "latched the e-stop (null: none since start)")
    loop_faults: int = Field(0, description="iterations of the control loop that raised since start")
    loop_gone: str | None = Field(
        None, description="why the console cannot drive the plant any more (its control loop process is gone: "
        "the robot's own heartbeat timeout puts it in its safe state); null while it runs")


class EStopRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"reason": "operator"}]})
    reason: str = Field("operator", max_length=200, description="why it was pressed, shown with the state")


class EStopResponse(BaseModel):
    engaged: bool = Field(description="whether the emergency stop holds the plant in its safe state")
    since_t_s: float | None = Field(description="sim time at which it engaged, s (null when released)")
    reason: str | None = Field(description="why it was engaged (null when released)")
    latency_ms: float | None = Field(
        None, description="how long the request that engaged it waited for the control loop to take it and write "
        "the safe state, ms (null when released, or engaged by the loop itself: a fault)")


class StateResponse(BaseModel):
    plant: str
    t_s: float
    q_rad: list[float | None]
    qd_rad_s: list[float | None]
    p_plus_kpa: list[float | None] = Field(description="empty for Baxter")
    p_minus_kpa: list[float | None] = Field(description="empty for Baxter")
    u: list[float | None] = Field(description="the input the plant holds (kPa or rad)")
    payload_kg: float
    faults: list[str] = Field(description="names of plant.interface.Fault flags")
    q_goal_rad: list[float | None] = Field(description="the goal the controller follows now, rad")
    controller: str = Field(description='the control mode: "open-loop" or a controller name',
                            json_schema_extra=_MODE_ENUM)
    step_time_us: float | None = Field(description="wall time of the last controller step, us (null in open loop)")
    adaptive_law: str | None = Field(
        None, description='the adaptive law that runs ("none", "mrac-mpc", ...); null without an adaptive controller'
    )
    q_ref_rad: list[float | None] | None = Field(
        None,
        description="the reference model's q_ref per joint (Eq 4.9; q_goal under a sine), rad; null when not adaptive",
    )
    omega_rad_s2: list[float | None] | None = Field(
        None, description="Omega per adapted link (Eq 4.12), rad/s^2; null when not adaptive"
    )
    theta: list[list[float | None]] | None = Field(
        None, description="every adapted parameter per adapted link: theta of each regressor element (Eq 4.11), "
        "then the composite law's prediction-error weights (GET /api/theta names both); null when not adaptive"
    )
    inertia_kg_m2: float | None = Field(
        None, description="the Grub's estimated inertia under ls-mpc, rls-mpc, mhe-mpc, kg m^2; null otherwise"
    )
    estop: bool = Field(False, description="whether the emergency stop is engaged (u is then the safe command)")


class PlantResponse(BaseModel):
    name: str
    joint_names: list[str]
    input_kind: str = Field(description='"pressure" (u in kPa) or "joint_angle" (u = q_des in rad)')
    input_names: list[str]
    u_min: list[float]
    u_max: list[float]
    q_min_rad: list[float]
    q_max_rad: list[float]
    max_payload_kg: float
    rate_hz: float


class PlantRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"name": "grub"}]})
    name: str = Field(description="plant name, see GET /api/plants", json_schema_extra={"enum": list(PLANT_NAMES)})


class PayloadRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"kg": 1.36}, {"lb": 1}]})
    kg: StrictNumber | None = Field(None, description="true payload in kg; 0 detaches it")
    lb: StrictNumber | None = Field(None, description="or the payload in pounds (the thesis's 0, 1, 2, 3 lb)")


class PayloadResponse(BaseModel):
    payload_kg: float
    payload_lb: float


class CommandRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"u": [35.0, 35.0]}]})
    u: list[StrictNumber] = Field(
        description="open-loop input: chamber pressures [p+ ..., p- ...] in kPa, or q_des in rad (Baxter)"
    )


class CommandResponse(BaseModel):
    u: list[float] = Field(description="the input the plant holds now")


class ControllerRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"name": "ct-mpc"}, {"name": "mrac-mpc"}]})
    name: str = Field(
        description="a control mode (controllers.catalog; the Grub's inertia estimators on the Grub only); "
        "see GET /api/controllers for the running plant's", json_schema_extra=_MODE_ENUM,
    )


class ControllerResponse(BaseModel):
    name: str = Field(description="the mode asked for last", json_schema_extra=_MODE_ENUM)
    active: str = Field(description="the mode the loop runs now (follows name within a tick)")
    known: list[str] = Field(description="the modes PUT /api/controller accepts")
    rate_hz: float = Field(description="control rate asked for (300 Hz pneumatic, 200 Hz Baxter)")
    horizon: int = Field(description="MPC horizon T_c, steps")
    control_rate_hz: float = Field(description="control ticks per wall second over the last second")
    ticks: int = Field(description="control ticks since the mode was selected")
    step_time_us: float | None = Field(description="wall time of the last controller step, us")
    median_step_time_us: float | None = Field(description="median step time over the last second, us")
    deadline_misses: int = Field(description="ticks whose command was written more than one period after due")
    skipped_ticks: int = Field(description="ticks skipped because a step ran past them")
    solver_failures: int = Field(description="QP solves that fell back to the previous plan")
    faults: int = Field(description="steps that raised or gave an unusable command (a safe command was written)")
    clamped_commands: int = Field(description="commands clipped to the input limits")
    last_fault: str | None = Field(description="what went wrong last")


# The body of PATCH /api/gains, derived from the gain schemas (controllers.gains):
# a new gain there shows up here. The values are taken as sent (documented as a number
# or a list of numbers) and checked by those schemas, strictly (no true/false, no
# strings), so that the messages name the gain and the joint.
_GAIN_VALUE = Annotated[Any, WithJsonSchema({"anyOf": [{"type": "array", "items": {"type": "number"}},
                                                       {"type": "number"}, {"type": "null"}]})]
GainsPatch = create_model(
    "GainsPatch",
    __config__=ConfigDict(
        extra="allow", json_schema_extra={"examples": [{"alpha": [10.0, 12.0, 10.0, 10.0]}, {"gamma": 0.0}]}
    ),
    **{
        name: (_GAIN_VALUE, Field(None, description=f"{description}; one value per joint, or one for all"))
        for name, description in all_gain_fields().items()
    },
)


# The body of PATCH /api/adaptive/gains, from the AdaptiveGains schema (controllers.adaptive).
# The values are checked by that schema (after the shapes), so that the messages name the
# field, the link and the element; unknown fields are refused there too.
_ADAPTIVE_SHAPES = {
    "link": "one value per adapted link, or one for all",
    "element": "one list per adapted link with one value per regressor element (a number sets a whole link, "
    "one number sets all)",
    "scalar": "a number",
}
AdaptiveGainsPatch = create_model(
    "AdaptiveGainsPatch",
    __config__=ConfigDict(
        extra="allow",
        json_schema_extra={"examples": [{"alpha_ref": [2, 2, 3, 3]}, {"gamma": 100}, {"sigma": [0.1, 0.1, 1, 1]}]},
    ),
    **{
        f.name: (Any, Field(None, description=f"{f.description}; {_ADAPTIVE_SHAPES[f.shape]}"))
        for f in adaptive_gain_fields()
    },
)


class LawRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"law": "composite-mpc"}]})
    law: str = Field(description=f"one of {', '.join(ADAPTIVE_LAWS)}", json_schema_extra={"enum": list(ADAPTIVE_LAWS)})


class AdaptiveResponse(BaseModel):
    mode: str = Field(description="the control mode asked for last")
    adaptive: bool = Field(description="whether an adaptive mode is selected")
    law: str | None = Field(description="the adaptive law asked for last (null when not adaptive)")
    laws: list[str] = Field(description="the laws PUT /api/adaptive/law accepts")
    joints: list[str] = Field(description="the adapted joints, one per link")
    regressor: list[list[str]] = Field(description="the regressor elements per link (Eq 4.14, 4.15)")
    reference_passthrough: bool | None = Field(
        description="q_ref = q_goal (a sine goal) instead of the reference model (null before the first tick)"
    )


class ThetaLink(BaseModel):
    link: int = Field(description="link number, from 1")
    joint: str
    elements: list[str] = Field(description="the regressor elements (Eq 4.14, 4.15)")
    theta: list[float] = Field(description="theta of each element (Eq 4.11)")
    composite_elements: list[str] = Field(description="the composite law's regressor elements (its own)")
    theta_composite: list[float] = Field(description="the composite law's prediction-error weights")


class ThetaFileInfo(BaseModel):
    name: str = Field(description="what POST /api/theta/load takes")
    plant: str | None
    saved_at: str | None
    law: str | None


class ThetaResponse(BaseModel):
    plant: str
    mode: str = Field(description="the control mode asked for last")
    law: str | None = Field(description="the adaptive law asked for last (null when not adaptive)")
    links: list[ThetaLink]
    files: list[ThetaFileInfo] = Field(description="the saved theta files, newest first (all plants)")
    directory: str = Field(description="where theta files are saved")


class ThetaNameRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"name": "theta_m0"}]})
    name: str = Field(description="a saved file's name (GET /api/theta lists them)")


class ThetaSaveRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"name": "theta_m0"}, {}]})
    name: str | None = Field(None, description="file name (letters, digits, . _ -); default: the time now")


class GoalRequest(BaseModel):
    """A goal: steps or a sine from a few numbers (``kind``), or a goal script (``text``)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"kind": "steps", "amplitude_deg": 20.0, "hold_s": 4.0, "joints": [2, 3]},
                {"kind": "sine", "amplitude_deg": 15.0, "period_s": 8.0, "joints": ["kl_elbow"]},
                {"text": "step t=0s q=0,20,0,0 deg\nstep t=5s kl_elbow=40deg\nend t=10s"},
            ]
        },
    )
    kind: Literal["steps", "sine"] | None = Field(None, description="steps or sine (leave out with text)")
    text: str | None = Field(
        None, max_length=MAX_SCRIPT_CHARS,
        description=f"a goal script in the text format of controllers.goals (at most {MAX_SCRIPT_CHARS} "
        f"characters and {MAX_SCRIPT_LINES} lines)",
    )
    amplitude_deg: StrictNumber = Field(20.0, description="step size or sine amplitude, deg")
    hold_s: StrictNumber = Field(
        4.0, description=f"steps: how long each goal is held, s (at least {MIN_CYCLE_S / 2:g})"
    )
    period_s: StrictNumber = Field(8.0, description=f"sine: period, s (at least {MIN_CYCLE_S:g})")
    joints: list[StrictInt | str] | None = Field(
        None, description="the joints that move: link numbers from 1 or joint names (default all)"
    )
    offset_deg: StrictNumber | list[StrictNumber] = Field(
        0.0, description="the goal of every joint between steps / about which the sine swings, deg"
    )
    repeat: StrictBool | None = Field(
        None, description="start over at the end (default: true for steps and sine, false for text)"
    )


class GoalResponse(BaseModel):
    kind: str = Field(description='"steps", "sine", "text", or "hold" (no script)')
    running: bool = Field(description="whether a script drives the goal now")
    t_start_s: float | None = Field(description="sim time at which the script started")
    script_time_s: float | None = Field(description="time within the script now, s")
    duration_s: float | None = Field(description="length of the script (one period when repeating), s")
    repeat: bool
    text: str | None = Field(description="the script in the text format")
    q_goal_rad: list[float] = Field(description="the goal now, rad")


def _finite(value: float) -> float:
    return float(value) if math.isfinite(value) else 0.0


def _http_detail(detail: Any) -> str:
    """An HTTPException's detail as the one string of :class:`ErrorResponse` (a list or a
    mapping, as FastAPI's own handlers would pass on, is written out as JSON text)."""
    if isinstance(detail, str):
        return detail
    try:
        return json.dumps(detail, default=str)
    except (TypeError, ValueError):
        return str(detail)


def _read_web_file(name: str) -> bytes:
    return (resources.files("web") / name).read_bytes()


_REFUSED = {422: {"model": ErrorResponse, "description": "refused; the simulation goes on unchanged"}}
_CONFLICT = {409: {"model": ErrorResponse, "description": "a controller drives the plant; select open-loop first"}}
_ESTOP = {409: {"model": ErrorResponse, "description": "the emergency stop is engaged; clear it first"}}
_COMMAND_CONFLICT = {409: {"model": ErrorResponse, "description": "a controller drives the plant (select open-loop "
                           "first), or the emergency stop is engaged (clear it first)"}}
_NOT_ADAPTIVE = {409: {"model": ErrorResponse, "description": "no adaptive controller runs; select one first"}}
_NOT_RESPONDING = {503: {"model": ErrorResponse, "description": "the control loop did not take the request in time"}}
_NO_FILE = {404: {"model": ErrorResponse, "description": "no saved theta file of that name"}}


def create_app(
    runtime: Runtime, viewer_url: str | None, *, token: str | None = None, presets: PresetStore | None = None,
    policy: AccessPolicy | None = None,
) -> FastAPI:
    """The console's FastAPI app, serving ``runtime`` and pointing at ``viewer_url``.

    Args:
        runtime: the running plant (its loop thread is started and stopped by the caller).
        viewer_url: URL of the viser 3D view, reported by /api/health and
            embedded by the operator page; None when there is no viewer.
        token: the operator token; when given, every state-changing request needs it
            (401 without; :mod:`console.access`). None: no token (loopback only).
        presets: where presets are saved (default ``recordings/presets``, :mod:`console.presets`).
        policy: the console's whole access boundary (Host allow-list, Origin checks, the token;
            :mod:`console.access`), as ``softarm serve`` builds it; it replaces ``token``.
    """
    app = FastAPI(
        title="softarm console",
        version="0.1.0",
        summary="Watch and command a simulated soft arm in real time.",
        docs_url=None,  # served below from the installed swagger-ui files: no CDN, works offline
        responses=ERROR_RESPONSES,  # every operation declares {"detail": str} for 422 and 413
    )
    app.add_middleware(RequestSizeLimit)  # 413 for a body over 64 KiB (console.request_limits)
    app.mount("/docs-static", StaticFiles(directory=str(swagger_ui_bundle.swagger_ui_path)), name="docs-static")

    @app.get("/docs", include_in_schema=False)
    async def _docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title="softarm console - API docs",
            swagger_js_url="/docs-static/swagger-ui-bundle.js",
            swagger_css_url="/docs-static/swagger-ui.css",
            swagger_favicon_url="/docs-static/favicon-32x32.png",
        )

    app.state.runtime = runtime
    app.state.viewer_url = viewer_url
    if policy is not None:
        install_access(app, policy)
    elif token is not None:
        install_operator_token(app, token)

    @app.exception_handler(RequestValidationError)
    async def _on_invalid(request: Request, err: RequestValidationError) -> JSONResponse:
        message = validation_message(err.errors(), request.headers.get("content-type"))
        return JSONResponse(status_code=422, content={"detail": message})

    @app.exception_handler(ValidationError)
    async def _on_pydantic_error(_request: Request, err: ValidationError) -> JSONResponse:
        # a model built inside a route from what a request or a file gave (a ValueError: 422)
        return JSONResponse(status_code=422, content={"detail": f"{err.title}: {validation_message(err.errors())}"})

    @app.exception_handler(StarletteHTTPException)
    async def _on_http_error(_request: Request, err: StarletteHTTPException) -> Response:
        # the framework's 404 and 405 and the routes' own: always {"detail": str}
        headers = getattr(err, "headers", None)
        if not is_body_allowed_for_status_code(err.status_code):
            return Response(status_code=err.status_code, headers=headers)
        return JSONResponse(status_code=err.status_code, content={"detail": _http_detail(err.detail)},
                            headers=headers)

    @app.exception_handler(Exception)
    async def _on_internal_error(_request: Request, err: Exception) -> JSONResponse:
        # a bug: the body still has the declared shape (the server logs the traceback)
        return JSONResponse(status_code=500, content={"detail": f"internal error ({type(err).__name__}); "
                                                                "see the server's log"})

    @app.exception_handler(ValueError)
    async def _on_value_error(_request: Request, err: ValueError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": str(err)})

    @app.exception_handler(ControllerActiveError)
    async def _on_controller_active(_request: Request, err: ControllerActiveError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(err)})

    @app.exception_handler(EStopEngagedError)
    async def _on_estop(_request: Request, err: EStopEngagedError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(err)})

    @app.exception_handler(AdaptiveInactiveError)
    async def _on_not_adaptive(_request: Request, err: AdaptiveInactiveError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(err)})

    @app.exception_handler(LoopNotRespondingError)
    async def _on_loop_not_responding(_request: Request, err: LoopNotRespondingError) -> JSONResponse:
        return JSONResponse(status_code=503, content={"detail": f"{err}; the robot's heartbeat timeout vents it"})

    @app.exception_handler(ThetaNotFoundError)
    async def _on_no_theta_file(_request: Request, err: ThetaNotFoundError) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": str(err.args[0] if err.args else err)})

    # -- the operator page -----------------------------------------------

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> HTMLResponse:
        return HTMLResponse(_read_web_file("index.html"))

    @app.get("/web/{filename}", include_in_schema=False)
    def web_file(filename: str) -> Response:
        suffix = "." + filename.rsplit(".", 1)[-1] if "." in filename else ""
        if "/" in filename or suffix not in _WEB_MEDIA_TYPES:
            raise HTTPException(404, "no such file")
        try:
            content = _read_web_file(filename)
        except (FileNotFoundError, IsADirectoryError):
            raise HTTPException(404, "no such file") from None
        return Response(content, media_type=_WEB_MEDIA_TYPES[suffix])

    # -- queries ------------------------------------------------------------

    @app.get("/api/health", response_model=HealthResponse, tags=["status"])
    def health() -> HealthResponse:
        """Whether the loop runs, how fast, and where the 3D view is."""
        snap = runtime.snapshot()
        return HealthResponse(
            status="ok" if snap.stats.running else "stopped",
            plant=snap.plant,
            loop_rate_hz=_finite(snap.stats.loop_rate_hz),
            real_time_factor=_finite(snap.stats.real_time_factor),
            overruns=snap.stats.overruns,
            t_s=snap.measurement.t_s,
            viser_url=viewer_url,
            controller=runtime.controller,
            control_rate_hz=_finite(snap.control.control_rate_hz),
            estop=snap.estop,
            loop_fault=snap.loop_fault,
            loop_faults=snap.loop_faults,
            loop_gone=runtime.loop_gone,
        )

    @app.get("/api/state", response_model=StateResponse, tags=["status"])
    def state() -> StateResponse:
        """The latest measurement and the input the plant holds."""
        snap = runtime.snapshot()
        m = snap.measurement
        return StateResponse(
            plant=snap.plant,
            t_s=m.t_s,
            q_rad=finite_list(m.q_rad),
            qd_rad_s=finite_list(m.qd_rad_s),
            p_plus_kpa=finite_list(m.p_plus_kpa),
            p_minus_kpa=finite_list(m.p_minus_kpa),
            u=finite_list(snap.u),
            payload_kg=snap.payload_kg,
            faults=fault_names(snap.faults),
            q_goal_rad=finite_list(snap.q_goal_rad),
            controller=runtime.controller,
            step_time_us=snap.control.step_time_us,
            adaptive_law=None if snap.adaptive is None else snap.adaptive.law,
            q_ref_rad=None if snap.adaptive is None else finite_list(snap.adaptive.q_ref_rad),
            omega_rad_s2=None if snap.adaptive is None else finite_list(snap.adaptive.omega_rad_s2),
            theta=None if snap.adaptive is None else [finite_list(t) for t in snap.adaptive.theta_per_link()],
            inertia_kg_m2=snap.inertia_kg_m2,
            estop=snap.estop,
        )

    # -- emergency stop -------------------------------------------------------

    @app.get("/api/estop", response_model=EStopResponse, tags=["run control"])
    def estop() -> EStopResponse:
        """Whether the emergency stop is engaged, since when (sim time) and why."""
        return _estop_response(runtime.estop_status())

    @app.post("/api/estop", response_model=EStopResponse, responses={**_REFUSED, **_NOT_RESPONDING},
              tags=["run control"])
    async def engage_estop(body: EStopRequest | None = None) -> EStopResponse:
        """Engage the emergency stop, within one control period: vent every chamber to 0 kPa
        (pneumatic plants) or hold q_des at the measured q (Baxter), every tick, with the
        controller not stepped and the goal stopped. It latches until POST /api/estop/clear."""
        # On the event loop, not in the thread pool: it never waits behind other requests.
        future = runtime.request_estop(body.reason if body is not None else "operator")
        try:
            await asyncio.wait_for(asyncio.wrap_future(future), timeout=_ESTOP_WAIT_S)
        except TimeoutError:
            raise LoopNotRespondingError(
                f"the control loop did not take the e-stop within {_ESTOP_WAIT_S:g} s") from None
        return _estop_response(runtime.estop_status())

    @app.post("/api/estop/clear", response_model=EStopResponse, responses=_NOT_RESPONDING, tags=["run control"])
    def clear_estop() -> EStopResponse:
        """Release the emergency stop: the controller restarts from the input the plant holds and
        its mode resumes; the goal stays stopped (start it again)."""
        return _estop_response(runtime.clear_estop())

    @app.get("/api/plants", response_model=list[str], tags=["plant"])
    def plants() -> list[str]:
        """The plant names PUT /api/plant accepts."""
        return list(runtime.plant_names)

    @app.get("/api/plant", response_model=PlantResponse, tags=["plant"])
    def current_plant() -> PlantResponse:
        """The running plant's description: joints, inputs and their limits."""
        return _plant_response(runtime)

    # -- commands -------------------------------------------------------------

    @app.put("/api/plant", response_model=PlantResponse, responses=_REFUSED, tags=["plant"])
    def switch_plant(body: PlantRequest) -> PlantResponse:
        """Switch to another plant; it starts at rest at t = 0 without payload."""
        runtime.switch_plant(body.name)
        return _plant_response(runtime)

    @app.put("/api/payload", response_model=PayloadResponse, responses=_REFUSED, tags=["plant"])
    def set_payload(body: PayloadRequest) -> PayloadResponse:
        """Attach a payload of ``kg`` or ``lb`` (0 detaches it), up to the plant's maximum, mid-run."""
        if (body.kg is None) == (body.lb is None):
            raise ValueError('give the payload as "kg" or as "lb" (one of them)')
        kg = runtime.set_payload(body.kg) if body.kg is not None else runtime.set_payload_lb(body.lb)
        return PayloadResponse(payload_kg=kg, payload_lb=kg / LB_KG)

    @app.put("/api/command", response_model=CommandResponse, responses={**_REFUSED, **_COMMAND_CONFLICT},
             tags=["plant"])
    def set_command(body: CommandRequest) -> CommandResponse:
        """Hold the open-loop input ``u`` (one value per input, within its limits); only in open loop."""
        return CommandResponse(u=[float(v) for v in runtime.set_command(body.u)])

    # -- control --------------------------------------------------------------

    @app.get("/api/controllers", response_model=list[str], tags=["control"])
    def controllers() -> list[str]:
        """The modes PUT /api/controller accepts."""
        return list(runtime.controller_names)

    @app.get("/api/controller", response_model=ControllerResponse, tags=["control"])
    def current_controller() -> ControllerResponse:
        """The control mode and how the controller keeps up (rate, step times, misses, failures)."""
        return _controller_response(runtime)

    @app.put("/api/controller", response_model=ControllerResponse, responses=_REFUSED, tags=["control"])
    def set_controller(body: ControllerRequest) -> ControllerResponse:
        """Select the control mode; the controller starts at the next tick from the input the plant holds."""
        runtime.set_controller(body.name)
        return _controller_response(runtime)

    @app.get("/api/gains", response_model=dict[str, list[float]], tags=["control"])
    def gains() -> dict[str, list[float]]:
        """The MPC weights, one value per joint: alpha, beta, gamma (and p_target_kpa, pneumatic)."""
        return weights_dict(runtime.weights)

    @app.patch("/api/gains", response_model=dict[str, list[float]], responses=_REFUSED, tags=["control"])
    def patch_gains(body: GainsPatch) -> dict[str, list[float]]:  # type: ignore[valid-type]
        """Change some gains (the others are kept); the controller uses them from its next tick."""
        patch = body.model_dump(exclude_unset=True)  # type: ignore[attr-defined]
        return weights_dict(runtime.patch_weights(patch))

    # -- adaptation -------------------------------------------------------------

    @app.get("/api/adaptive", response_model=AdaptiveResponse, tags=["adaptation"])
    def adaptive() -> AdaptiveResponse:
        """The adaptive law, the adapted joints and the regressor's elements."""
        return _adaptive_response(runtime)

    @app.put("/api/adaptive/law", response_model=AdaptiveResponse, responses={**_REFUSED, **_NOT_ADAPTIVE},
             tags=["adaptation"])
    def set_law(body: LawRequest) -> AdaptiveResponse:
        """Switch the running adaptive controller's law live (theta kept): none, mrac-mpc (MRAC/MPC,
        Eq 4.8-4.12), mrac-direct (Eq 4.13) or composite-mpc. The three but none are also modes."""
        runtime.set_law(body.law)
        return _adaptive_response(runtime)

    @app.get("/api/adaptive/gains", response_model=AdaptiveGains, tags=["adaptation"])
    def adaptive_gains() -> dict[str, Any]:
        """The adaptive gains: alpha_ref per link, gamma and sigma per link and regressor element
        (Eq 4.9, 4.11), the deadband and the composite law's settings."""
        return adaptive_gains_dict(runtime.adaptive_gains)

    @app.patch("/api/adaptive/gains", response_model=AdaptiveGains, responses=_REFUSED, tags=["adaptation"])
    def patch_adaptive_gains(body: AdaptiveGainsPatch) -> dict[str, Any]:  # type: ignore[valid-type]
        """Change some adaptive gains (the others are kept); the controller uses them from its next tick."""
        patch = body.model_dump(exclude_unset=True)  # type: ignore[attr-defined]
        return adaptive_gains_dict(runtime.patch_adaptive_gains(patch))

    @app.get("/api/theta", response_model=ThetaResponse, tags=["adaptation"])
    def theta() -> ThetaResponse:
        """theta per link with the regressor's element names, and the saved theta files."""
        return _theta_response(runtime)

    @app.post("/api/theta/save", response_model=ThetaFileInfo, responses=_REFUSED, tags=["adaptation"])
    def save_theta(body: ThetaSaveRequest | None = None) -> ThetaFileInfo:
        """Save theta to ``<theta dir>/<name>.json`` (default name: the time now); a file of that name is replaced."""
        return _theta_file(runtime.save_theta(body.name if body is not None else None))

    @app.post("/api/theta/load", response_model=ThetaResponse, responses={**_REFUSED, **_NO_FILE},
              tags=["adaptation"])
    def load_theta(body: ThetaNameRequest) -> ThetaResponse:
        """Load a saved theta file (a name from GET /api/theta); one of another plant, other joints
        or another regressor is refused and theta is left as it was."""
        runtime.load_theta(body.name)
        return _theta_response(runtime)

    @app.post("/api/theta/reset", response_model=ThetaResponse, tags=["adaptation"])
    def reset_theta() -> ThetaResponse:
        """theta (and the composite law's part) back to zero."""
        runtime.reset_theta()
        return _theta_response(runtime)

    @app.get("/api/goal", response_model=GoalResponse, tags=["control"])
    def goal() -> GoalResponse:
        """The goal the controller follows: a running script or a held goal."""
        return _goal_response(runtime, runtime.goal)

    @app.put("/api/goal", response_model=GoalResponse, responses={**_REFUSED, **_ESTOP}, tags=["control"])
    def start_goal(body: GoalRequest) -> GoalResponse:
        """Start steps, a sine or a goal script now; its times count from now (sim time)."""
        kind, script = _goal_script(runtime, body)
        repeat = body.repeat if body.repeat is not None else kind != "text"
        return _goal_response(runtime, runtime.start_goal(kind, script, repeat=repeat))

    @app.delete("/api/goal", response_model=GoalResponse, tags=["control"])
    def stop_goal() -> GoalResponse:
        """Stop the goal script; the goal it has reached is held."""
        return _goal_response(runtime, runtime.stop_goal())

    @app.post("/api/reset", response_model=StateResponse, tags=["plant"])
    def reset() -> StateResponse:
        """Put the plant back at rest at t = 0 with its initial input."""
        runtime.reset()
        return state()

    presets = presets if presets is not None else PresetStore()
    app.include_router(presets_router(runtime, presets))
    app.include_router(telemetry_router(runtime))  # WS /api/telemetry, GET /api/loop (console.telemetry)
    app.state.rerun_viewer = RerunWebViewer()  # /api/recordings (console.api_recordings); serve stops it
    app.include_router(recordings_router(runtime, app.state.rerun_viewer))
    app.include_router(run_router(runtime))  # /api/run, /api/goal/demos (console.api_run)
    app.include_router(hardware_router(runtime))  # /api/hardware (console.api_hardware)
    app.state.experiments = ExperimentJobs(runtime.recordings_dir)  # serve stops its processes
    app.include_router(experiments_router(app.state.experiments))  # /api/experiments (console.api_experiments)
    # /api/tuning (console.api_tuning): gain-tuning studies in recordings/tuning, their best loaded as presets
    app.state.tuning = TuningJobs(runtime.recordings_dir / "tuning")  # stopped at exit, or by tuning.close()
    app.include_router(tuning_router(app.state.tuning, runtime, presets))

    return app


def _estop_response(status: EStopStatus) -> EStopResponse:
    return EStopResponse(engaged=status.engaged, since_t_s=status.since_t_s, reason=status.reason,
                         latency_ms=None if status.latency_s is None else status.latency_s * 1e3)


def _controller_response(runtime: Runtime) -> ControllerResponse:
    stats = runtime.snapshot().control
    return ControllerResponse(
        name=runtime.controller,
        active=stats.mode,
        known=list(runtime.controller_names),
        rate_hz=stats.rate_hz,
        horizon=stats.horizon,
        control_rate_hz=_finite(stats.control_rate_hz),
        ticks=stats.ticks,
        step_time_us=stats.step_time_us,
        median_step_time_us=stats.median_step_time_us,
        deadline_misses=stats.deadline_misses,
        skipped_ticks=stats.skipped_ticks,
        solver_failures=stats.solver_failures,
        faults=stats.faults,
        clamped_commands=stats.clamped_commands,
        last_fault=stats.last_fault,
    )


def _adaptive_response(runtime: Runtime) -> AdaptiveResponse:
    layout = runtime.adaptive_layout()
    status = runtime.snapshot().adaptive
    return AdaptiveResponse(
        mode=runtime.controller,
        adaptive=runtime.adaptive,
        law=runtime.law,
        laws=list(ADAPTIVE_LAWS),
        joints=list(runtime.adaptive_links()),
        regressor=[list(link) for link in layout],
        reference_passthrough=None if status is None else status.reference_passthrough,
    )


def _theta_file(f: ThetaFile) -> ThetaFileInfo:
    return ThetaFileInfo(name=f.name, plant=f.plant, saved_at=f.saved_at, law=f.law)


def _theta_response(runtime: Runtime) -> ThetaResponse:
    state = runtime.theta()
    joints, layout = state["joints"], state["regressor"]
    composite = state.get("composite") or {}
    pe_layout, pe_theta = composite.get("regressor", []), composite.get("theta_pe", [])
    links = []
    for i, (joint, elements, values) in enumerate(zip(joints, layout, state["theta"])):
        links.append(ThetaLink(
            link=i + 1, joint=joint, elements=list(elements), theta=[float(v) for v in values],
            composite_elements=list(pe_layout[i]) if i < len(pe_layout) else [],
            theta_composite=[float(v) for v in pe_theta[i]] if i < len(pe_theta) else [],
        ))
    return ThetaResponse(
        plant=runtime.plant,
        mode=runtime.controller,
        law=runtime.law,
        links=links,
        files=[_theta_file(f) for f in runtime.theta_files()],
        directory=str(runtime.theta_dir),
    )


def _goal_script(runtime: Runtime, body: GoalRequest) -> tuple[Literal["steps", "sine", "text"], GoalScript]:
    """The script a goal request asks for, or a ValueError (GoalScriptError) saying what is wrong."""
    if (body.kind is None) == (body.text is None):
        raise ValueError('give either "kind" ("steps" or "sine") or "text" (a goal script), not both')
    info = runtime.info
    if body.text is not None:
        return "text", parse_goal_text(body.text, info)
    joints = tuple(range(info.n_joints)) if body.joints is None else resolve_joints(body.joints, info)
    offset = body.offset_deg if isinstance(body.offset_deg, float) else list(body.offset_deg)
    if body.kind == "steps":
        return "steps", build_steps(info, body.amplitude_deg, body.hold_s, joints, offset)
    return "sine", build_sine(info, body.amplitude_deg, body.period_s, joints, offset)


def _goal_response(runtime: Runtime, goal: LiveGoal) -> GoalResponse:
    t_s = runtime.sim_time_s()
    script = goal.script
    return GoalResponse(
        kind=goal.kind,
        running=goal.running(t_s),
        t_start_s=None if script is None else goal.t_start_s,
        script_time_s=None if script is None else goal.script_time_s(t_s),
        duration_s=None if script is None else script.duration_s,
        repeat=goal.repeat,
        text=goal.text(),
        q_goal_rad=[float(v) for v in goal.q_goal(t_s)],
    )


def _plant_response(runtime: Runtime) -> PlantResponse:
    info = runtime.info
    return PlantResponse(
        name=info.name,
        joint_names=list(info.joint_names),
        input_kind=info.input_kind.value,
        input_names=list(info.input_names),
        u_min=[float(v) for v in info.u_min],
        u_max=[float(v) for v in info.u_max],
        q_min_rad=[float(v) for v in info.q_min_rad],
        q_max_rad=[float(v) for v in info.q_max_rad],
        max_payload_kg=float(info.max_payload_kg),
        rate_hz=float(info.rate_hz),
    )
