"""Grid routes -> road routes for the closed loop (``cabbie loop``).

A cabbie router plans on the grid: a sequence of cells (node = row * cols + col). SUMO drives
edges. :func:`corridor_route` turns the one into the other: the fastest road path (on the edge
times the loop knows) *restricted to the grid route's corridor*, the edges with at least
``CORRIDOR_SHARE`` of their length in the route's cells (the first and last edge always
allowed). When no road path lies inside the corridor (the grid route cuts a corner the roads
do not, or leaves the road net's cells), it falls back to the fastest path with every edge
outside the corridor ``OUTSIDE_PENALTY`` times as costly: the route still follows the corridor
where it can. Restricted first (not penalised always) because a penalty alone would let a
corridor of slow local streets be left for a fast arterial beside it, and that would be the
road router's choice, not cabbie's.

The road graph is SUMO's: edge ``i`` -> edge ``j`` where a lane of ``i`` connects to ``j``; a
path's cost is the sum of the times of the edges it enters (the first edge is where the
vehicle already is). Pure numpy/SciPy on :class:`RoadGraph`; :func:`read_graph` reads one
from a net file with sumolib.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import sumolib
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from cabbie.grid import Grid
from cabbie.simulate.sumo.roads import Network

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
#: An edge is in a grid route's corridor when this share of its length lies in the route's cells.
CORRIDOR_SHARE = 0.5
#: The fallback's cost factor of an edge outside the corridor.
OUTSIDE_PENALTY = 10.0


@dataclass(frozen=True)
class RoadGraph:
    """The drivable edges as a graph (arcs ``src[k]`` -> ``dst[k]``) and each edge's share of
    length in each grid cell (``share[edge, cell]``, sparse)."""

    n_edges: int
    src: IntArray
    dst: IntArray
    share: csr_matrix  # [edge, cell] share of the edge's length in the cell
    cell_of_end: IntArray  # node of the cell where each edge ends (-1: off the grid)


def road_graph(grid: Grid, net: Network, arcs: list[tuple[int, int]]) -> RoadGraph:
    """Return the graph of ``net``'s edges with the successor ``arcs`` (edge index pairs)."""
    inside = grid.contains(net.piece_lon, net.piece_lat)
    row, col = grid.cell_of(net.piece_lon[inside], net.piece_lat[inside])
    cell = np.asarray(grid.node(row, col), dtype=np.int64)
    edge = net.piece_edge[inside]
    share = csr_matrix(
        (net.piece_len[inside] / net.length[edge], (edge, cell)),
        shape=(len(net.edges), grid.n_cells),
    )
    share.sum_duplicates()
    end_in = grid.contains(net.end_lon, net.end_lat)
    er, ec = grid.cell_of(
        np.clip(net.end_lon, grid.min_lon, grid.max_lon),
        np.clip(net.end_lat, grid.min_lat, grid.max_lat),
    )
    end = np.where(end_in, np.asarray(grid.node(er, ec), dtype=np.int64), -1)
    a = np.array(arcs, dtype=np.int64).reshape(-1, 2)
    return RoadGraph(len(net.edges), a[:, 0], a[:, 1], share, end)


def read_graph(net_file: Path, grid: Grid, net: Network) -> RoadGraph:
    """Return the road graph of the SUMO net file (its connections, read with sumolib)."""
    index = {e: i for i, e in enumerate(net.edges)}
    arcs: list[tuple[int, int]] = []
    for edge in sumolib.net.readNet(str(net_file)).getEdges():
        i = index.get(edge.getID())
        if i is None:
            continue
        arcs += [(i, index[o.getID()]) for o in edge.getOutgoing() if o.getID() in index]
    return road_graph(grid, net, sorted(set(arcs)))


def fastest_route(
    g: RoadGraph, tt: FloatArray, src: int, dst: int, *, factor: FloatArray | None = None
) -> list[int] | None:
    """Return the edge indices of the fastest path src -> dst on edge times ``tt`` (each times
    ``factor``; inf: closed), or None if there is none."""
    if src == dst:
        return [src]
    cost = tt if factor is None else tt * factor
    w = cost[g.dst]
    ok = np.isfinite(w)
    # SciPy reads a stored 0 as "no arc": every edge takes some time.
    m = csr_matrix((np.maximum(w[ok], 1e-6), (g.src[ok], g.dst[ok])), shape=(g.n_edges, g.n_edges))
    dist, pred = dijkstra(m, indices=src, return_predecessors=True)
    if not np.isfinite(dist[dst]):
        return None
    path = [dst]
    while path[-1] != src:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def corridor(g: RoadGraph, cells: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Return per edge whether it lies in the corridor of grid route ``cells`` (nodes)."""
    nodes = np.unique(np.asarray(cells, dtype=np.int64))
    return np.asarray(g.share[:, nodes].sum(axis=1)).ravel() >= CORRIDOR_SHARE


def corridor_route(
    g: RoadGraph, tt: FloatArray, cells: npt.ArrayLike, src: int, dst: int
) -> tuple[list[int] | None, bool]:
    """Return (edge path src -> dst, whether it stays in the corridor of ``cells``): restricted
    to the corridor, else penalised outside it (see the module); (None, False) if no path."""
    inside = corridor(g, cells)
    inside[[src, dst]] = True
    path = fastest_route(g, np.where(inside, tt, np.inf), src, dst)
    if path is not None:
        return path, True
    factor = np.where(inside, 1.0, OUTSIDE_PENALTY)
    return fastest_route(g, tt, src, dst, factor=factor), False
