"""``POST /table``: a travel-time matrix for dispatch, N origins x M destinations (OSRM's
``/table``): per pair the ETA (s) and the distance (m) of the route ``method`` plans, timed on
the predicted maps as ``/route`` times its routes (one planner, one timing rule), at
``depart`` (now if omitted; any date, as ``/route``). A pair whose ends share a cell is 0 and
0; one the router does not reach is null.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cabbie.evaluation.scoring import reaches
from cabbie.routing.routers import Queries
from cabbie.serve.now import Now
from cabbie.serve.schemas import MAX_NAME, Point
from cabbie.serve.service import plan_chunked, route_metres

#: The most origins, and the most destinations, of one table (100 x 100 = 10,000 routes: one
#: ``/routes`` batch).
MAX_SIDE = 100


class TableRequest(BaseModel):
    """``POST /table``: up to ``MAX_SIDE`` origins and destinations, one method, one time."""

    model_config = ConfigDict(extra="forbid")

    origins: list[Point] = Field(min_length=1, max_length=MAX_SIDE)
    destinations: list[Point] = Field(min_length=1, max_length=MAX_SIDE)
    depart: datetime | None = Field(default=None, description="omitted: now")
    method: str | None = Field(default=None, max_length=MAX_NAME)


class TableAnswer(BaseModel):
    """``durations[i][j]`` (s) and ``distances[i][j]`` (m) from origin i to destination j."""

    method: str
    model: str
    depart: str
    eta_maps: str
    information: dict[str, Any]
    durations: list[list[float | None]]
    distances: list[list[float | None]]


def table(now: Now, req: TableRequest) -> dict[str, Any]:
    """Return the answer of ``POST /table``."""
    s, info, local = now.resolve(req.depart)
    dep = s.departure(local)
    o = s.nodes(
        np.array([p.lon for p in req.origins]),
        np.array([p.lat for p in req.origins]),
        lambda i: f"origins[{i}]",
    )
    d = s.nodes(
        np.array([p.lon for p in req.destinations]),
        np.array([p.lat for p in req.destinations]),
        lambda i: f"destinations[{i}]",
    )
    router = s.router(req.method)
    n, m = len(o), len(d)
    oo, dd = np.repeat(o, m), np.tile(d, n)
    go = np.flatnonzero(oo != dd)
    k = len(go)
    q = Queries(oo[go], dd[go], np.full(k, dep.day), np.full(k, dep.slot), np.full(k, dep.t0))
    duration = np.zeros(n * m)
    distance = np.zeros(n * m)
    if k:
        paths = plan_chunked(router, q, s.known)
        ok = reaches(paths, q.dest, s.grid.step_cap)
        eta = np.where(ok, s.timing(paths, q).eta, np.nan)
        duration[go] = eta
        distance[go] = np.where(ok, [route_metres(s.grid, p) for p in paths], np.nan)
    return {
        "method": router.method,
        "model": router.name,
        "depart": dep.local.isoformat(),
        "eta_maps": s.eta_maps,
        "information": info,
        "durations": _rows(duration, m, 1),
        "distances": _rows(distance, m, 0),
    }


def _rows(x: np.ndarray, m: int, digits: int) -> list[list[float | None]]:
    return [
        [round(float(v), digits) if np.isfinite(v) else None for v in row]
        for row in x.reshape(-1, m)
    ]


__all__ = ["MAX_SIDE", "TableAnswer", "TableRequest", "table"]
