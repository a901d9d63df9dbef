"""What every HTTP answer of the console shares: the error body, strict request types, JSON-safe numbers.

A refused request gets ``{"detail": "<what was wrong>"}`` (:class:`ErrorResponse`, one
model for every router, so the OpenAPI document names one schema; :data:`ERROR_RESPONSES`
declares it on every operation); numbers that may be NaN or infinite (a diverged state)
go out as ``null`` (:func:`finite_list`).

Request models take their numbers, integers and booleans as :data:`StrictNumber`,
:data:`StrictInt` and :data:`StrictBool`: pydantic's lax mode would take ``true`` as 1,
``"1.5"`` as 1.5 and ``1`` as true, so a typo in a client (or a checkbox sent where a
weight belongs) would change the arm instead of being refused. :func:`validation_message`
turns pydantic's errors into the one readable string of the error body.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, BeforeValidator, Field

from plant.interface import Fault

__all__ = [
    "ErrorResponse",
    "ERROR_RESPONSES",
    "StrictNumber",
    "StrictInt",
    "StrictBool",
    "QueryBool",
    "json_text",
    "error_text",
    "validation_message",
    "finite_list",
    "fault_names",
]


class ErrorResponse(BaseModel):
    """What every refused request gets back."""

    detail: str = Field(description="what was wrong, in words")


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    422: {"model": ErrorResponse, "description": "refused (malformed or out of range); nothing changed"},
    413: {"model": ErrorResponse, "description": "the request body is larger than the console takes "
          "(console.request_limits); nothing was read"},
}
"""The errors any operation can answer, declared on all of them (``FastAPI(responses=...)``);
an operation's own declaration of a code (a more specific description) wins."""

StrictNumber = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite JSON number, integer or decimal (given as a float); ``true``/``false``, strings,
``null``, NaN and infinities are refused."""
StrictInt = Annotated[int, Field(strict=True)]
"""A JSON integer; ``true``/``false``, ``2.0`` and ``"2"`` are refused."""
StrictBool = Annotated[bool, Field(strict=True)]
"""JSON ``true`` or ``false``; ``1``, ``0`` and ``"yes"`` are refused."""


def _query_bool(value: object) -> object:
    """A query string's ``true``/``false`` (any case); ``1``, ``yes``, ``on`` are refused."""
    if isinstance(value, str):
        word = value.strip().lower()
        if word in ("true", "false"):
            return word == "true"
        raise ValueError(f"must be true or false, got {value!r}")
    return value


QueryBool = Annotated[bool, BeforeValidator(_query_bool), Field(strict=True)]
"""A boolean query parameter: ``?x=true`` or ``?x=false`` (the OpenAPI type stays boolean)."""


# -- readable errors ---------------------------------------------------------------------

_TYPE_WORDS = {
    "float_type": "a number", "float_parsing": "a number",
    "int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
    "bool_type": "true or false", "bool_parsing": "true or false",
    "string_type": "a string",
    "list_type": "a list", "tuple_type": "a list",
    "dict_type": "a JSON object", "model_type": "a JSON object", "model_attributes_type": "a JSON object",
}
_COMPARISONS = {"greater_than_equal": (">=", "ge"), "greater_than": (">", "gt"),
                "less_than_equal": ("<=", "le"), "less_than": ("<", "lt")}
# pydantic names a union's member in the error location ("float", "list[float]", "int", ...)
_UNION_TAG = re.compile(r"^(?:int|float|str|bool|bytes|none|[a-z]+(?:-[a-z]+)*\[.*\]|constrained-[a-z]+)$")


def json_text(value: object, limit: int = 40) -> str:
    """``value`` as a client wrote it in JSON (``true``, ``null``, ``"1"``), cut to about ``limit``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, int):
        text = str(value)
        return text if len(text) <= limit else f"{text[:12]}...({len(text)} digits)"
    if isinstance(value, float):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity") if math.isinf(value) \
            else repr(value)
    if isinstance(value, (bytes, bytearray)):
        return "a body that is not JSON"
    try:
        text = json.dumps(value, allow_nan=True, default=str)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def error_text(err: Mapping[str, Any]) -> tuple[str | None, str]:
    """One pydantic error as (the value shown, or None; what is wrong), e.g.
    ``("true", "must be a number")`` or ``("-1.0", "must be >= 0")``; callers put the location
    in front: ``f"{where} = {shown}: {what}"``."""
    kind = str(err.get("type", ""))
    ctx = err.get("ctx") or {}
    value = err.get("input")
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    shown = json_text(value) if number else None
    if kind in _TYPE_WORDS:
        if kind == "float_type" and isinstance(value, int) and not isinstance(value, bool):
            return shown, "must be a finite number (this integer is too large for one)"
        return json_text(value), f"must be {_TYPE_WORDS[kind]}"
    if kind == "finite_number":
        return shown, "must be a finite number (NaN and infinity are refused)"
    if kind in _COMPARISONS:
        op, key = _COMPARISONS[kind]
        limit = ctx.get(key, 0.0)
        return shown, f"must be {op} {limit:g}" if isinstance(limit, (int, float)) else f"must be {op} {limit}"
    if kind in ("string_too_long", "string_too_short"):
        bound = ctx.get("max_length" if kind == "string_too_long" else "min_length")
        return None, f"must have at {'most' if kind == 'string_too_long' else 'least'} {bound} characters"
    if kind in ("too_long", "too_short"):
        bound = ctx.get("max_length" if kind == "too_long" else "min_length")
        got = f", got {ctx['actual_length']}" if "actual_length" in ctx else ""
        return None, f"must have at {'most' if kind == 'too_long' else 'least'} {bound} items{got}"
    if kind == "missing":
        return None, "is required"
    if kind == "extra_forbidden":
        return None, "is not a field of this request"
    if kind == "literal_error":
        return json_text(value), f"must be {ctx.get('expected', 'one of the listed values')}"
    if kind == "json_invalid":
        why = ctx.get("error")
        return None, "not valid JSON" + (f" ({why})" if why else "")
    message = str(err.get("msg", "invalid"))
    for prefix in ("Value error, ", "Assertion failed, "):
        message = message.removeprefix(prefix)
    return shown, message


def _where(loc: tuple[Any, ...]) -> str:
    """("body", "u", 2) -> "u[2]"; ("query", "rate_hz") -> "query parameter rate_hz"."""
    parts = [p for p in loc if not (isinstance(p, str) and _UNION_TAG.match(p))]
    prefix = ""
    if parts and parts[0] in ("body", "query", "path", "header", "cookie"):
        source, parts = parts[0], parts[1:]
        if source != "body":
            prefix = f"{source} parameter "
        elif parts and isinstance(parts[0], int) and len(loc) == 2:  # ("body", 8): a JSON decode position
            parts = []
    out = ""
    for part in parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return prefix + (out or "body")


def validation_message(errors: Iterable[Mapping[str, Any]], content_type: str | None = None) -> str:
    """pydantic's errors as one readable string: ``where = value: what`` items joined by ``; ``.

    A union's members each report an error; they are merged: a member whose type matched
    says what is wrong inside it (the others' "must be a list" are dropped), and when none
    matched they are listed together ("must be a number or a list"). ``content_type``: the
    request's, named when a body was not sent as JSON."""
    items: list[tuple[str, tuple, Mapping[str, Any]]] = []
    for err in errors:
        loc = tuple(err.get("loc", ()))
        items.append((_where(loc), tuple(p for p in loc if not (isinstance(p, str) and _UNION_TAG.match(p))), err))
    deeper = {loc[:k] for _w, loc, _e in items for k in range(len(loc))}
    grouped: dict[str, list[Mapping[str, Any]]] = {}
    for where, loc, err in items:
        if err.get("type") in _TYPE_WORDS and loc in deeper:
            continue  # a union member of another shape; the one that matched says more
        grouped.setdefault(where, []).append(err)
    parts = []
    for where, errs in grouped.items():
        specific = [e for e in errs if e.get("type") not in _TYPE_WORDS]
        if specific:
            errs = specific
        elif len(errs) > 1:
            words = list(dict.fromkeys(_TYPE_WORDS[str(e["type"])] for e in errs))
            parts.append(f"{where} = {json_text(errs[0].get('input'))}: must be {' or '.join(words)}")
            continue
        for err in errs:
            if where == "body" and isinstance(err.get("input"), (bytes, bytearray)):
                got = f"content-type {content_type}" if content_type else "no content-type"
                parts.append(f"body: send a JSON object as content-type application/json (got {got})")
                continue
            if where == "body" and err.get("type") == "missing":
                parts.append("body: a JSON object is required")
                continue
            if err.get("type") == "json_invalid":  # FastAPI puts the character's position in the location
                loc = tuple(err.get("loc", ()))
                at = f" at character {loc[-1]}" if loc and isinstance(loc[-1], int) else ""
                parts.append(f"body: not valid JSON ({(err.get('ctx') or {}).get('error', 'decode error')}{at})")
                continue
            shown, what = error_text(err)
            parts.append(f"{where}{'' if shown is None else ' = ' + shown}: {what}")
    return "; ".join(dict.fromkeys(parts)) or "invalid request"


def finite_list(values: Any) -> list[float | None]:
    """A JSON-safe flat list: NaN/inf (a diverged state) become null."""
    return [float(v) if math.isfinite(v) else None for v in np.asarray(values, dtype=float).reshape(-1)]


def fault_names(faults: Fault) -> list[str]:
    """The names of the :class:`plant.interface.Fault` flags set in ``faults``."""
    return [str(f.name) for f in Fault if f and f in faults]
