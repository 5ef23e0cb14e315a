"""The route service: a trained run loaded once, then asked for routes, maps and what it knows.

``load_service`` builds, once, what is known at departure (``known.build_known``: the filled
current maps, the forecasts, the allowed moves, the fitting days) and the routers of every
factory of ``routing.routers.ROUTERS`` but the recorded driver (who has no route for a new
trip). Planning is the routers' own: ``Router.plan(queries, known)`` on a ``Queries`` batch
(numba Dijkstra, the VINs' vectorised read-out), one call per request or per batch. A route's
ETA is timed here, on the predicted maps (the run's forecast, ``FORECASTS`` order; the current
maps where it has none) by ``graph.time_routes``, the rule the evaluation times routes with.
The service holds no mutable state after loading, so requests may plan in parallel threads;
torch's threads are bounded when it loads.

Methods that plan with hindsight (every router that declares ``uses_truth``: the oracle, the
true-map Dijkstras, the information ceilings) are served for comparison, flagged, and never the
default. The default is the best other method of the run's report (RUN/report/results.json):
the highest success rate, then the lowest mean regret.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import date, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import torch

from cabbie.errors import CabbieError, shorten
from cabbie.evaluation.kinds import recommended
from cabbie.evaluation.scoring import reaches
from cabbie.graph import Timing, time_routes
from cabbie.grid import DIRECTION_NAMES, Grid
from cabbie.known import Known, build_known
from cabbie.maps import TrafficMaps
from cabbie.routing.labels import label
from cabbie.routing.routers import (
    COMPILED,
    DRIVER,
    ROUTERS,
    Queries,
    Router,
    Setting,
    scoring_maps,
    truth_maps,
)
from cabbie.run import Run, RunError, damaged, read_json, read_npz
from cabbie.serve.limits import encode_json
from cabbie.serve.schemas import Pair, RouteRequest, RoutesRequest
from cabbie.simulate.files import CityRun
from cabbie.timezone import zone
from cabbie.vin.train import trained_split

#: The most pairs of a batch planned in one ``Router.plan`` call: a batch is planned in chunks, so
#: its memory (a VIN's read-out holds value maps per trip) is bounded whatever its size.
PLAN_CHUNK = 1000
#: The forecast the ETA is timed on: the first of these the run has.
FORECASTS = ("lstm", "convlstm", "gp", "ha", "yesterday", "last")


class FieldError(CabbieError):
    """A request the run cannot answer; ``field`` names the part of the request at fault."""

    def __init__(self, field: str, reason: str, *, status: int = 422) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason
        self.status = status


@dataclass(frozen=True)
class Departure:
    """A departure on the run's axes: day position, seconds after local midnight, slot."""

    day: int
    t0: float
    slot: int
    local: datetime


@dataclass(frozen=True)
class Batch:
    """A ``POST /routes`` request read into arrays: its router, its queries, whether the
    answer adds each route's positions."""

    router: Router
    queries: Queries
    geometry: bool

    def __len__(self) -> int:
        return len(self.queries)


@dataclass(frozen=True)
class Method:
    """A served method: its routers' names (seeds), its report line, hindsight or not."""

    method: str
    label: str
    models: tuple[str, ...]
    hindsight: bool
    success: float | None
    regret: float | None


def plan_chunked(
    router: Router, q: Queries, known: Known, chunk: int = PLAN_CHUNK
) -> list[np.ndarray]:
    """Return ``router.plan(q, known)``, planned ``chunk`` queries at a time (each query is
    planned on its own, so the routes are the same)."""
    paths: list[np.ndarray] = []
    for a in range(0, len(q), chunk):
        part = slice(a, a + chunk)
        paths += router.plan(
            Queries(q.origin[part], q.dest[part], q.day[part], q.slot[part], q.t0[part]), known
        )
    return paths


def _pair_end(i: int) -> str:
    """Return the field of a batch's ``i``-th point (origins and destinations interleaved)."""
    return f"pairs[{i // 2}].{('origin', 'destination')[i % 2]}"


def _number(x: float, digits: int = 1) -> float | None:
    """Return ``x`` rounded for JSON, None where it is not finite (JSON has no inf or NaN)."""
    return round(float(x), digits) if math.isfinite(x) else None


def route_metres(grid: Grid, path: np.ndarray) -> float:
    """Return the length of a route through its cells' centres in metres (the grid's cell
    size at its mid latitude): the distance given beside every ETA."""
    if len(path) < 2:
        return 0.0
    h, w = grid.cell_size_m
    r, c = grid.cell(np.asarray(path))
    return float(np.hypot(np.diff(r) * h, np.diff(c) * w).sum())


def _clock(seconds: float) -> str:
    """Return seconds after midnight as HH:MM."""
    return f"{int(seconds // 3600):02d}:{int(seconds % 3600 // 60):02d}"


@dataclass(frozen=True)
class Service:
    """A trained run, ready to answer: built by :func:`load_service`, read-only afterwards."""

    run: Run
    maps: TrafficMaps  # the run's GPS maps: its grid, days, slots and time zone
    known: Known  # what a trip knows at departure: every router is handed it
    predicted: np.ndarray  # [day, slot, 8, R, C] filled predicted maps (the ETA's)
    eta_maps: str  # which maps ``predicted`` is
    routers: dict[str, Router]  # by model name
    methods: dict[str, Method]  # by method, in registry order
    default: str
    reason: str  # why ``default`` is the default
    usable: np.ndarray  # [R, C] cells with an allowed move (a driver went there)
    roads: dict[str, list[list[bool]]] | None  # the built-in city's layout, where the run has it
    tz: ZoneInfo
    day_index: dict[date, int]  # a local date -> its position on the maps' day axis
    inline: frozenset[str]  # model names whose plan is compiled code of well under 1 ms
    centres: tuple[tuple[float, float], ...]  # per node its centre (lon, lat), rounded to 1e-6
    cells: tuple[tuple[int, int], ...]  # per node its (row, col)

    @property
    def grid(self) -> Grid:
        """Return the run's grid."""
        return self.maps.grid

    # --- checks: each names the request's field at fault -------------------------------------

    def departure(self, when: datetime, field: str = "depart") -> Departure:
        """Return ``when`` (aware, or naive in the run's zone) on the run's axes; FieldError if
        it is not on one of the run's days or not within its hours."""
        try:
            local = when.astimezone(self.tz) if when.tzinfo else when.replace(tzinfo=self.tz)
        except OverflowError:  # e.g. 9999-12-31T23:59:59Z is in year 10000 in the run's zone
            raise FieldError(field, f"{when.isoformat()} is no time in {self.maps.tz}") from None
        day = self.day_index.get(local.date())
        if day is None:
            first, last = self.maps.day[0], self.maps.day[-1]
            raise FieldError(
                field, f"{local.date()} is not a day of the run (its days: {first} .. {last})"
            )
        t0 = local.hour * 3600 + local.minute * 60 + local.second + local.microsecond / 1e6
        lo = float(self.maps.slot_start[0])
        hi = float(self.maps.slot_start[-1]) + self.maps.slot_s
        if not lo <= t0 < hi:
            raise FieldError(
                field,
                f"{local.time().isoformat('minutes')} ({self.maps.tz}) is outside the run's "
                f"hours {_clock(lo)}-{_clock(hi)}",
            )
        return Departure(day, t0, int(self.maps.slot_of(t0)), local)

    def nodes(self, lon: np.ndarray, lat: np.ndarray, field: Callable[[int], str]) -> np.ndarray:
        """Return the node of each point; FieldError naming ``field(i)`` (+ ``.lon`` or
        ``.lat``) for the first point outside the bbox or in a cell no driver went to (a
        function: a batch's 20,000 names are not made for the one an error needs)."""
        g = self.grid
        lon, lat = np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)
        bad_lon = (lon < g.min_lon) | (lon > g.max_lon)
        bad_lat = (lat < g.min_lat) | (lat > g.max_lat)
        bad = np.flatnonzero(bad_lon | bad_lat)
        if len(bad):
            i = int(bad[0])
            axis, value, lo, hi = (
                ("lon", lon[i], g.min_lon, g.max_lon)
                if bad_lon[i]
                else ("lat", lat[i], g.min_lat, g.max_lat)
            )
            raise FieldError(
                f"{field(i)}.{axis}", f"{value:g} is outside the run's bbox ({lo:g} .. {hi:g})"
            )
        r, c = g.cell_of(lon, lat)
        off = np.flatnonzero(~self.usable[r, c])
        if len(off):
            i = int(off[0])
            raise FieldError(
                field(i), f"cell (row {r[i]}, col {c[i]}) is never driven in this run: no route"
            )
        return g.node(r, c)

    def router(self, name: str | None, field: str = "method") -> Router:
        """Return the router of a method (its first model) or of a model's name; the default
        method's when ``name`` is None; FieldError if there is none."""
        name = self.default if name is None else name
        if name in self.methods:
            return self.routers[self.methods[name].models[0]]
        if name in self.routers:
            return self.routers[name]
        raise FieldError(
            field, f"unknown method {shorten(name)!r}; choose one of {', '.join(self.methods)}"
        )

    def plans_inline(self, req: RouteRequest) -> bool:
        """Return whether every method ``req`` asks for plans in compiled code (Dijkstra, the
        oracle, MaxEnt IRL: a fraction of a millisecond, GIL held), so that the server may
        answer on its event loop instead of handing the request to a worker thread; False
        when one is a torch model (a VIN: milliseconds, GIL released in its kernels). An
        unknown name counts as inline: it fails at once, with its field named."""
        for name in (req.method, *req.compare):
            try:
                if self.router(name).name not in self.inline:
                    return False
            except FieldError:
                pass
        return True

    # --- answers ----------------------------------------------------------------------------

    def route(self, req: RouteRequest) -> dict[str, Any]:
        """Return the GeoJSON FeatureCollection answering ``POST /route``: the asked method's
        route, then each compared method's, with ETA and moves on the predicted maps."""
        if req.depart is None:  # serve.now.Now gives every request its time
            raise FieldError("depart", "missing")
        dep = self.departure(req.depart)
        ends = [req.origin, req.destination]
        o, d = self.nodes(
            np.array([p.lon for p in ends]),
            np.array([p.lat for p in ends]),
            ("origin", "destination").__getitem__,
        )
        if o == d:
            raise FieldError("destination", "in the same cell as the origin: nothing to route")
        asked = [(self.router(req.method), "route")]
        asked += [(self.router(m, f"compare[{i}]"), "compare") for i, m in enumerate(req.compare)]
        q = Queries(
            np.array([o]),
            np.array([d]),
            np.array([dep.day]),
            np.array([dep.slot]),
            np.array([dep.t0]),
        )
        features = [self._feature(r, role, r.plan(q, self.known)[0], q, dep) for r, role in asked]
        return {
            "type": "FeatureCollection",
            "features": features,
            "depart": dep.local.isoformat(),
            "day": str(self.maps.day[dep.day]),
            "slot": dep.slot,
            "eta_maps": self.eta_maps,
            "models": {r.method: r.name for r, _ in asked},
            "origin": self._end(req.origin.lon, req.origin.lat, int(o)),
            "destination": self._end(req.destination.lon, req.destination.lat, int(d)),
        }

    def batch(self, req: RoutesRequest) -> Batch:
        """Return ``POST /routes``' request checked and read into arrays (FieldError naming the
        first field the run cannot answer); the parsed pairs are no longer needed after it."""
        router = self.router(req.method)
        return Batch(router, self._batch_queries(req.pairs, req.depart), req.geometry)

    def routes(self, req: RoutesRequest | Batch) -> dict[str, Any]:
        """Return the answer of ``POST /routes``: the pairs planned in ``Router.plan`` calls of
        ``PLAN_CHUNK`` pairs, with their cells, arrival flags and ETAs on the predicted maps."""
        head, routes = self._planned(req if isinstance(req, Batch) else self.batch(req))
        return {**head, "routes": list(routes)}

    def routes_json(self, batch: Batch) -> bytes:
        """Return the answer of ``routes`` as JSON, the same bytes JSONResponse sends, its
        routes made and encoded ``ENCODE_CHUNK`` at a time (``limits.encode_json``): a batch
        never holds 10,000 answers' objects for the collector to walk, nor the GIL for long."""
        head, routes = self._planned(batch)
        return encode_json(head, "routes", routes)

    def _planned(self, b: Batch) -> tuple[dict[str, Any], Iterator[dict[str, Any]]]:
        """Return (the answer without its routes, the routes made one by one, lazily)."""
        q = b.queries
        paths = plan_chunked(b.router, q, self.known)
        ok = reaches(paths, q.dest, self.grid.step_cap)
        eta = self.timing(paths, q).eta
        head = {
            "method": b.router.method,
            "model": b.router.name,
            "eta_maps": self.eta_maps,
            "cols": self.grid.cols,
            "count": len(paths),
        }
        return head, self._route_items(paths, ok.tolist(), eta.tolist(), b.geometry)

    def _route_items(
        self, paths: list[np.ndarray], ok: list[bool], eta: list[float], geometry: bool
    ) -> Iterator[dict[str, Any]]:
        for p, reached, e in zip(paths, ok, eta, strict=True):
            cells = p.tolist()
            r: dict[str, Any] = {
                "cells": cells,
                "reached": reached,
                "eta_s": _number(e) if reached else None,
                "distance_m": _number(route_metres(self.grid, p), 0) if reached else None,
            }
            if geometry:
                r["coordinates"] = [list(self.centres[v]) for v in cells]
            yield r

    def traffic(self, day: date, slot: int, kind: str) -> dict[str, Any]:
        """Return ``GET /maps/{date}/{slot}``: per cell its 8 traverse times (N .. NW, null: no
        such move) and their mean, on the current or the predicted map, as GeoJSON polygons."""
        i = self.day_index.get(day)
        if i is None:
            raise FieldError(
                "date",
                f"{day} is not a day of the run ({self.maps.day[0]} .. {self.maps.day[-1]})",
                status=404,
            )
        n_slots = len(self.maps.slot_start)
        if not 0 <= slot < n_slots:
            raise FieldError(
                "slot", f"{slot} is not a slot of the run (0 .. {n_slots - 1})", status=404
            )
        tt = (self.predicted if kind == "predicted" else self.known.current)[i, slot]  # [8, R, C]
        g = self.grid
        dlat, dlon = (g.max_lat - g.min_lat) / g.rows, (g.max_lon - g.min_lon) / g.cols
        finite = np.isfinite(tt)
        with np.errstate(invalid="ignore"):
            mean = np.where(finite, tt, 0).sum(axis=0) / np.maximum(finite.sum(axis=0), 1)
        features = []
        for r in range(g.rows):
            north = g.max_lat - r * dlat
            for c in range(g.cols):
                west = g.min_lon + c * dlon
                ring = [
                    [round(west, 6), round(north, 6)],
                    [round(west + dlon, 6), round(north, 6)],
                    [round(west + dlon, 6), round(north - dlat, 6)],
                    [round(west, 6), round(north - dlat, 6)],
                    [round(west, 6), round(north, 6)],
                ]
                secs = [_number(x) for x in tt[:, r, c].tolist()]
                features.append(
                    {
                        "type": "Feature",
                        "geometry": {"type": "Polygon", "coordinates": [ring]},
                        "properties": {
                            "row": r,
                            "col": c,
                            "seconds": secs,
                            "mean_s": _number(mean[r, c]) if finite[:, r, c].any() else None,
                        },
                    }
                )
        return {
            "type": "FeatureCollection",
            "features": features,
            "kind": kind,
            "date": str(day),
            "slot": slot,
            "start": _clock(float(self.maps.slot_start[slot])),
            "maps": self.eta_maps if kind == "predicted" else "current map (last complete slot)",
            "directions": list(DIRECTION_NAMES),
        }

    def method_list(self) -> list[dict[str, Any]]:
        """Return ``GET /methods``' entries, in the registry's order."""
        return [
            {
                "method": m.method,
                "label": m.label,
                "models": list(m.models),
                "hindsight": m.hindsight,
                "default": m.method == self.default,
                "success": m.success,
                "regret": m.regret,
            }
            for m in self.methods.values()
        ]

    def info(self) -> dict[str, Any]:
        """Return ``GET /info``: what the map page draws (grid, days, slots, methods, roads)."""
        split = self.run.split_path
        test: list[str] = []
        if split.exists():
            test = [str(self.maps.day[i]) for i in self.run.split(len(self.maps.day)).test]
        return {
            "run": str(self.run.root),
            "grid": self.grid.to_dict(),
            "cell_size_m": list(self.grid.cell_size_m),
            "tz": self.maps.tz,
            "days": [str(d) for d in self.maps.day],
            "test_days": test,
            "slot_s": self.maps.slot_s,
            "slots": [_clock(float(s)) for s in self.maps.slot_start],
            "default": self.default,
            "methods": self.method_list(),
            "eta_maps": self.eta_maps,
            "usable": self.usable.tolist(),
            "roads": self.roads,
        }

    # --- helpers ----------------------------------------------------------------------------

    def timing(self, paths: list[np.ndarray], q: Queries) -> Timing:
        """Return the routes timed on the predicted maps (the evaluation's rule)."""
        return time_routes(
            self.known.graph,
            self.predicted,
            paths,
            q.day,
            q.t0,
            slot_start=float(self.maps.slot_start[0]),
            slot_s=float(self.maps.slot_s),
        )

    def _batch_queries(self, pairs: list[Pair], depart: datetime | None) -> Queries:
        n = len(pairs)
        day, slot, t0 = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n)
        cache: dict[datetime, Departure] = {}
        for i, p in enumerate(pairs):
            when = p.depart or depart
            if when is None:
                raise FieldError(f"pairs[{i}].depart", "missing, and the batch has no depart")
            if when not in cache:
                cache[when] = self.departure(when, f"pairs[{i}].depart" if p.depart else "depart")
            dep = cache[when]
            day[i], slot[i], t0[i] = dep.day, dep.slot, dep.t0
        lon = np.array([[p.origin.lon, p.destination.lon] for p in pairs]).ravel()
        lat = np.array([[p.origin.lat, p.destination.lat] for p in pairs]).ravel()
        nodes = self.nodes(lon, lat, _pair_end).reshape(n, 2)
        same = np.flatnonzero(nodes[:, 0] == nodes[:, 1])
        if len(same):
            raise FieldError(
                f"pairs[{int(same[0])}].destination",
                "in the same cell as the origin: nothing to route",
            )
        return Queries(nodes[:, 0], nodes[:, 1], day, slot, t0)

    def _feature(
        self, router: Router, role: str, path: np.ndarray, q: Queries, dep: Departure
    ) -> dict[str, Any]:
        reached = bool(reaches([path], q.dest, self.grid.step_cap)[0])
        t = self.timing([path], q)
        nodes = path.tolist()
        n = len(nodes) - 1
        moves = [
            {
                "cell": list(self.cells[v]),
                "direction": DIRECTION_NAMES[d],
                "slot": s,
                "seconds": _number(w),
            }
            for v, d, s, w in zip(
                nodes[:n],
                (t.edge[0, :n] // self.grid.n_cells).tolist(),
                t.slot[0, :n].tolist(),
                t.seconds[0, :n].tolist(),
                strict=True,
            )
        ]
        eta = _number(t.eta[0]) if reached else None
        coords = [list(self.centres[v]) for v in nodes]
        if len(coords) == 1:
            coords = coords * 2  # a LineString has two positions at least
        return {
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": coords},
            "properties": {
                "method": router.method,
                "label": label(router.method),
                "model": router.name,
                "role": role,
                "hindsight": router.uses_truth,
                "reached": reached,
                "eta_s": eta,
                "distance_m": _number(route_metres(self.grid, path), 0) if reached else None,
                "depart": dep.local.isoformat(),
                "arrive": (dep.local + timedelta(seconds=eta)).isoformat()
                if eta is not None
                else None,
                "moves": moves,
            },
        }

    def _end(self, lon: float, lat: float, node: int) -> dict[str, Any]:
        r, c = self.grid.cell(node)
        return {"lon": lon, "lat": lat, "cell": [int(r), int(c)]}


def load_service(run_dir: Any, *, threads: int | None = 1, warm: bool = True) -> Service:
    """Return the service of a trained run: maps, routers and report read once.

    ``threads``: torch's intra-op threads for the whole process (None: leave them); one per
    request keeps parallel requests from fighting over two cores. ``warm``: plan one route with
    every router now (numba compiles or loads its cache), so no request pays for it.
    Raises ``RunError`` (a ``CabbieError``) when the run lacks what serving needs.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    run = run_dir if isinstance(run_dir, Run) else Run(run_dir)
    if not run.root.is_dir():
        raise RunError(f"--run {run.root}: no such run directory")
    maps = TrafficMaps.load(run.ttm)
    known = build_known(run, trained_split(run), maps=maps)
    truth = truth_maps(run, maps)
    score, _ = scoring_maps(known.filled(maps.ttm), maps.ttm, truth)
    setting = Setting(run, known, score, truth is not None, recorded=[])
    routers = [r for name, f in ROUTERS.items() if name != DRIVER for r in f(setting)]
    if not routers:
        raise RunError(f"{run.root}: no router to serve")
    eta_maps, predicted = _predicted(known)
    report = _report(run)
    methods: dict[str, Method] = {}
    for r in routers:
        m = methods.get(r.method)
        line = report.get(r.method, {})
        methods[r.method] = Method(
            method=r.method,
            label=label(r.method),
            models=(*m.models, r.name) if m else (r.name,),
            hindsight=any(x.uses_truth for x in routers if x.method == r.method),
            success=line.get("success"),
            regret=line.get("regret"),
        )
    default, reason = _default(methods, has_report=bool(report))
    service = Service(
        run=run,
        maps=maps,
        known=known,
        predicted=predicted,
        eta_maps=eta_maps,
        routers={r.name: r for r in routers},
        methods=methods,
        default=default,
        reason=reason,
        usable=np.asarray(known.allowed.any(axis=0), dtype=bool),
        roads=_roads(run, maps.grid),
        tz=zone(maps.tz),
        day_index={d: i for i, d in enumerate(maps.day.tolist())},
        inline=frozenset(r.name for r in routers if r.plans == COMPILED),
        **_node_tables(maps.grid),
    )
    if warm:
        _warm(service)
    return service


def _node_tables(g: Grid) -> dict[str, Any]:
    """Return per node its centre (lon, lat; rounded to 1e-6, as answers give it) and its
    (row, col): looked up per move instead of computed per request."""
    rows, cols = g.cell(np.arange(g.n_cells))
    lon, lat = g.cell_center(rows, cols)
    return {
        "centres": tuple(
            (round(x, 6), round(y, 6)) for x, y in zip(lon.tolist(), lat.tolist(), strict=True)
        ),
        "cells": tuple(zip(rows.tolist(), cols.tolist(), strict=True)),
    }


def _predicted(known: Known) -> tuple[str, np.ndarray]:
    """Return (name, filled maps) the ETA is timed on: the first forecast of ``FORECASTS`` the
    run has (split of days only: a forecast is per day), else the current maps."""
    if known.split == "days":
        for name in FORECASTS:
            if name in known.forecasts:
                return f"{name} forecast", known.filled(known.forecasts[name])
    return "current map (no forecast)", known.current


def _report(run: Run) -> dict[str, dict[str, float | None]]:
    """Return per method of RUN/report/results.json its mean success and regret (all trips);
    empty when the run has no report."""
    if not run.results.exists():
        return {}
    made_by = f"cabbie evaluate --run {run.root}"
    results = read_json(run.results, ("methods",), made_by=made_by)
    out: dict[str, dict[str, float | None]] = {}
    try:
        for method, m in results["methods"].items():
            row = {}
            for key in ("success", "regret"):
                v = m.get("all", {}).get(key, {}).get("mean")
                row[key] = float(v) if isinstance(v, int | float) and math.isfinite(v) else None
            out[str(method)] = row
    except AttributeError as exc:  # a results.json of another shape
        raise damaged(run.results, exc, made_by) from None
    return out


def _default(methods: dict[str, Method], *, has_report: bool) -> tuple[str, str]:
    """Return (method, why): the report's recommended router among the served ones
    (``evaluation.kinds.recommended``, the report's one rule: of the methods that do not read the
    truth, those within a point of the best success, the lowest regret); without a report the
    first served method that does not read the truth."""
    fair = {m.method: m for m in methods.values() if not m.hindsight}
    rows = {
        name: {
            "hindsight": False,
            "all": {
                "success": {"mean": math.nan if m.success is None else m.success},
                "regret": {"mean": math.nan if m.regret is None else m.regret},
            },
        }
        for name, m in fair.items()
    }
    best = recommended({"methods": rows})
    if best is not None:
        return best, "the report's recommended router (success, then regret)"
    pick = next(iter(fair.values() or methods.values())).method
    why = "no report: run `cabbie evaluate`" if not has_report else "no method has a report line"
    return pick, f"the first served method ({why})"


def _roads(run: Run, grid: Grid) -> dict[str, list[list[bool]]] | None:
    """Return the built-in city's layout (arterial and passable cells), or None."""
    path = CityRun(run.root).truth_city
    if not path.exists():
        return None
    z = read_npz(path, ("arterial", "passable"), made_by="cabbie simulate city")
    shape = (grid.rows, grid.cols)
    if z["arterial"].shape != shape or z["passable"].shape != shape:
        why = ValueError(f"a layout of {z['passable'].shape}, the run's grid is {shape}")
        raise damaged(path, why, "cabbie simulate city")
    return {"arterial": z["arterial"].tolist(), "passable": z["passable"].tolist()}


def _warm(service: Service) -> None:
    """Plan one short route with every router (compiles numba code on the first run), and one
    on every day with the compiled ones: what they derive from a day's maps (MaxEnt IRL's costs)
    is made now, so that no request planned on the event loop waits for it."""
    cells = np.flatnonzero(service.usable.ravel())
    if len(cells) < 2:
        raise RunError(f"{service.run.root}: fewer than two driven cells; nothing to route")
    t0 = float(service.maps.slot_start[0])
    one = np.array([0])
    q = Queries(cells[:1], cells[-1:], one, one, np.array([t0]))
    for r in service.routers.values():
        service.timing(r.plan(q, service.known), q)
    days = np.arange(len(service.maps.day))
    every = Queries(
        np.full(len(days), cells[0]), np.full(len(days), cells[-1]), days, days * 0, days * 0 + t0
    )
    for r in service.routers.values():
        if r.plans == COMPILED:
            r.plan(every, service.known)


__all__ = ["Batch", "FieldError", "Service", "load_service", "plan_chunked", "route_metres"]
