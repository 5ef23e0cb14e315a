"""cabbie's routers on the road graph in the closed loop (``cabbie loop --network roads``).

What they know (equal information): the road ``Known`` every road router gets
(``known.build_known(run, "days", network="roads")``: the run's road network, RUN/roads, as
its line graph, a node per road edge and a graph edge per turn SUMO connects, RUN/roads/
turns.parquet; the run's edge maps and edge forecasts), with, as the current map of the day
being driven, the loop's own measurement: each edge's mean travel time over the last
``loop.CURRENT_S`` seconds, the very array SUMO's own routing is given as its edge weights
(``Known.with_current``, from the slot of the plan on; the routers' clocks never look at the
scenario's future); their forecasts stay the run's (a predicted map per slot).

How their routes are driven (as planned, no corridor): a router plans on the line graph from
the vehicle's edge to its destination edge and returns road edges, which SUMO drives as they
are. On a network that records its turns every planned turn is one SUMO connects; on one
without (a net written before turns were recorded) a turn SUMO has no connection for is
mended by :func:`repair` (the fastest connected way from the edge before to the planned edge
from which the plan goes on at least cost) and counted: a safety net, reported as the share
of routes driven as planned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from cabbie.errors import CabbieError
from cabbie.known import Known, build_known
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.routing.routers import Queries, Router, Setting
from cabbie.run import Run, RunError
from cabbie.simulate.sumo.loop import EdgePlanner, RoadRoute
from cabbie.simulate.sumo.loop_routes import RoadGraph
from cabbie.simulate.sumo.roads import Network

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class RoadLink:
    """The loop's net (every drivable SUMO edge) and RUN/roads (its largest strongly connected
    component) edge for edge: ``road_of[net edge]`` (-1: not in RUN/roads), ``net_of[road
    edge]``."""

    road_of: IntArray
    net_of: IntArray


def road_link(known: Known, net: Network) -> RoadLink:
    """Return the link of the loop's ``net`` and the road ``known``'s network; CabbieError if
    the road network is not this net's."""
    assert known.roads is not None
    index = {e: i for i, e in enumerate(net.edges)}
    ids = known.roads.edge_id.tolist()
    net_of = np.array([index.get(e, -1) for e in ids], dtype=np.int64)
    if (net_of < 0).any():
        bad = ids[int(np.flatnonzero(net_of < 0)[0])]
        raise CabbieError(f"RUN/roads/edges.parquet: edge {bad} is not in the scenario's SUMO net")
    road_of = np.full(len(net.edges), -1, dtype=np.int64)
    road_of[net_of] = np.arange(len(net_of))
    return RoadLink(road_of, net_of)


def road_known(run: Run) -> Known:
    """Return what RUN's trips may know on the road network (``known.build_known`` on roads,
    the one road ``Known`` of the evaluation and the service)."""
    if not run.etm.exists():
        raise RunError(
            f"{run.etm} is missing: the loop on roads needs the run's edge maps; run "
            f"`cabbie match --run {run.root}` first"
        )
    return build_known(run, "days", network="roads")


def road_setting(run: Run, known: Known) -> Setting:
    """Return what the router factories build road routers from (the truth handed over so that
    the routers that read it are built, and refused for what they declare)."""
    truth = EdgeMaps.load(run.truth_etm).etm.astype(np.float64) if run.truth_etm.exists() else None
    return Setting(run=run, known=known, score=truth, has_truth=truth is not None, recorded=[],
                   live_current=True)  # fmt: skip


def arcs(g: RoadGraph) -> set[tuple[int, int]]:
    """Return SUMO's connections (edge -> edge) of the loop's net as a set."""
    return set(zip(g.src.tolist(), g.dst.tolist(), strict=True))


def repair(
    path: list[int], g: RoadGraph, allowed: set[tuple[int, int]], tt: FloatArray
) -> RoadRoute:
    """Return ``path`` (net edges) made drivable in SUMO: each turn SUMO has no connection for
    is replaced by the fastest connected way (edge times ``tt``) from the edge before it to the
    later planned edge that minimises that way's time plus the plan's rest (see the module)."""
    out, repairs, i = list(path), 0, 0
    matrix: csr_matrix | None = None
    while i + 1 < len(out):
        if (out[i], out[i + 1]) in allowed:
            i += 1
            continue
        if matrix is None:
            w = np.maximum(tt[g.dst], 1e-6)
            matrix = csr_matrix((w, (g.src, g.dst)), shape=(g.n_edges, g.n_edges))
        dist, pred = dijkstra(matrix, indices=out[i], return_predecessors=True)
        rest = np.concatenate([np.cumsum(tt[out[::-1]])[::-1][1:], [0.0]])  # after each edge
        later = np.arange(i + 1, len(out))
        total = dist[np.array(out)[later]] + rest[later]
        if not np.isfinite(total).any():
            return RoadRoute(out[: i + 1], repairs + 1)  # no way on: SUMO ends it here
        j = int(later[np.argmin(total)])
        way = [out[j]]
        while way[-1] != out[i]:
            way.append(int(pred[way[-1]]))
        out = out[:i] + way[::-1] + out[j + 1 :]
        repairs += 1
        i += len(way) - 1
    return RoadRoute(out, repairs)


def road_planner(
    known: Known, router: Router, day: int, link: RoadLink, graph: RoadGraph
) -> EdgePlanner:
    """Return the loop's planner of ``router`` on day ``day`` (a position on the run's maps):
    each call hands it what it knows with the loop's last 5 minutes as the current map and
    returns its road routes as net edges (see the module)."""
    n_slots = known.current.shape[1]
    connected = arcs(graph)

    def plan(
        slot: int, tt: FloatArray, origin: IntArray, dest: IntArray, t0: FloatArray
    ) -> list[RoadRoute | None]:
        slot = min(max(slot, 0), n_slots - 1)  # the drain may run past the last slot
        now = known.with_current(day, slot, tt[link.net_of])
        src, dst = link.road_of[origin], link.road_of[dest]
        on = np.flatnonzero((src >= 0) & (dst >= 0))  # both on RUN/roads
        n = len(on)
        q = Queries(
            origin=src[on],
            dest=dst[on],
            day=np.full(n, day, dtype=np.int64),
            slot=np.full(n, slot, dtype=np.int64),
            t0=np.asarray(t0, dtype=np.float64)[on],
        )
        out: list[RoadRoute | None] = [None] * len(origin)  # None: the vehicle keeps its own
        for i, nodes in zip(on.tolist(), router.plan(q, now) if n else [], strict=True):
            if len(nodes) and nodes[0] == src[i] and nodes[-1] == dst[i]:
                out[i] = repair(link.net_of[np.asarray(nodes)].tolist(), graph, connected, tt)
        return out

    return plan
