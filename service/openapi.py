"""The service's OpenAPI document, shaped for client generators (`python -m service.write_openapi`
writes it to openapi/openapi.json).

FastAPI's own document made a poor client (`openapi-python-client` gave `sync()` returning None
and models named `ReadyzReadyzGetResponseReadyzReadyzGet`): operationIds were generated from the
function, path and method (`sample_v1_sample_post`), some bodies were untitled inline schemas,
and `info.version` was not the package's. Here, centrally for every route:

- operationId: the last segment of the path (`sample`, `models`, `healthz`): the paths are the
  HTTP contract, so the ids stay as stable as it;
- summary: the docstring's first clause, where a route gives none (`add_summaries`);
- every request and response body is a named component (`$ref`), with no `$defs` left inline;
  an inline body this module cannot name is an error at start-up, not a silent anonymous model;
- `info.version`: the installed package's version.
"""

import re
import tomllib
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as package_version
from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from pydantic import BaseModel

from service.schemas import Health, Ready

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "openapi" / "openapi.json"
COMPONENTS = "#/components/schemas/"

# Bodies FastAPI leaves inline, by (operationId, "request" or status, media type): a name for a
# composite schema, or the model that documents an untyped dict a route returns.
NAMES: dict[tuple[str, str, str], str | type[BaseModel]] = {
    ("healthz", "200", "application/json"): Health,
    ("readyz", "200", "application/json"): Ready,
    ("reconstruct", "request", "application/json"): "ReconstructInput",
    ("reconstruct", "request", "multipart/form-data"): "ReconstructUpload",
    ("reconstruct", "200", "application/json"): "Reconstruction",
}


def project_version() -> str:
    """The installed package's version; from pyproject.toml in a checkout that is not
    installed."""
    try:
        return package_version("dspp-humans")
    except PackageNotFoundError:
        return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def operation_id(route: APIRoute) -> str:
    """`generate_unique_id_function` of the app: POST /v1/sample is `sample`."""
    return re.sub(r"\W", "_", route.path.rstrip("/").rsplit("/", 1)[-1]) or "root"


def docstring_summary(description: str) -> str:
    """The first clause of a docstring (up to the first '.', ':' or ';' before a space), without
    its parentheses: "Random humans (a sampled shape ...), shapes (rest pose) or poses." gives
    "Random humans, shapes or poses"."""
    text = re.sub(r"\s*\([^()]*\)", "", " ".join(description.split()))
    return re.split(r"[.:;](?:\s|$)", text, maxsplit=1)[0].strip()


def add_summaries(router: APIRouter) -> None:
    """Before the router is included: a summary for each route that has none."""
    for route in router.routes:
        if isinstance(route, APIRoute) and route.summary is None and route.description:
            route.summary = docstring_summary(route.description)


def _rewrite_refs(node, old: str, new: str):
    if isinstance(node, dict):
        return {k: (v.replace(old, new, 1) if k == "$ref" and isinstance(v, str)
                    else _rewrite_refs(v, old, new)) for k, v in node.items()}
    if isinstance(node, list):
        return [_rewrite_refs(v, old, new) for v in node]
    return node


def _add_component(schemas: dict, name: str, schema: dict) -> None:
    """Put schema (and the `$defs` it carries) under components, refs rewritten to point there."""
    schema = _rewrite_refs(dict(schema), "#/$defs/", COMPONENTS)
    for def_name, definition in schema.pop("$defs", {}).items():
        _add_component(schemas, def_name, definition)
    schema["title"] = name
    if schemas.get(name, schema) != schema:
        raise ValueError(f"OpenAPI: two different schemas are named {name}")
    schemas[name] = schema


def _named(schemas: dict, schema: dict, name: str) -> dict:
    """A $ref to schema as a named component; inline members of oneOf/anyOf with a title
    become components of their own, with a discriminator when each fixes one property."""
    for key in ("oneOf", "anyOf"):
        if key in schema:
            members = [m if "$ref" in m or "title" not in m else _named(schemas, m, m["title"])
                       for m in schema[key]]
            schema = {**schema, key: members}
            discriminator = _discriminator(schemas, members)
            if discriminator:
                schema["discriminator"] = discriminator
    _add_component(schemas, name, schema)
    return {"$ref": COMPONENTS + name}


def _discriminator(schemas: dict, members: list[dict]) -> dict | None:
    """{"propertyName", "mapping"} when every member is a component with one `const` property
    of the same name (pydantic's Literal["shape"])."""
    mapping, names = {}, set()
    for member in members:
        if "$ref" not in member:
            return None
        schema = schemas[member["$ref"].removeprefix(COMPONENTS)]
        fixed = {k: p["const"] for k, p in schema.get("properties", {}).items() if "const" in p}
        if len(fixed) != 1:
            return None
        [(prop, value)] = fixed.items()
        names.add(prop)
        mapping[str(value)] = member["$ref"]
    return {"propertyName": names.pop(), "mapping": mapping} if len(names) == 1 else None


def _body_schema(schemas: dict, key: tuple[str, str, str], schema: dict) -> dict:
    if "$ref" in schema or schema.get("type") == "string":  # a model, or bytes or text
        return schema
    name = NAMES.get(key)
    if isinstance(name, type):
        _add_component(schemas, name.__name__,
                       name.model_json_schema(ref_template="#/$defs/{model}"))
        return {"$ref": COMPONENTS + name.__name__}
    if name is None:
        raise ValueError(f"OpenAPI: the body of {key} is an inline schema; give it a name in "
                         "service/openapi.py (NAMES) or a model in the route")
    return _named(schemas, schema, name)


def name_schemas(document: dict) -> dict:
    """Every request and response body as a named component; raises on one it cannot name."""
    schemas = document.setdefault("components", {}).setdefault("schemas", {})
    for path_item in document["paths"].values():
        for operation in path_item.values():
            op = operation["operationId"]
            body = operation.get("requestBody", {})
            for media, content in body.get("content", {}).items():
                if "schema" in content:
                    content["schema"] = _body_schema(schemas, (op, "request", media),
                                                     content["schema"])
            for status, response in operation.get("responses", {}).items():
                for media, content in response.get("content", {}).items():
                    if "schema" in content:
                        content["schema"] = _body_schema(schemas, (op, status, media),
                                                         content["schema"])
    document["components"]["schemas"] = dict(sorted(schemas.items()))
    return document


def install(app: FastAPI) -> None:
    """`app.openapi` gives the shaped document (built once)."""

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = name_schemas(get_openapi(
                title=app.title, version=app.version, description=app.description,
                routes=app.routes, tags=app.openapi_tags))
        return app.openapi_schema

    app.openapi = openapi

