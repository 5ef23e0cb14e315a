"""The route service on roads (``cabbie serve --network roads``): the road routers of a run
loaded once, answering ``POST /route`` with road routes in the shape users of OSRM's
``/route/v1`` know.

``load_road_service`` builds the road ``Known`` (``known.build_known(..., network="roads")``)
and every router of ``routing.routers.ROUTERS`` but the recorded driver. A request's origin and
destination snap to the nearest road edge (by its shape; the edge whose end the trip starts
at, and the edge it ends on); ``method`` (default: the best deployable method of
RUN/roads/report/results.json by success, then regret; else Dijkstra) and each of ``compare``
plan through ``Router.plan``. Each route comes back with its distance (m), its duration timed
edge by edge on the predicted edge maps (the first edge forecast of ``FORECASTS`` the run has,
else the current map) by ``graph.time_routes``, a GeoJSON LineString along the edges' shapes,
and one step per edge (road name, class, distance, duration, the network's edge id).
Hindsight methods are served for comparison only, flagged.

``GET /network`` is the road network as GeoJSON (each edge's predicted speed against its free
flow for a departure), ``GET /`` the map page that draws it and the routes on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import date, datetime
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse

from cabbie.evaluation.kinds import recommended
from cabbie.graph import time_routes
from cabbie.known import Known, build_known, road_truth
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.roads.network import RoadNetwork, project
from cabbie.routing.labels import label
from cabbie.routing.routers import DRIVER, ROUTERS, Queries, Router, Setting
from cabbie.run import Run, read_json
from cabbie.serve.errors import add_error_handlers
from cabbie.serve.limits import parse
from cabbie.serve.schemas import RouteRequest
from cabbie.serve.service import FORECASTS, FieldError
from cabbie.timezone import zone

STATIC = Path(__file__).resolve().parent / "static"
#: A point farther than this from every road edge is refused (m).
SNAP_M = 500.0


@dataclass(frozen=True)
class RoadService:
    """A run's road routers, ready to answer: read-only after :func:`load_road_service`."""

    run: Run
    known: Known
    routers: dict[str, Router]  # by name (a trained model's, else the method)
    default: str
    predicted_by: str  # the forecast durations are timed on ("current": none)
    predicted: np.ndarray  # [day, slot, E] filled seconds

    @property
    def net(self) -> RoadNetwork:
        assert self.known.roads is not None
        return self.known.roads

    @property
    def tz(self) -> ZoneInfo:
        return zone(self.known.tz)

    def departure(self, when: datetime | None, field: str = "depart") -> tuple[int, float, int]:
        """Return (day, seconds after local midnight, slot) of ``when``; FieldError if it is
        missing (routes for now are the grid service's), not on a day of the run or outside
        its hours."""
        if when is None:
            raise FieldError(field, "give a departure on a day of the run: routes for now "
                                    "are served on the grid only")  # fmt: skip
        local = when.astimezone(self.tz) if when.tzinfo else when.replace(tzinfo=self.tz)
        days = [str(d) for d in self.known.day.astype("datetime64[D]")]
        if local.date().isoformat() not in days:
            raise FieldError(field, f"{local.date()} is not a day of the run ({days[0]} .. "
                                    f"{days[-1]})")  # fmt: skip
        t0 = local.hour * 3600 + local.minute * 60 + local.second
        lo = self.known.first_slot_s
        hi = float(self.known.slot_start[-1]) + self.known.slot_s
        if not lo <= t0 < hi:
            raise FieldError(field, f"{local.time().isoformat('minutes')} is outside the "
                                    f"run's hours")  # fmt: skip
        slot = int((t0 - lo) // self.known.slot_s)
        return days.index(local.date().isoformat()), float(t0), slot

    def snap(self, lon: float, lat: float, field: str) -> int:
        """Return the road edge nearest (lon, lat) by its shape; FieldError past ``SNAP_M``."""
        net = self.net
        lat0 = float(np.mean(net.node_lat))
        x, y = project(net.shape_lon, net.shape_lat, lat0)
        px, py = project(np.array([lon]), np.array([lat]), lat0)
        edge = np.repeat(np.arange(net.n_edges), np.diff(net.offset))
        same = edge[1:] == edge[:-1]
        ax, ay, bx, by = x[:-1][same], y[:-1][same], x[1:][same], y[1:][same]
        dx, dy = bx - ax, by - ay
        t = np.clip(((px - ax) * dx + (py - ay) * dy) / np.maximum(dx * dx + dy * dy, 1e-9), 0, 1)
        d = np.hypot(ax + t * dx - px, ay + t * dy - py)
        i = int(np.argmin(d))
        if d[i] > SNAP_M:
            raise FieldError(field, f"({lon}, {lat}) is {d[i]:.0f} m from the nearest road "
                                    f"(at most {SNAP_M:.0f} m)")  # fmt: skip
        return int(edge[1:][same][i])

    def router(self, name: str | None, field: str = "method") -> Router:
        """Return the router of a method or model name; FieldError naming the known ones."""
        name = name or self.default
        if name in self.routers:
            return self.routers[name]
        for r in self.routers.values():
            if r.method == name:
                return r
        raise FieldError(field, f"unknown method {name!r}: one of {', '.join(self.routers)}")

    def route(self, req: RouteRequest) -> dict[str, Any]:
        """Return the OSRM-like answer to ``req`` (``routes``: the method's, then each of
        ``compare``'s; ``waypoints``: the snapped ends)."""
        day, t0, slot = self.departure(req.depart)
        o = self.snap(req.origin.lon, req.origin.lat, "origin")
        d = self.snap(req.destination.lon, req.destination.lat, "destination")
        if o == d:
            raise FieldError("destination", "origin and destination snap to the same road edge")
        routers = [self.router(req.method)]
        routers += [self.router(c, f"compare[{i}]") for i, c in enumerate(req.compare)]
        q = Queries(np.array([o]), np.array([d]), np.array([day]), np.array([slot]),
                    np.array([t0]))  # fmt: skip
        out = [self.road_route(r, r.plan(q, self.known)[0], q) for r in routers]
        net = self.net
        return {
            "code": "Ok",
            "routes": out,
            "waypoints": [
                {
                    "name": str(net.name[e]),
                    "edge": str(net.edge_id[e]),
                    "location": [float(net.node_lon[net.v[e]]), float(net.node_lat[net.v[e]])],
                }
                for e in (o, d)
            ],
            "timed_on": self.predicted_by,
        }

    def road_route(self, router: Router, path: np.ndarray, q: Queries) -> dict[str, Any]:
        """Return one route: distance, duration, GeoJSON geometry, a step per edge."""
        net, path = self.net, np.asarray(path, dtype=np.int64)
        reached = len(path) > 1 and path[-1] == q.dest[0]
        t = time_routes(self.known.graph, self.predicted, [path], q.day, q.t0,
                        slot_start=self.known.first_slot_s, slot_s=self.known.slot_s)  # fmt: skip
        driven = path[1:]  # the trip starts at the end of its first edge
        secs = t.seconds[0][: len(driven)]
        coords: list[list[float]] = []
        for e in driven:
            a, b = net.offset[e], net.offset[e + 1]
            pts = np.column_stack([net.shape_lon[a:b], net.shape_lat[a:b]]).tolist()
            coords += pts[1:] if coords else pts
        steps = [
            {"name": str(net.name[e]), "class": str(net.road_class[e]), "edge": str(net.edge_id[e]),
             "distance": round(float(net.length[e]), 1), "duration": _round(float(s))}
            for e, s in zip(driven, secs, strict=True)
        ]  # fmt: skip
        return {
            "method": router.method,
            "model": router.name,
            "label": label(router.method),
            "hindsight": router.uses_truth,
            "reached": bool(reached),
            "distance": round(float(net.length[driven].sum()), 1),
            "duration": _round(float(t.eta[0])),
            "geometry": {"type": "LineString", "coordinates": coords},
            "legs": [{"steps": steps}],
        }

    def network(self, day: date | None, slot: int) -> dict[str, Any]:
        """Return the network as GeoJSON, each edge with its predicted speed of (day, slot)."""
        net = self.net
        days = [str(x) for x in self.known.day.astype("datetime64[D]")]
        i = days.index(day.isoformat()) if day is not None and day.isoformat() in days else 0
        s = min(max(slot, 0), self.predicted.shape[1] - 1)
        sec = self.predicted[i, s]
        feats = []
        for e in range(net.n_edges):
            a, b = net.offset[e], net.offset[e + 1]
            feats.append({
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates":
                             np.column_stack([net.shape_lon[a:b], net.shape_lat[a:b]]).tolist()},
                "properties": {"edge": str(net.edge_id[e]), "name": str(net.name[e]),
                               "class": str(net.road_class[e]),
                               "speed_ratio": _round(float(net.free_time[e] / sec[e]), 3)},
            })  # fmt: skip
        return {"type": "FeatureCollection", "features": feats, "day": days[i], "slot": s}

    def methods(self) -> dict[str, Any]:
        """Return the served methods and the default."""
        return {
            "default": self.default,
            "methods": [{"name": n, "method": r.method, "label": label(r.method),
                         "hindsight": r.uses_truth} for n, r in self.routers.items()],
            "days": [str(x) for x in self.known.day.astype("datetime64[D]")],
            "hours": [self.known.first_slot_s,
                      float(self.known.slot_start[-1]) + self.known.slot_s],
            "tz": self.known.tz,
        }  # fmt: skip


def _round(x: float, digits: int = 1) -> float | None:
    return round(x, digits) if math.isfinite(x) else None


def load_road_service(run_dir: Any) -> RoadService:
    """Return the road service of RUN (RunError naming what is missing)."""
    run = run_dir if isinstance(run_dir, Run) else Run(run_dir)
    known = build_known(run, "days", network="roads")
    truth = road_truth(run, EdgeMaps.load(run.etm))  # for the hindsight methods, flagged
    score = truth if truth is not None and np.isfinite(truth).all() else None
    setting = Setting(run=run, known=known, score=score, has_truth=score is not None, recorded=[])
    routers: dict[str, Router] = {}
    for name, factory in ROUTERS.items():
        if name == DRIVER:
            continue
        for r in factory(setting):
            routers[r.name] = r
    default = "dijkstra"
    report = run.road_report_dir / "results.json"
    if report.exists():
        methods = read_json(report, ("methods",), made_by="cabbie evaluate --network roads")
        rows = {m: v for m, v in methods["methods"].items() if any(
            r.method == m for r in routers.values())}  # fmt: skip
        best = recommended({"methods": rows}) if rows else None
        default = best or default
    by = next((f for f in FORECASTS if f in known.forecasts), None)
    pred = known.filled(known.predicted(by)) if by else known.current
    return RoadService(run, known, routers, default, by or "current", pred)


def create_road_app(service: RoadService) -> FastAPI:
    """Return the HTTP app of the road service."""
    app = FastAPI(title="cabbie routes on roads")

    add_error_handlers(app)

    @app.get("/")
    def page() -> FileResponse:
        return FileResponse(STATIC / "roads.html")

    @app.get("/health")
    def health() -> dict[str, Any]:
        return {"status": "ok", "network": "roads", "edges": service.net.n_edges}

    @app.get("/methods")
    def methods() -> dict[str, Any]:
        return service.methods()

    @app.get("/network")
    def network(day: date | None = None, slot: int = 0) -> dict[str, Any]:
        return service.network(day, slot)

    @app.post("/route")
    async def route(request: Request) -> JSONResponse:
        req = await parse(request, RouteRequest)  # the body limits, the one error shape
        return JSONResponse(service.route(req))

    return app
