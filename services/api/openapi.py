"""The served OpenAPI document, written to api-spec/ so clients can generate code; a test keeps them equal."""

from __future__ import annotations

import json
from pathlib import Path

from fastapi import FastAPI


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
