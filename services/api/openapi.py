"""The served OpenAPI document, written to api-spec/ so clients can generate code; a test keeps them equal."""

from __future__ import annotations

import json
from pathlib import Path

from fastapi import FastAPI
from pydantic import BaseModel


def add_component_schemas(app: FastAPI, models: list[type[BaseModel]]) -> None:
    """List `models` in the document's components: bodies that a route reads itself (its `openapi_extra` refers
    to them) are otherwise missing, and the reference dangles."""
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schemas = generate().setdefault("components", {}).setdefault("schemas", {})
            for model in models:
                schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
                for name, sub in schema.pop("$defs", {}).items():
                    schemas.setdefault(name, sub)
                schemas.setdefault(model.__name__, schema)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def spec_document(app: FastAPI | None = None) -> dict:
    if app is None:
        from services.api.main import create_app
        from shared.config import Settings

        app = create_app(Settings(api_keys=""))
    return app.openapi()


def render(spec: dict) -> str:
    return json.dumps(spec, indent=2, sort_keys=True) + "\n"


def write_spec(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(spec_document()))
    return path
