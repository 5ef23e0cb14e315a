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

import contextlib
import math
import threading
import time
from dataclasses import dataclass, replace
from datetime import date, datetime
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse
from starlette.concurrency import run_in_threadpool

from cabbie.errors import shorten
from cabbie.evaluation.kinds import recommended
from cabbie.forecast.models import Forecaster
from cabbie.forecast.registry import load_forecaster
from cabbie.graph import time_routes
from cabbie.known import Known, build_known, road_truth
from cabbie.live.journal import Journal
from cabbie.live.knowledge import LiveView, day_known, live_current
from cabbie.live.knowledge import with_forecast as forecast_ahead
from cabbie.live.roads import LiveRoads, forecast_edges, road_history
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.roads.network import RoadNetwork, project
from cabbie.routing.labels import label
from cabbie.routing.routers import DRIVER, ROUTERS, Queries, Router, Setting
from cabbie.run import Run, RunError, read_json
from cabbie.serve.errors import add_error_handlers
from cabbie.serve.limits import parse
from cabbie.serve.live import BatchLog, FixesAnswer, check_token, read_fixes
from cabbie.serve.now import REFRESH_S, WEEKDAYS, DayService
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
                                    "need serve --live")  # fmt: skip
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


def create_road_app(service: RoadService, live: LiveRoadService | None = None) -> FastAPI:
    """Return the HTTP app of the road service; with ``live``, ``POST /route`` answers any
    departure (now if omitted) and ``POST /fixes``, ``GET /live`` take the fleet's fixes."""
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
        return JSONResponse(live.route(req) if live is not None else service.route(req))

    if live is not None:
        add_live_road_routes(app, live)
    return app


# --- serve --live --network roads: fleet fixes in, live edge maps, routes for now ----------------


#: A road service for one date that is not a recorded day (or is the live one).
RoadDay = DayService[RoadService]


class LiveRoadService(BatchLog):
    """``cabbie serve --live --network roads``: the live road state (``live.roads.LiveRoads``)
    and its journal (RUN/live/roads/, ``live.journal``), answering routes for any departure.

    A batch is journalled before it is applied and answered after, one at a time, a retried
    batch id applied once (``serve.live.LiveService``'s rules). After a batch the live day's
    road service is made again (at most once per ``now.REFRESH_S`` of wall time, at once when
    the fleet's slot moves on): its one-day road ``Known`` holds the current edge maps by the
    live rule (``knowledge.live_current`` on edges: the last 5 minutes, the slot's live map,
    the previous slot's, history; fading into history over the hour ahead), each edge
    forecaster's prediction made at the slot boundary from the live maps (slots ahead; the
    live rule's elsewhere), and routes are planned by the run's road routers on it, timed on
    the first forecast of ``FORECASTS`` it has. Hindsight methods are refused on such a day.
    A departure on a recorded day that is not the live one is the run's own road service's."""

    def __init__(
        self, road: RoadService, *, token: str | None = None, snapshot_every: int = 500
    ) -> None:
        self.road, self.token, self.snapshot_every = road, token, snapshot_every
        run = road.run
        self.journal = Journal(run.root / "live" / "roads")
        snap = self.journal.read_snapshot()
        grid = road.known.grid
        self.state = LiveRoads.for_run(run, road.net, grid, None if snap is None else snap[0])
        self.answers: dict[str, dict[str, Any]] = {} if snap is None else snap[1]
        self.etm = EdgeMaps.load(run.etm)
        self.models: dict[str, Forecaster] = {}
        self.refused: dict[str, str] = {}  # forecasts whose model cannot be read: not live
        for name in road.known.forecasts:
            try:
                self.models[name] = load_forecaster(run.forecast_dir(name, "roads"))
            except (RunError, OSError, ValueError) as exc:
                self.refused[name] = shorten(str(exc), 200)
        self.lock = threading.Lock()
        self.day_lock = threading.RLock()
        self._days: dict[date, RoadDay] = {}  # replaced whole on each change, never edited
        self._history: dict[int, tuple[np.ndarray, int]] = {}
        self._forecasts: dict[tuple[date, int], dict[str, np.ndarray]] = {}
        self._clock: tuple[float, float] | None = None
        self.live_days: frozenset[date] = frozenset()
        self._resume()
        self.refresh()

    # --- fixes in (``BatchLog.post``) -----------------------------------------------------------

    def _after_batch(self) -> None:
        self.refresh()

    def report(self) -> dict[str, Any]:
        """Return ``GET /live``: the counts (the matching's under ``roads``), lag, coverage of
        the edges in the current slot and the last 5 minutes."""
        with self.lock:
            st = self.state
            summary = st.summary()
            now, clock = self.now()
            wm = st.watermark
            out: dict[str, Any] = {
                **summary,
                "network": "roads",
                "now": now.isoformat(),
                "clock": clock,
                "watermark": None
                if not np.isfinite(wm)
                else datetime.fromtimestamp(wm, ZoneInfo("UTC")).isoformat(),
                "lag": {
                    "since_last_batch_s": None
                    if self.last_batch_wall is None
                    else round(time.time() - self.last_batch_wall, 3),
                    "last_batch_applied_ms": self.last_applied_ms,
                    "pending_fixes": summary["pending"],
                },
                "coverage": None,
            }
            day = now.date()
            if day in self.live_days:
                _, counts = st.day_maps(np.datetime64(day, "D"))
                _, recent = st.recent_map()
                slot = self._slot(now)
                n = st.n_edges
                out["coverage"] = {
                    "day": str(day),
                    "slot": slot,
                    "this_slot": round(float((counts[slot] > 0).sum()) / n, 4),
                    "last_5_min": round(float((recent > 0).sum()) / n, 4),
                    "per_slot": [round(float(x) / n, 4) for x in (counts > 0).sum(axis=1)],
                }
            return out

    # --- routes for now ------------------------------------------------------------------------

    def now(self) -> tuple[datetime, str]:
        """Return (now, which clock): the fleet's (the newest fix, advanced by the wall time
        since it was seen) once fixes arrive, else the wall's."""
        wall, tz = time.time(), self.road.tz
        if np.isfinite(self.state.watermark):
            w = float(self.state.watermark)
            if self._clock is None or self._clock[0] != w:
                self._clock = (w, wall)
            return datetime.fromtimestamp(w + wall - self._clock[1], tz), "fleet (newest fix)"
        return datetime.fromtimestamp(wall, tz), "wall clock"

    def route(self, req: RouteRequest) -> dict[str, Any]:
        """Return ``POST /route`` at ``req.depart`` (now if omitted; any date), saying what it
        used (``information``)."""
        if req.depart is None:
            when, clock = self.now()
        else:
            when, clock = req.depart, "given"
        try:
            local = when.astimezone(self.road.tz) if when.tzinfo else when.replace(
                tzinfo=self.road.tz)  # fmt: skip
        except OverflowError:
            raise FieldError("depart", f"{when.isoformat()} is no time here") from None
        day = local.date()
        days = {d.astype(object) for d in self.road.known.day.astype("datetime64[D]")}
        if day in days and day not in self.live_days:
            answer = self.road.route(req.model_copy(update={"depart": local}))
            answer["information"] = {"day": "recorded", "clock": clock,
                                     "timed_on": self.road.predicted_by}  # fmt: skip
            return {**answer, "depart": local.isoformat()}
        ds = self.day_service(day, local)
        for i, name in enumerate((req.method, *req.compare)):
            if (
                name is not None
                and name not in ds.service.routers
                and any(
                    name in (r.name, r.method) for r in self.road.routers.values() if r.uses_truth
                )
            ):
                field = "method" if i == 0 else f"compare[{i - 1}]"
                raise FieldError(field, f"{name} reads the recorded truth: only the run's own days")
        answer = ds.service.route(req.model_copy(update={"depart": local}))
        answer["information"] = {**ds.information, "clock": clock}
        return {**answer, "depart": local.isoformat()}

    def _slot(self, local: datetime) -> int:
        k = self.road.known
        s = local.hour * 3600 + local.minute * 60 + local.second
        return int(np.clip((s - k.first_slot_s) // k.slot_s, 0, len(k.slot_start) - 1))

    def day_service(self, day: date, local: datetime) -> RoadDay:
        """Return the road service of ``day``: the live day's snapshot (made after a batch;
        again here only when it was made for a time more than ``REFRESH_S`` from the route's,
        or for another slot), or one made once on history for any other date."""
        old = self._days.get(day)
        live = day in self.live_days
        if old is not None:
            if not live:
                return old
            near = abs(local.timestamp() - old.at) <= REFRESH_S
            if near and old.information["slot"] == self._slot(local):
                return old
        # The live state's maps are read under its lock (reading them matches the open trips).
        with self.lock if live else contextlib.nullcontext(), self.day_lock:
            made = self._make(day, local if live else None)
            self._days = {**self._days, day: made}
            return made

    def refresh(self) -> None:
        """Make the live day's road service again after a batch (at most once per
        ``REFRESH_S`` while batches come, at once when the fleet's slot moved on)."""
        st = self.state
        if not np.isfinite(st.watermark):
            return
        self.live_days = frozenset(d.astype(object) for d in st.days())
        local = datetime.fromtimestamp(float(st.watermark), self.road.tz)
        day = local.date()
        old = self._days.get(day)
        if old is not None and old.version == st.batches:
            return
        if (
            old is not None
            and time.time() - old.made < REFRESH_S
            and old.information["slot"] == self._slot(local)
        ):
            return
        with self.day_lock:
            made = self._make(day, local)
            self._days = {**self._days, day: made}

    def history(self, weekday: int) -> tuple[np.ndarray, int]:
        """Return the history of a weekday (made once): ``live.roads.road_history``."""
        if weekday not in self._history:
            k = self.road.known
            assert k.roads is not None
            self._history[weekday] = road_history(self.etm, k.fit_days, k.roads.free_time,
                                                  weekday)  # fmt: skip
        return self._history[weekday]

    def forecasts(self, day: date, now_slot: int, slot_maps: np.ndarray) -> dict[str, np.ndarray]:
        """Return each edge forecaster's prediction of ``day`` made at slot ``now_slot`` (once
        per slot: at the slot boundary, from the live maps of the slots before it)."""
        key = (day, now_slot)
        with self.day_lock:
            if key not in self._forecasts:
                self._forecasts = {k: v for k, v in self._forecasts.items() if k[0] == day}
                self._forecasts[key] = {
                    name: forecast_edges(model, self.etm.etm, slot_maps, now_slot - 1)
                    for name, model in self.models.items()
                }
            return self._forecasts[key]

    def _make(self, day: date, local: datetime | None) -> RoadDay:
        base, k = self.road, self.road.known
        hist, n_days = self.history(day.weekday())
        info: dict[str, Any] = {
            "day": "history",
            "history": {"weekday": WEEKDAYS[day.weekday()], "run_days": n_days},
            "live": None,
            "forecast": None,
            "slot": None,
        }
        current = hist
        forecasts = {name: hist for name in k.forecasts}
        if local is not None:
            st = self.state
            now_s = local.hour * 3600 + local.minute * 60 + local.second + local.microsecond / 1e6
            slot_maps, slot_counts = st.day_maps(np.datetime64(day, "D"))
            recent, recent_counts = st.recent_map(min(local.timestamp(), float(st.watermark)))
            view = LiveView(now_s, slot_maps, slot_counts, recent, recent_counts)
            current, now_slot = live_current(view, hist, k.slot_start, k.slot_s)
            n = max(st.n_edges, 1)
            info.update(
                day="live",
                slot=now_slot,
                maps_at=local.isoformat(),  # the time the live maps are read at
                live={
                    "traversals_this_slot": int(slot_counts[now_slot].sum()),
                    "traversals_last_5_min": int(recent_counts.sum()),
                    "coverage_this_slot": round(float((slot_counts[now_slot] > 0).sum()) / n, 4),
                    "coverage_last_5_min": round(float((recent_counts > 0).sum()) / n, 4),
                    "slots_with_live_data": int((slot_counts.sum(axis=1) > 0).sum()),
                },
            )
            preds = self.forecasts(day, now_slot, slot_maps)
            forecasts = {
                name: forecast_ahead(current, preds[name], now_slot) if name in preds else current
                for name in k.forecasts
            }
            if preds:
                info["forecast"] = {"models": sorted(preds), "made_at_slot": now_slot}
        known = day_known(k, np.datetime64(day, "D"), current, forecasts)
        by = next((f for f in FORECASTS if f in known.forecasts), None)
        predicted = known.filled(known.predicted(by)) if by else known.current
        fair = {n: r for n, r in base.routers.items() if not r.uses_truth}
        default = base.default if base.default in fair else "dijkstra"
        service = replace(base, known=known, routers=fair, default=default,
                          predicted_by=by or "current", predicted=predicted)  # fmt: skip
        info["timed_on"] = service.predicted_by
        at = local.timestamp() if local is not None else 0.0
        return RoadDay(service, info, time.time(), self.state.batches, at)


def add_live_road_routes(app: FastAPI, live: LiveRoadService) -> None:
    """Add ``POST /fixes`` and ``GET /live`` (the grid's ``serve.live`` endpoints' shapes)."""

    @app.post("/fixes", response_model=FixesAnswer)
    async def fixes(request: Request) -> dict[str, Any]:
        """Apply a batch of fleet fixes (JSON ``{"batch_id", "fixes": [...]}``, or Arrow IPC /
        Parquet with a ``Batch-Id`` header); a retried batch id is applied once."""
        check_token(request, live.token)
        batch_id, batch = await read_fixes(request)
        return await run_in_threadpool(live.post, batch_id, batch)

    @app.get("/live")
    def live_report() -> dict[str, Any]:
        """Return the live state: fixes, trips matched, traversals; clock, lag, coverage."""
        return live.report()
