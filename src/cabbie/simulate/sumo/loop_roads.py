"""cabbie's routers on the road graph in the closed loop (``cabbie loop --network roads``).

What they know (equal information): the run's road network (RUN/roads: the SUMO net's edges,
its largest strongly connected component, junctions as nodes), the run's edge maps and edge
forecasts for the days before, and, as the current map of the day being driven, the loop's own
measurement: each edge's mean travel time over the last ``loop.CURRENT_S`` seconds, the very
array SUMO's own routing is given as its edge weights (``Known.with_current``, from the slot
of the plan on; the routers' clocks never look at the scenario's future).

How their routes are driven (as planned, no corridor): a router returns junctions; between
two consecutive junctions the vehicle takes the edge of least current time (parallel edges).
SUMO also knows which turns a junction allows (its connections; a node graph does not). A
vehicle's first turn is one SUMO connects its edge to: the router plans from the end of each
such turn and the route of least time on the current map is taken (else most routes would
start with a U-turn onto the way the vehicle came). Where a planned route later turns where
SUMO has no connection, :func:`repair` replaces the piece by the fastest connected way from the
edge before to the planned edge from which the plan goes on at least cost, and the route
counts as repaired (the share of routes and of length driven as planned is reported).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from cabbie.errors import CabbieError
from cabbie.graph import from_edges
from cabbie.known import Known, build_known
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.roads.network import read_network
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
    edge]``, and each road edge's junctions ``u`` -> ``v``."""

    road_of: IntArray
    net_of: IntArray
    u: IntArray
    v: IntArray
    n_nodes: int
    by_pair: dict[tuple[int, int], list[int]] = field(repr=False)

    def pair_edges(self, a: int, b: int) -> list[int]:
        """Return the road edges from junction ``a`` to ``b``."""
        return self.by_pair.get((a, b), [])


def road_link(run: Run, net: Network) -> RoadLink:
    """Return the link of the loop's ``net`` and RUN/roads (written by ``cabbie simulate
    sumo``); CabbieError if RUN/roads is not this net's."""
    roads = read_network(run.road_nodes, run.road_edges)
    index = {e: i for i, e in enumerate(net.edges)}
    net_of = np.array([index.get(e, -1) for e in roads.edge_id.tolist()], dtype=np.int64)
    if (net_of < 0).any():
        bad = roads.edge_id[np.flatnonzero(net_of < 0)[0]]
        raise CabbieError(f"{run.road_edges}: edge {bad} is not in the scenario's SUMO net")
    road_of = np.full(len(net.edges), -1, dtype=np.int64)
    road_of[net_of] = np.arange(len(net_of))
    pairs: dict[tuple[int, int], list[int]] = {}
    for k, (a, b) in enumerate(zip(roads.u.tolist(), roads.v.tolist(), strict=True)):
        pairs.setdefault((a, b), []).append(k)
    return RoadLink(road_of, net_of, roads.u, roads.v, roads.n_nodes, pairs)


def road_known(run: Run, link: RoadLink) -> Known:
    """Return what RUN's trips may know on the road network (``known.build_known`` on roads:
    the last complete slot's GPS edge map, filled as every router on roads sees it, and the
    edge forecasts), planned on the junctions: the loop's routers return junctions, driven edge
    by edge as the module says."""
    if not run.etm.exists():
        raise RunError(
            f"{run.etm} is missing: the loop on roads needs the run's edge maps; run "
            f"`cabbie match --run {run.root}` first"
        )
    known = build_known(run, "days", network="roads")
    if known.n_edges != len(link.net_of):
        raise RunError(f"{run.etm} is not on RUN/roads: run `cabbie match` again")
    return replace(known, graph=from_edges(link.u, link.v, link.n_nodes))


def road_setting(run: Run, known: Known) -> Setting:
    """Return what the router factories build road routers from (the truth handed over so that
    the routers that read it are built, and refused for what they declare)."""
    truth = EdgeMaps.load(run.truth_etm).etm.astype(np.float64) if run.truth_etm.exists() else None
    return Setting(run=run, known=known, score=truth, has_truth=truth is not None, recorded=[])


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


def node_route_edges(link: RoadLink, nodes: np.ndarray, cost: FloatArray) -> list[int] | None:
    """Return the road edges of junction route ``nodes`` (per step the edge of least ``cost``);
    None if two consecutive junctions have no edge between them."""
    out = []
    for a, b in zip(nodes[:-1].tolist(), nodes[1:].tolist(), strict=True):
        edges = link.pair_edges(a, b)
        if not edges:
            return None
        out.append(min(edges, key=lambda e: cost[e]))
    return out


def road_planner(
    known: Known, router: Router, day: int, link: RoadLink, graph: RoadGraph
) -> EdgePlanner:
    """Return the loop's planner of ``router`` on day ``day`` (a position on the run's maps):
    each call hands it what it knows with the loop's last 5 minutes as the current map, and
    turns its junction routes into drivable edge routes (see the module)."""
    n_slots = known.current.shape[1]
    connected = arcs(graph)
    out_order = np.argsort(graph.src, kind="stable")
    out_at = np.searchsorted(graph.src[out_order], np.arange(graph.n_edges + 1))
    in_order = np.argsort(graph.dst, kind="stable")
    in_at = np.searchsorted(graph.dst[in_order], np.arange(graph.n_edges + 1))

    def turns(edge: int, ends: IntArray, order: IntArray, at: IntArray) -> list[int]:
        near = ends[order[at[edge] : at[edge + 1]]]
        return [int(e) for e in near if link.road_of[e] >= 0 and e != edge] or [edge]

    def plan(
        slot: int, tt: FloatArray, origin: IntArray, dest: IntArray, t0: FloatArray
    ) -> list[RoadRoute | None]:
        current = tt[link.net_of]
        slot = min(max(slot, 0), n_slots - 1)  # the drain may run past the last slot
        now = known.with_current(day, slot, current)
        # A vehicle can only take the turns SUMO connects its edge to, and enter its last edge
        # from the edges SUMO connects to it: the router plans from the end of each first turn
        # to the start of each edge into the last one; the fastest on the current map, as it
        # will be driven (repaired), is taken.
        ways = [
            (i, a, b)
            for i in range(len(origin))
            for a in turns(int(origin[i]), graph.dst, out_order, out_at)
            for b in turns(int(dest[i]), graph.src, in_order, in_at)
        ]
        qi, via, into = (np.array(x, dtype=np.int64).reshape(-1) for x in zip(*ways, strict=True))
        n = len(ways)
        q = Queries(
            origin=link.v[link.road_of[via]],
            dest=link.u[link.road_of[into]],
            day=np.full(n, day, dtype=np.int64),
            slot=np.full(n, slot, dtype=np.int64),
            t0=np.asarray(t0, dtype=np.float64)[qi],
        )
        best: list[tuple[float, RoadRoute] | None] = [None] * len(origin)
        for j, nodes in enumerate(router.plan(q, now)):
            i, a, b = int(qi[j]), int(via[j]), int(into[j])
            if a == dest[i]:
                path = [int(origin[i]), a]
            elif b == origin[i]:
                continue  # a way back through the vehicle's own edge
            elif a == b:
                path = [int(origin[i]), a, int(dest[i])]
            else:
                edges = node_route_edges(link, np.asarray(nodes), current) if len(nodes) else None
                if edges is None or nodes[-1] != q.dest[j]:
                    continue  # no route this way
                path = [int(origin[i]), a, *link.net_of[edges].tolist(), b, int(dest[i])]
            route = repair(path, graph, connected, tt)  # timed as it will be driven
            cost = float(tt[route.edges[1:]].sum())
            if best[i] is None or cost < best[i][0]:  # type: ignore[index]
                best[i] = (cost, route)
        # No route: the vehicle keeps its own.
        return [None if b is None else b[1] for b in best]

    return plan
