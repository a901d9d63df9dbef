"""REST endpoints for presets and for resetting the gains: :func:`presets_router`.

``GET /api/presets`` lists the saved presets, ``GET /api/presets/{name}`` shows one,
``PUT /api/presets/{name}`` saves what runs now under that name, ``POST
/api/presets/{name}/load`` applies one, ``DELETE /api/presets/{name}`` removes one,
and ``POST /api/gains/reset`` puts the weights to a weight set (``?weights=tuned`` or
``thesis``) and the adaptive gains back to their defaults (see :mod:`console.presets`). A
name that is not a plain file name, a preset of another plant or one whose gains the
schemas refuse get 422 with the reason (nothing changed); an unknown name 404.
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Query
from pydantic import BaseModel, Field

from controllers.gains import WEIGHT_SETS

from console.control import adaptive_gains_dict, weights_dict
from console.api_common import ErrorResponse
from console.presets import Preset, PresetNotFoundError, PresetStore, load_preset, reset_gains, save_preset
from console.runtime import Runtime

__all__ = ["presets_router"]


class PresetInfo(BaseModel):
    name: str = Field(description="what the other /api/presets/{name} routes take")
    plant: str | None = Field(description="the plant it was saved on")
    controller: str | None = Field(description="the control mode it selects")
    law: str | None = Field(description="the adaptive law (adaptive modes only)")
    saved_at: str | None = Field(description="when it was saved, ISO 8601")
    error: str | None = Field(None, description="why the file does not read as a preset (null when it does)")


class PresetList(BaseModel):
    directory: str = Field(description="where presets are saved (<name>.toml)")
    presets: list[PresetInfo] = Field(description="the saved presets, by name")


class PresetResponse(BaseModel):
    name: str
    plant: str
    controller: str
    law: str | None = Field(description="the adaptive law (adaptive modes only)")
    saved_at: str | None
    weights: dict[str, Any] = Field(description="the MPC weights, one value per joint (as in GET /api/gains)")
    adaptive_gains: dict[str, Any] | None = Field(
        description="the adaptive gains (as in GET /api/adaptive/gains); null outside the adaptive modes"
    )


class GainsResetResponse(BaseModel):
    weights: dict[str, list[float]] = Field(description="the weight set's MPC weights, now in use")
    adaptive_gains: dict[str, Any] | None = Field(
        description="the default adaptive gains, now in use (null on a plant without an adaptive controller)"
    )


_NAME_REFUSED = {422: {"model": ErrorResponse, "description": "not a plain name, or a preset that does not fit; "
                       "nothing changed"}}
_NO_PRESET = {404: {"model": ErrorResponse, "description": "no saved preset of that name"}}


def _response(preset: Preset) -> PresetResponse:
    return PresetResponse(name=preset.name, plant=preset.plant, controller=preset.controller, law=preset.law,
                          saved_at=preset.saved_at, weights=preset.weights, adaptive_gains=preset.adaptive_gains)


def presets_router(runtime: Runtime, store: PresetStore) -> APIRouter:
    """The preset and gains-reset routes of ``runtime``, with presets in ``store``."""
    router = APIRouter(tags=["presets"])

    def not_found(err: PresetNotFoundError) -> HTTPException:
        return HTTPException(404, str(err.args[0] if err.args else err))

    @router.get("/api/presets", response_model=PresetList)
    def list_presets() -> PresetList:
        """The saved presets: name, plant, mode, law and when saved (a broken file with its error)."""
        return PresetList(directory=str(store.folder), presets=[PresetInfo(**p) for p in store.list()])

    @router.get("/api/presets/{name}", response_model=PresetResponse, responses={**_NAME_REFUSED, **_NO_PRESET})
    def get_preset(name: str) -> PresetResponse:
        """What preset ``name`` holds (read from its file, not applied)."""
        try:
            return _response(store.read(name))
        except PresetNotFoundError as err:
            raise not_found(err) from None

    @router.put("/api/presets/{name}", response_model=PresetResponse, responses=_NAME_REFUSED)
    def put_preset(name: str) -> PresetResponse:
        """Save what runs now (plant, mode, weights; law and adaptive gains in an adaptive mode)
        as ``<presets dir>/<name>.toml``; a preset of that name is replaced."""
        return _response(save_preset(runtime, store, name))

    @router.post("/api/presets/{name}/load", response_model=PresetResponse,
                 responses={**_NAME_REFUSED, **_NO_PRESET})
    def load(name: str) -> PresetResponse:
        """Apply preset ``name``: its mode (unless it runs), weights, adaptive gains and law, from the
        next control tick. One of another plant, or whose gains the schemas refuse: 422, nothing changed."""
        try:
            return _response(load_preset(runtime, store, name))
        except PresetNotFoundError as err:
            raise not_found(err) from None

    @router.delete("/api/presets/{name}", response_model=PresetInfo, responses={**_NAME_REFUSED, **_NO_PRESET})
    def delete_preset(name: str) -> PresetInfo:
        """Remove preset ``name``; answers what it held."""
        try:
            preset = store.delete(name)
        except PresetNotFoundError as err:
            raise not_found(err) from None
        if preset is None:
            return PresetInfo(name=name, plant=None, controller=None, law=None, saved_at=None,
                              error="the file did not read as a preset")
        return PresetInfo(**preset.summary())

    @router.post("/api/gains/reset", response_model=GainsResetResponse, tags=["control"])
    def reset(
        weights: Literal[WEIGHT_SETS] | None = Query(
            None, description="the weight set: `tuned` (what the console starts on in simulation) or `thesis` "
            "(the thesis's weights); default: the one the console started with",
        ),
    ) -> GainsResetResponse:
        """The MPC weights to a weight set (by default the one the console started with: tuned in
        simulation, the thesis's on a real robot) and the adaptive gains back to their defaults
        (those of the law asked for last); mode, theta and goal kept."""
        chosen, adaptive = reset_gains(runtime, weights)
        return GainsResetResponse(weights=weights_dict(chosen),
                                  adaptive_gains=None if adaptive is None else adaptive_gains_dict(adaptive))

    return router
