"""The HTTP API (FastAPI) over a loaded :class:`~cabbie.serve.service.Service`, and the map page.

``create_app(service)`` returns the app; ``cabbie serve --run RUN`` runs it with uvicorn.

- ``POST /route``: one trip -> GeoJSON FeatureCollection (the route and each compared one).
- ``POST /routes``: up to ``MAX_BATCH`` trips, planned in one batch by one method.
- ``GET /methods``, ``GET /maps/{date}/{slot}?kind=current|predicted``, ``GET /info`` (what the
  page draws), ``GET /health``; OpenAPI at ``/docs``; the map page at ``/``.

Every bad request gets a 4xx JSON body ``{"message": "<field>: <what is wrong>", "detail":
[...]}``: 400 for a body that is not JSON, 422 for a field that fails validation or that the run
cannot answer (a point outside its bbox, a time outside its days and hours, an unknown method),
404 for a map date or slot the run does not have.

Where planning runs: ``POST /route`` with methods that plan in compiled code (Dijkstra, the
oracle, MaxEnt IRL: ``Service.plans_inline``) is answered on the event loop itself, because
handing a request of a fraction of a millisecond to a worker thread and back costs about as much
as planning it, and on two cores the pool's threads fight over the GIL (measured in
bench/serve.py). A VIN's torch read-out (milliseconds, GIL released in its kernels) and
``POST /routes`` batches run in the server's thread pool, so they neither block the loop nor each
other; the service is read-only, so they plan in parallel.
"""

from __future__ import annotations

from datetime import date
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from cabbie import __version__
from cabbie.serve.schemas import (
    ErrorAnswer,
    Kind,
    Methods,
    RouteAnswer,
    RouteRequest,
    RoutesAnswer,
    RoutesRequest,
)
from cabbie.serve.service import FieldError, Service

STATIC = Path(__file__).resolve().parent / "static"
_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorAnswer, "description": "the body is not JSON"},
    422: {"model": ErrorAnswer, "description": "a field the run cannot answer (named)"},
}


def field_name(loc: tuple[Any, ...] | list[Any]) -> str:
    """Return a validation error's place as a field path: ``("body", "pairs", 3, "origin",
    "lon")`` -> ``pairs[3].origin.lon`` (``body`` alone for the whole body)."""
    parts = list(loc)
    if len(parts) > 1 and parts[0] in ("body", "query", "path"):
        parts = parts[1:]
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "body"


def _invalid(exc: RequestValidationError) -> JSONResponse:
    """Return the 4xx of a request that failed validation, its fields named."""
    errors = exc.errors()
    malformed = any(e.get("type") == "json_invalid" for e in errors)
    lines = []
    for e in errors[:5]:
        where = field_name(e.get("loc", ()))
        if e.get("type") == "json_invalid":
            why = (e.get("ctx") or {}).get("error", "invalid JSON")
            lines.append(f"body: malformed JSON ({why})")
        else:
            lines.append(f"{where}: {e.get('msg', 'invalid')}")
    detail = [
        {k: v for k, v in e.items() if k in ("loc", "msg", "type")}
        | {"field": field_name(e["loc"])}
        for e in errors
    ]
    return JSONResponse(
        {"message": "; ".join(lines), "detail": jsonable_encoder(detail)},
        status_code=400 if malformed else 422,
    )


def create_app(service: Service) -> FastAPI:
    """Return the FastAPI app answering from ``service`` (models loaded already, once)."""
    app = FastAPI(
        title="cabbie routes",
        version=__version__,
        description="Routes planned by the trained routers of one cabbie run, with ETAs on its "
        "predicted maps. The map page is at `/`.",
    )
    app.state.service = service

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _invalid(exc)

    @app.exception_handler(FieldError)
    async def field_error(request: Request, exc: FieldError) -> JSONResponse:
        detail = [{"field": exc.field, "msg": exc.reason}]
        return JSONResponse({"message": str(exc), "detail": detail}, status_code=exc.status)

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/health")
    def health() -> dict[str, Any]:
        """Return ok, the run and how many methods and models are loaded."""
        return {
            "status": "ok",
            "run": str(service.run.root),
            "methods": len(service.methods),
            "models": len(service.routers),
            "default": service.default,
        }

    @app.get("/info")
    def info() -> dict[str, Any]:
        """Return the grid, days, slots, methods, road layer: what the map page draws."""
        return service.info()

    @app.get("/methods", response_model=Methods)
    def methods() -> dict[str, Any]:
        """Return the methods served (with their report lines) and the default one."""
        return {
            "default": service.default,
            "reason": service.reason,
            "methods": service.method_list(),
        }

    @app.get("/maps/{day}/{slot}", responses={404: {"model": ErrorAnswer}, **_ERRORS})
    def traffic(day: date, slot: int, kind: Kind = "predicted") -> JSONResponse:
        """Return the current or predicted map of (day, slot): per cell the 8 traverse times
        (N, NE, E, SE, S, SW, W, NW; null: no such move) and their mean, as GeoJSON."""
        return JSONResponse(service.traffic(day, slot, kind))

    @app.post("/route", response_model=RouteAnswer, responses=_ERRORS)
    async def route(req: RouteRequest) -> JSONResponse:
        """Plan one trip with ``method`` (default: the report's best) and each of ``compare``;
        return a GeoJSON FeatureCollection with each route's moves and ETA."""
        if service.plans_inline(req):
            return JSONResponse(service.route(req))
        return JSONResponse(await run_in_threadpool(service.route, req))

    @app.post("/routes", response_model=RoutesAnswer, responses=_ERRORS)
    def routes(req: RoutesRequest) -> JSONResponse:
        """Plan up to 10,000 trips (``MAX_BATCH``) in one batch with one method; return per
        trip its cells, whether it reached the destination and its ETA."""
        return JSONResponse(service.routes(req))

    return app
