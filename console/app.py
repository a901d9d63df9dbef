"""The console's REST API and operator page: :func:`create_app`.

Every endpoint talks to a :class:`~console.runtime.Runtime` through its
thread-safe methods, so a request never blocks the physics loop for longer than
a copy. Bad input is answered with 422 and ``{"detail": "<readable message>"}``
(one string, naming the field, the element and the limit), and the simulation
goes on as before. Note that Python's JSON parser accepts ``NaN`` and
``Infinity`` literals in request bodies: every float field here refuses them.
"""

from __future__ import annotations

import logging
import math
from importlib import resources
from typing import Annotated, Any

import numpy as np
import swagger_ui_bundle
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from plant.interface import Fault

from console.runtime import Runtime, Snapshot

__all__ = ["create_app"]

logger = logging.getLogger(__name__)

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]

_WEB_MEDIA_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}


class ErrorResponse(BaseModel):
    """What every refused request gets back."""

    detail: str = Field(description="what was wrong, in words")


class HealthResponse(BaseModel):
    status: str = Field(description='"ok" while the physics loop runs, else "stopped"')
    plant: str
    loop_rate_hz: float = Field(description="physics steps per wall second over the last second")
    real_time_factor: float = Field(description="simulated seconds per wall second")
    overruns: int = Field(description="ticks in which the loop dropped a backlog")
    t_s: float = Field(description="simulated time, s")
    viser_url: str | None = Field(description="URL of the viser 3D view")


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
    name: str = Field(description="plant name, see GET /api/plants")


class PayloadRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"kg": 1.36}]})
    kg: FiniteFloat = Field(description="true payload in kg; 0 detaches it")


class PayloadResponse(BaseModel):
    payload_kg: float


class CommandRequest(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{"u": [35.0, 35.0]}]})
    u: list[FiniteFloat] = Field(
        description="open-loop input: chamber pressures [p+ ..., p- ...] in kPa, or q_des in rad (Baxter)"
    )


class CommandResponse(BaseModel):
    u: list[float] = Field(description="the input the plant holds now")


def _floats(values: np.ndarray) -> list[float | None]:
    """A JSON-safe list: NaN/inf (a diverged state) become null."""
    return [float(v) if math.isfinite(v) else None for v in np.asarray(values, dtype=float)]


def _finite(value: float) -> float:
    return float(value) if math.isfinite(value) else 0.0


def _fault_names(snap: Snapshot) -> list[str]:
    return [str(f.name) for f in Fault if f in snap.faults]


def _format_location(loc: tuple[Any, ...]) -> str:
    """("body", "u", 2) -> "u[2]"."""
    out = ""
    for part in loc:
        if part == "body" and not out:
            continue
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "body"


def _validation_message(err: RequestValidationError) -> str:
    parts = []
    for e in err.errors():
        where = _format_location(tuple(e.get("loc", ())))
        msg = e.get("msg", "invalid")
        if e.get("type") == "finite_number":
            msg = "must be a finite number (NaN and infinity are refused)"
        parts.append(f"{where}: {msg}")
    return "; ".join(parts) or "invalid request"


def _read_web_file(name: str) -> bytes:
    return (resources.files("web") / name).read_bytes()


_REFUSED = {422: {"model": ErrorResponse, "description": "refused; the simulation goes on unchanged"}}


def create_app(runtime: Runtime, viewer_url: str | None) -> FastAPI:
    """The console's FastAPI app, serving ``runtime`` and pointing at ``viewer_url``.

    Args:
        runtime: the running plant (its loop thread is started and stopped by the caller).
        viewer_url: URL of the viser 3D view, reported by /api/health and
            embedded by the operator page; None when there is no viewer.
    """
    app = FastAPI(
        title="softarm console",
        version="0.1.0",
        summary="Watch and command a simulated soft arm in real time.",
        docs_url=None,  # served below from the installed swagger-ui files: no CDN, works offline
    )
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

    @app.exception_handler(RequestValidationError)
    async def _on_invalid(_request: Request, err: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": _validation_message(err)})

    @app.exception_handler(ValueError)
    async def _on_value_error(_request: Request, err: ValueError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": str(err)})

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
        )

    @app.get("/api/state", response_model=StateResponse, tags=["status"])
    def state() -> StateResponse:
        """The latest measurement and the input the plant holds."""
        snap = runtime.snapshot()
        m = snap.measurement
        return StateResponse(
            plant=snap.plant,
            t_s=m.t_s,
            q_rad=_floats(m.q_rad),
            qd_rad_s=_floats(m.qd_rad_s),
            p_plus_kpa=_floats(m.p_plus_kpa),
            p_minus_kpa=_floats(m.p_minus_kpa),
            u=_floats(snap.u),
            payload_kg=snap.payload_kg,
            faults=_fault_names(snap),
        )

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
        """Attach a payload of ``kg`` (0 detaches it), up to the plant's maximum."""
        return PayloadResponse(payload_kg=runtime.set_payload(body.kg))

    @app.put("/api/command", response_model=CommandResponse, responses=_REFUSED, tags=["plant"])
    def set_command(body: CommandRequest) -> CommandResponse:
        """Hold the open-loop input ``u`` (one value per input, within its limits)."""
        return CommandResponse(u=[float(v) for v in runtime.set_command(body.u)])

    @app.post("/api/reset", response_model=StateResponse, tags=["plant"])
    def reset() -> StateResponse:
        """Put the plant back at rest at t = 0 with its initial input."""
        runtime.reset()
        return state()

    return app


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
