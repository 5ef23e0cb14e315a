"""The HTTP API (FastAPI) over a loaded :class:`~cabbie.serve.service.Service`, and the map page.

``create_app(service)`` returns the app; ``cabbie serve --run RUN`` runs it with uvicorn.

- ``POST /route``: one trip -> GeoJSON FeatureCollection (the route and each compared one).
- ``POST /routes``: up to ``MAX_BATCH`` trips, planned in one batch by one method.
- ``GET /methods``, ``GET /maps/{date}/{slot}?kind=current|predicted``, ``GET /info`` (what the
  page draws), ``GET /health``; OpenAPI at ``/docs``; the map page at ``/``.

Every error, whatever its status, has one shape ``{"message": "<field>: <what is wrong>",
"code": "<machine-readable>", "detail": [...]}`` (``CODES``): 400 for a body that is not JSON,
422 for a field that fails validation or that the run cannot answer (a point outside its bbox,
a time outside its hours, an unknown method), 404 for a map date or slot the run does not have
and for a path that is no endpoint, 405 for a method an endpoint does not take. ``/docs`` is
Swagger UI from local assets (``serve.docs``).

Where planning runs: ``POST /route`` with methods that plan in compiled code (Dijkstra, the
oracle, MaxEnt IRL: ``Service.plans_inline``) is answered on the event loop itself, because
handing a request of a fraction of a millisecond to a worker thread and back costs about as much
as planning it, and on two cores the pool's threads fight over the GIL (measured in
bench/serve.py). A VIN's torch read-out (milliseconds, GIL released in its kernels) and
``POST /routes`` batches run in the server's thread pool, so they neither block the loop nor each
other; the service is read-only, so they plan in parallel. The compiled planners release the GIL.

What a request may cost is bounded in ``serve.limits``: bodies are read and parsed there (413 too
large, 408 too slow, 415 not JSON; a large one parsed on a worker thread), batches are admitted
by the pairs in flight (503 with Retry-After when the queue is full), and no error message echoes
more than a few dozen characters of what it was sent.
"""

from __future__ import annotations

import socket
from datetime import date
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from cabbie import __version__
from cabbie.errors import CabbieError
from cabbie.serve.docs import add_offline_docs
from cabbie.serve.errors import add_error_handlers
from cabbie.serve.forward import IngestLink, add_forwarded_routes
from cabbie.serve.limits import Admission, parse
from cabbie.serve.live import FixesRequest, LiveService, add_live_routes
from cabbie.serve.now import Now
from cabbie.serve.schemas import (
    ErrorAnswer,
    Kind,
    Methods,
    RouteAnswer,
    RouteRequest,
    RoutesAnswer,
    RoutesRequest,
)
from cabbie.serve.service import Service
from cabbie.serve.table import TableAnswer, TableRequest, table

STATIC = Path(__file__).resolve().parent / "static"
_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorAnswer, "description": "the body is not JSON"},
    408: {"model": ErrorAnswer, "description": "the body was not sent in time"},
    413: {"model": ErrorAnswer, "description": "the body is too large"},
    415: {"model": ErrorAnswer, "description": "the body is not application/json"},
    422: {"model": ErrorAnswer, "description": "a field the run cannot answer (named)"},
}
_BUSY: dict[int | str, dict[str, Any]] = {
    503: {"model": ErrorAnswer, "description": "too many batches in flight: see Retry-After"},
}


def listen(host: str, port: int) -> socket.socket:
    """Return a socket listening on (host, port), for uvicorn to serve on; CabbieError naming
    them if the port is in use or the address is not this machine's."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        family, kind, proto, _, address = infos[0]
        sock = socket.socket(family, kind, proto)
    except (OSError, UnicodeError) as exc:
        raise CabbieError(f"--host {host}: not an address to listen on ({exc})") from None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        why = exc.strerror or type(exc).__name__
        raise CabbieError(f"--port {port}: cannot listen on {host}:{port} ({why})") from None
    return sock


def create_app(
    service: Service,
    live: LiveService | None = None,
    *,
    now: Now | None = None,
    forward: IngestLink | None = None,
) -> FastAPI:
    """Return the FastAPI app answering from ``service`` (models loaded already, once); with
    ``live``, the live endpoints too (``POST /fixes``, ``GET /live``: ``serve.live``). A route
    worker of ``serve --workers`` (``serve.workers``) passes its ``now`` (live from the
    published view) and ``forward``, which sends ``/fixes`` and ``/live`` to the ingest
    process."""
    app = FastAPI(
        title="cabbie routes",
        version=__version__,
        description="Routes planned by the trained routers of one cabbie run, with ETAs on its "
        "predicted maps. The map page is at `/`.",
        docs_url=None,  # serve.docs: Swagger UI from local assets, not a CDN
        redoc_url=None,
    )
    add_offline_docs(app)
    app.state.service = service
    admission = app.state.admission = Admission()
    if now is None:
        now = live.now if live is not None else Now(service)
    answering_now: Now = now
    app.state.now = now

    add_error_handlers(app)

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/health")
    async def health() -> dict[str, Any]:
        """Return ok, the run and how many methods and models are loaded (answered on the event
        loop: no worker thread, so a busy pool never delays it)."""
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
    async def route(request: Request) -> JSONResponse:
        """Plan one trip with ``method`` (default: the report's best) and each of ``compare``;
        return a GeoJSON FeatureCollection with each route's moves and ETA. ``depart``
        omitted: now; a day that is not one of the run's: history for its weekday and slot,
        live maps where the fleet reports (``information`` says which)."""
        req = await parse(request, RouteRequest)
        if service.plans_inline(req):
            return JSONResponse(answering_now.route(req))
        return JSONResponse(await run_in_threadpool(answering_now.route, req))

    @app.post("/routes", response_model=RoutesAnswer, responses=_ERRORS | _BUSY)
    async def routes(request: Request) -> Response:
        """Plan up to 10,000 trips (``MAX_BATCH``) in one batch with one method; return per
        trip its cells, whether it reached the destination and its ETA. Batches beyond the
        pairs the server plans at once wait their turn; 503 with Retry-After when too many do."""
        req = await parse(request, RoutesRequest, items="pairs")
        answering, req = answering_now.batch(req)  # the batch's depart: now if omitted, any date
        batch = await run_in_threadpool(answering.batch, req)
        del req  # its 10,000 parsed pairs: arrays from here on, while it waits and plans
        async with admission.admit(len(batch)):
            body = await run_in_threadpool(answering.routes_json, batch)
            return Response(body, media_type="application/json")

    @app.post("/table", response_model=TableAnswer, responses=_ERRORS)
    async def travel_times(request: Request) -> JSONResponse:
        """Return the travel-time matrix of up to 100 origins x 100 destinations (OSRM's
        ``/table``): per pair the ETA (s) and distance (m) of ``method``'s route at
        ``depart`` (now if omitted), timed as ``/route`` times its routes."""
        req = await parse(request, TableRequest)
        return JSONResponse(await run_in_threadpool(table, answering_now, req))

    bodies: dict[str, type[BaseModel]] = {
        "/route": RouteRequest,
        "/routes": RoutesRequest,
        "/table": TableRequest,
    }
    if live is not None:
        add_live_routes(app, live, _ERRORS)
        bodies["/fixes"] = FixesRequest
    elif forward is not None:
        add_forwarded_routes(app, forward, _ERRORS)
        bodies["/fixes"] = FixesRequest
    _document_bodies(app, bodies)
    return app


def _document_bodies(app: FastAPI, bodies: dict[str, type[BaseModel]]) -> None:
    """Give OpenAPI the request bodies the handlers read themselves (``limits.parse``)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        spec = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        schemas = spec.setdefault("components", {}).setdefault("schemas", {})
        for path, model in bodies.items():
            js = model.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(js.pop("$defs", {}))
            schemas[model.__name__] = js
            ref = {"$ref": f"#/components/schemas/{model.__name__}"}
            spec["paths"][path]["post"]["requestBody"] = {
                "required": True,
                "content": {"application/json": {"schema": ref}},
            }
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]
