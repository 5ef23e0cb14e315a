"""``/docs`` that works offline: Swagger UI served from the pinned ``swagger-ui-py`` package's
own copy of its assets (JavaScript, CSS), never from a CDN, so the page renders on a machine
without internet (FastAPI's default page loads them from jsDelivr and is blank there)."""

from __future__ import annotations

from pathlib import Path

import swagger_ui
from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

#: Swagger UI's assets, as the package ships them (Swagger UI 5: OpenAPI 3.1, FastAPI's).
ASSETS = Path(swagger_ui.__file__).resolve().parent / "static"


def add_offline_docs(app: FastAPI, path: str = "/docs") -> None:
    """Serve Swagger UI at ``path`` with its assets under ``/docs-assets`` (the app must be
    made with ``docs_url=None``)."""
    app.mount("/docs-assets", StaticFiles(directory=ASSETS), name="docs-assets")

    @app.get(path, include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - docs",
            swagger_js_url="/docs-assets/swagger-ui-bundle.js",
            swagger_css_url="/docs-assets/swagger-ui.css",
            swagger_favicon_url="/docs-assets/favicon-32x32.png",
        )


__all__ = ["ASSETS", "add_offline_docs"]
