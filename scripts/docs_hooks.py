"""MkDocs hooks (mkdocs.yml ``hooks:``): the parts of the docs that the code and the data write.

A page asks for a generated block with a marker on a line of its own, ``<!-- softarm:NAME ARG -->``;
:func:`on_page_markdown` replaces it before the page is rendered. An unknown marker, a missing
summary or a result of :data:`scripts.results.RESULTS` that no page shows fails the build, so
nothing here can silently go stale:

- ``http-api``: the HTTP API, rendered from the OpenAPI document the console serves
  (``console.app.create_app(...).openapi()``, the same as ``GET /openapi.json``);
- ``results SLUG``: one results table, from ``docs/results/SLUG.json`` (:mod:`scripts.results`);
- ``experiments``: the shipped experiments, from their TOML files;
- ``plants`` and ``control-modes``: the catalog of plants (``plant.PLANT_NAMES``) and of the
  controllers (``controllers.catalog.CONTROLLERS``);
- ``cli``: every ``softarm`` subcommand's ``--help``, from the argument parser.

Everything is computed from the checkout: the build fetches nothing.
"""

from __future__ import annotations

import argparse
import html
import json
import re
import sys
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from scripts import results  # noqa: E402 (after the path: the hooks run inside mkdocs)

MARKER = re.compile(r"^<!-- softarm:(?P<name>[a-z-]+)(?: (?P<arg>\S+))? -->$", re.MULTILINE)
"""A generated block's marker: ``<!-- softarm:NAME -->`` or ``<!-- softarm:NAME ARG -->``, alone on its line."""

_shown_results: set[str] = set()


# -- the HTTP API ---------------------------------------------------------------------------


@lru_cache(maxsize=1)
def openapi_document() -> dict:
    """The console's OpenAPI document, as ``GET /openapi.json`` serves it (a King Louie console,
    not started: the document does not depend on the plant)."""
    from console.app import create_app
    from console.runtime import Runtime

    with tempfile.TemporaryDirectory(prefix="softarm-docs-") as recordings:
        runtime = Runtime("king-louie", warm_up=False, recordings_dir=recordings)
        return create_app(runtime, None).openapi()


def _ref_name(ref: str) -> str:
    return ref.rsplit("/", 1)[-1]


def _schema_anchor(name: str) -> str:
    return "schema-" + re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _type(schema: dict) -> str:
    """A schema's type in a few words, with links to the named schemas it uses."""
    if "$ref" in schema:
        name = _ref_name(schema["$ref"])
        return f"[{name}](#{_schema_anchor(name)})"
    if "anyOf" in schema or "oneOf" in schema:
        options = schema.get("anyOf", schema.get("oneOf"))
        return " or ".join(dict.fromkeys(_type(s) for s in options))
    if "enum" in schema:
        return " \\| ".join(f"`{json.dumps(v)}`" for v in schema["enum"])
    if "const" in schema:
        return f"`{json.dumps(schema['const'])}`"
    kind = schema.get("type")
    if kind == "array":
        items = schema.get("items")
        if "prefixItems" in schema:
            return "[" + ", ".join(_type(s) for s in schema["prefixItems"]) + "]"
        return f"array of {_type(items)}" if items else "array"
    if kind == "object" and isinstance(schema.get("additionalProperties"), dict):
        return f"object of {_type(schema['additionalProperties'])}"
    if isinstance(kind, list):
        return " or ".join(kind)
    return kind or "any"


def _limits(schema: dict) -> str:
    words = []
    for key, word in (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="), ("exclusiveMaximum", "<"),
                      ("minLength", "length >="), ("maxLength", "length <="), ("minItems", "items >="),
                      ("maxItems", "items <=")):
        if key in schema:
            words.append(f"{word} {schema[key]}")
    if "default" in schema:
        words.append(f"default `{json.dumps(schema['default'])}`")
    return "; ".join(words)


_ROLE = re.compile(r":(?:meth|class|func|mod|data|attr|exc):`~?([^`]+)`")


def _prose(text: str) -> str:
    """A docstring's text as Markdown: Sphinx roles (``:class:`X```) become code."""
    return _ROLE.sub(r"`\1`", text.strip())


def _cell(text: str) -> str:
    """Text fit for one Markdown table cell."""
    return " ".join(html.escape(_prose(text), quote=False).split()).replace("|", "\\|")


def _what(description: str, schema: dict) -> str:
    limits = _limits(schema)
    return description + (f" ({limits})" if limits else "")


def _fields_table(schema: dict) -> list[str]:
    """A table of an object schema's fields: name, type, required, what."""
    props = schema.get("properties", {})
    if not props:
        return [f"{_type(schema)}", ""]
    required = set(schema.get("required", []))
    lines = ["| field | type | required | what |", "|---|---|---|---|"]
    for name, prop in props.items():
        what = _what(prop.get("description", ""), prop)
        lines.append(f"| `{name}` | {_type(prop)} | {'yes' if name in required else ''} | {_cell(what)} |")
    return lines + [""]


def _body_schema(content: dict) -> dict | None:
    for media in ("application/json", "text/html", "application/octet-stream"):
        if media in content:
            return content[media].get("schema", {})
    return next(iter(content.values()), {}).get("schema") if content else None


def render_http_api(doc: dict | None = None) -> str:
    """The HTTP API reference: every operation of the OpenAPI document, by tag, then the schemas."""
    doc = doc or openapi_document()
    by_tag: dict[str, list[tuple[str, str, dict]]] = {}
    for path, item in doc["paths"].items():
        for method, op in item.items():
            if method not in ("get", "put", "post", "patch", "delete"):
                continue
            by_tag.setdefault((op.get("tags") or ["other"])[0], []).append((method.upper(), path, op))
    every = [(method, path, op) for ops in by_tag.values() for method, path, op in ops]
    common = {  # the answers every operation declares alike (422 and 413): said once, here
        status: response for status, response in every[0][2].get("responses", {}).items()
        if all(op.get("responses", {}).get(status) == response for _, _, op in every)
    }
    lines: list[str] = []
    if common:
        lines += ["Every operation may also answer:", "", "| status | when | body |", "|---|---|---|"]
        lines += [f"| {status} | {_cell(r.get('description', ''))} | {_type(_body_schema(r.get('content', {})) or {})} |"
                  for status, r in common.items()]
        lines.append("")
    for tag, ops in by_tag.items():
        lines += [f"### {tag[:1].upper() + tag[1:]}", ""]
        for method, path, op in ops:
            lines += [f"#### `{method} {path}`", ""]
            if op.get("description"):
                lines += [_prose(op["description"]), ""]
            elif op.get("summary"):
                lines += [op["summary"], ""]
            params = op.get("parameters", [])
            if params:
                lines += ["| parameter | in | type | required | what |", "|---|---|---|---|---|"]
                for p in params:
                    schema = p.get("schema", {})
                    what = _what(p.get("description", ""), schema)
                    lines.append(f"| `{p['name']}` | {p['in']} | {_type(schema)} | {'yes' if p.get('required') else ''} "
                                 f"| {_cell(what)} |")
                lines.append("")
            body = op.get("requestBody")
            if body:
                schema = _body_schema(body.get("content", {})) or {}
                lines += [f"Request body ({'required' if body.get('required') else 'optional'}): {_type(schema)}", ""]
            answers = []
            for status, response in op.get("responses", {}).items():
                if common.get(status) == response:
                    continue
                schema = _body_schema(response.get("content", {}))
                kind = f" {_type(schema)}" if schema else ""
                answers.append(f"| {status} | {_cell(response.get('description', ''))} |{kind} |")
            if answers:
                lines += ["| status | when | body |", "|---|---|---|", *answers, ""]
    schemas = doc.get("components", {}).get("schemas", {})
    if schemas:
        lines += ["### Schemas", ""]
        for name, schema in sorted(schemas.items()):
            lines += [f"#### {name} {{#{_schema_anchor(name)}}}", ""]
            if schema.get("description"):
                lines += [_prose(schema["description"]), ""]
            lines += _fields_table(schema)
    return "\n".join(lines)


# -- catalogs -------------------------------------------------------------------------------


def render_experiments() -> str:
    """The shipped experiments (``softarm experiment --list``): name, and what each reproduces."""
    import tomllib

    from console.experiments.schema import named_experiments

    lines = ["| experiment | what it reproduces |", "|---|---|"]
    for name, path in named_experiments().items():
        description = tomllib.loads(path.read_text()).get("description", "")
        lines.append(f"| `{name}` | {_cell(description)} |")
    return "\n".join(lines) + "\n"


def render_plants() -> str:
    """The plants (``plant.PLANT_NAMES``): joints, state and input sizes, input kind, largest payload."""
    import plant

    lines = ["| plant | joints | states `x` | inputs `u` | input | largest payload (kg) |", "|---|---|---|---|---|---|"]
    for name in plant.PLANT_NAMES:
        model = plant.load_model(name)
        joints = ", ".join(f"`{j}`" for j in model.joint_names)
        if model.input_kind == plant.InputKind.PRESSURE:
            kind = f"chamber pressures, {float(model.u_min.min()):g} to {float(model.u_max.max()):g} kPa"
        else:
            kind = "q_des, rad, within the joint limits"
        lines.append(f"| `{name}` | {model.n_joints}: {joints} | {model.n_states} | {model.n_inputs} | {kind} "
                     f"| {model.max_payload_kg:.2f} |")
    return "\n".join(lines) + "\n"


def render_control_modes() -> str:
    """The controllers of :mod:`controllers.catalog`: what each is, where the thesis defines it, the
    plants that offer it in the console (``nl-ctl``: experiments only)."""
    import plant
    from controllers.catalog import CONTROLLERS, OPEN_LOOP, modes_for

    offered = {name: set(modes_for(name)) for name in plant.PLANT_NAMES}
    lines = ["| mode | what | thesis | console on |", "|---|---|---|---|",
             f"| `{OPEN_LOOP}` | no controller: the operator's slider inputs are held | | all |"]
    for c in CONTROLLERS:
        where = [p for p in plant.PLANT_NAMES if c.name in offered[p]]
        shown = ("experiments only" if not where else
                 "all" if len(where) == len(plant.PLANT_NAMES) else ", ".join(where))
        lines.append(f"| `{c.name}` | {c.summary} | {c.thesis} | {shown} |")
    return "\n".join(lines) + "\n"


def render_cli() -> str:
    """``softarm --help`` and each subcommand's, from :func:`console.cli.build_parser`."""
    from console.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    lines = ["```text", parser.format_help().rstrip(), "```", ""]
    for name, command in sub.choices.items():
        lines += [f"## `softarm {name}`", "", "```text", command.format_help().rstrip(), "```", ""]
    return "\n".join(lines)


# -- the hooks ------------------------------------------------------------------------------


def expand(name: str, arg: str | None) -> str:
    """The Markdown a marker stands for (ValueError for an unknown marker)."""
    if name == "results":
        if not arg:
            raise ValueError("<!-- softarm:results SLUG -->: the slug is missing")
        results.result(arg)  # a slug of RESULTS (KeyError naming the known ones)
        _shown_results.add(arg)
        return results.render(results.load_summary(arg))
    simple = {"http-api": render_http_api, "experiments": render_experiments, "plants": render_plants,
              "control-modes": render_control_modes, "cli": render_cli}
    if name not in simple or arg:
        raise ValueError(f"unknown docs marker <!-- softarm:{name}{' ' + arg if arg else ''} -->")
    return simple[name]()


def on_pre_build(config: Any) -> None:
    """Start counting which results the pages show."""
    _shown_results.clear()


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Replace every ``<!-- softarm:... -->`` marker of the page by its generated Markdown."""
    return MARKER.sub(lambda m: expand(m["name"], m["arg"]), markdown)


def on_post_build(config: Any) -> None:
    """Fail the build when a published result (``scripts.results.RESULTS``) is on no page."""
    missing = [r.slug for r in results.RESULTS if r.slug not in _shown_results]
    if missing:
        raise ValueError(f"results no page shows (add <!-- softarm:results SLUG --> markers): {missing}")
