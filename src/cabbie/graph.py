"""A directed graph with per-slot edge costs: static and time-dependent shortest paths, action
rankings and route timing, one kernel each.

Every router, the scoring, the service, the closed loop and the city report route on a
:class:`Graph`. The grid is one instance (:func:`grid_graph`: a node per cell, an edge per move,
edge id ``direction * cells + node``, so a map ``[..., 8, R, C]`` is already its edge costs
once flattened); a road network (junctions and road segments) is another (:func:`from_edges`),
and its line graph (:func:`line_graph`: a node per road edge, an edge per turn ``e -> e'``
costed by the time of ``e'``) is what the routers plan on for roads: a route is then the road
edges driven, and a decision is the next edge, as in the edge-level demonstrations.

Costs are arrays whose last axes are the graph's ``edge_shape`` (``[8, R, C]`` on the grid,
``[E]`` on roads), usually per (day, slot): ``costs[day, slot, *edge_shape]``. An entry that is
not finite is no edge. Time-dependent rules (the one rule every timing follows): a move takes
the cost of the slot in which it *starts*, slots clipped to the maps' range, a clock that is
not finite reading slot 0.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from cabbie.grid import DIRECTION_OFFSETS

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.floating]


@dataclass(frozen=True, eq=False)
class Graph:
    """A directed graph: edge ``e`` runs from node ``src[e]`` to ``dst[e]`` (``dst`` -1: an edge
    id that is no edge, such as a grid move off the map).

    ``actions[node, a]`` is the edge a router takes for action ``a`` at ``node`` (-1: none): on
    the grid action ``a`` is direction ``a``; on roads the node's out-edges in id order. Routers
    rank actions; searches expand a node's edges in action order (ties keep it).
    """

    src: IntArray  # [E]
    dst: IntArray  # [E]
    actions: IntArray  # [N, A]
    edge_shape: tuple[int, ...]  # the trailing axes of a cost array
    #: Where each edge reads its cost (None: cost ``e`` is edge ``e``'s). A line graph's turn
    #: ``e -> e'`` costs what road edge ``e'`` costs: its cost arrays are per road edge.
    cost_of: IntArray | None = None

    @property
    def n_nodes(self) -> int:
        return int(self.actions.shape[0])

    @property
    def n_edges(self) -> int:
        return len(self.src)

    def flat(self, costs: np.ndarray) -> np.ndarray:
        """Return ``costs[..., *edge_shape]`` as ``[..., E]`` (a view where it can be); costs
        already ``[..., E]`` come back as they are. With ``cost_of`` the costs are read
        through it (a copy)."""
        if self.cost_of is not None:
            if costs.shape[-1:] != self.edge_shape:
                raise ValueError(f"costs of shape {costs.shape} do not end in {self.edge_shape}")
            return np.take(costs, self.cost_of, axis=-1)
        lead = costs.shape[: costs.ndim - len(self.edge_shape)]
        if costs.shape[len(lead) :] == self.edge_shape:
            return costs.reshape(*lead, self.n_edges)
        if costs.ndim and costs.shape[-1] == self.n_edges:
            return costs
        raise ValueError(f"costs of shape {costs.shape} do not end in {self.edge_shape}")

    def matrix(self, cost: FloatArray) -> csr_matrix:
        """Return the sparse [node, node] matrix of one cost per edge (not finite: no edge;
        of parallel edges the cheapest)."""
        w = np.asarray(self.flat(cost), dtype=np.float64)
        ok = (self.dst >= 0) & np.isfinite(w)
        src, dst, w = self.src[ok], self.dst[ok], w[ok]
        order = np.lexsort((w, dst, src))  # per (src, dst) the cheapest first
        src, dst, w = src[order], dst[order], w[order]
        first = np.ones(len(src), dtype=bool)
        first[1:] = (src[1:] != src[:-1]) | (dst[1:] != dst[:-1])
        n = self.n_nodes
        return csr_matrix((w[first], (src[first], dst[first])), shape=(n, n))


def from_edges(src: npt.ArrayLike, dst: npt.ArrayLike, n_nodes: int) -> Graph:
    """Return the graph of edges ``src[e] -> dst[e]`` on nodes ``0 .. n_nodes - 1``; a node's
    actions are its out-edges in id order."""
    s, d = np.asarray(src, dtype=np.int64), np.asarray(dst, dtype=np.int64)
    if len(s) != len(d):
        raise ValueError(f"{len(s)} edge sources for {len(d)} targets")
    if len(s) and (min(s.min(), d.min()) < 0 or max(s.max(), d.max()) >= n_nodes):
        raise ValueError(f"an edge names a node outside 0 .. {n_nodes - 1}")
    order = np.argsort(s, kind="stable")
    degree = np.bincount(s, minlength=n_nodes)
    actions = np.full((n_nodes, max(int(degree.max(initial=0)), 1)), -1, dtype=np.int64)
    rank = np.arange(len(s)) - np.repeat(np.cumsum(degree) - degree, degree)
    actions[s[order], rank] = order
    return Graph(s, d, actions, (len(s),))


def line_graph(
    u: npt.ArrayLike, v: npt.ArrayLike, *, uturns: bool = True, turns: npt.ArrayLike | None = None
) -> Graph:
    """Return the line graph of the road edges ``u[e] -> v[e]``: node ``e`` is "at the end of
    road edge ``e``", edge ``t`` the turn from ``src[t]`` onto ``dst[t]`` (every edge leaving
    the junction ``v[src[t]]``, or only the pairs ``turns[k] = (edge in, edge out)`` the
    network allows when given; the U-turn back onto the reverse edge only with ``uturns``),
    costed by the cost of road edge ``dst[t]`` (``cost_of``): cost arrays are ``[..., E]``.
    Turns are numbered by their edge in, then their edge out."""
    a, b = np.asarray(u, dtype=np.int64), np.asarray(v, dtype=np.int64)
    n = len(a)
    if turns is not None:
        t = np.asarray(turns, dtype=np.int64).reshape(-1, 2)
        t = t[np.lexsort((t[:, 1], t[:, 0]))]
        if len(t) and (b[t[:, 0]] != a[t[:, 1]]).any():
            raise ValueError("a turn joins two edges that do not meet at a junction")
        if not uturns:
            t = t[~((a[t[:, 1]] == b[t[:, 0]]) & (b[t[:, 1]] == a[t[:, 0]]))]
        g = from_edges(t[:, 0], t[:, 1], n)
        return Graph(g.src, g.dst, g.actions, (n,), cost_of=g.dst)
    order = np.argsort(a, kind="stable")  # out-edges grouped by their start junction
    n_junctions = int(max(a.max(initial=-1), b.max(initial=-1))) + 1
    start = np.searchsorted(a[order], np.arange(n_junctions + 1))
    deg = np.diff(start)[b]  # per edge in, how many edges leave its end junction
    src = np.repeat(np.arange(n), deg)
    pos = np.arange(len(src)) - np.repeat(np.cumsum(deg) - deg, deg)
    dst = order[start[b][src] + pos]
    if not uturns:
        keep = ~((a[dst] == b[src]) & (b[dst] == a[src]))
        src, dst = src[keep], dst[keep]
    g = from_edges(src, dst, n)
    return Graph(g.src, g.dst, g.actions, (n,), cost_of=g.dst)


@lru_cache(maxsize=16)
def grid_graph(rows: int, cols: int) -> Graph:
    """Return the grid as a graph: node ``row * cols + col``, edge ``d * rows * cols + node``
    the move in direction ``d`` (the order of ``grid.DIRECTION_OFFSETS``)."""
    n = rows * cols
    d, node = np.divmod(np.arange(8 * n, dtype=np.int64), n)
    r, c = np.divmod(node, cols)
    nr, nc = r + DIRECTION_OFFSETS[d, 0], c + DIRECTION_OFFSETS[d, 1]
    inside = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
    dst = np.where(inside, nr * cols + nc, -1)
    actions = np.where(inside, np.arange(8 * n), -1).reshape(8, n).T.copy()
    for a in (node, dst, actions):
        a.setflags(write=False)
    return Graph(node, dst, actions, (8, rows, cols))


# --- static shortest paths (SciPy) ------------------------------------------------------------


def times_to(g: Graph, cost: FloatArray, dests: npt.ArrayLike | None = None) -> np.ndarray:
    """Return ``T[k, node]``: the least cost from every node to ``dests[k]`` (all nodes when
    None; inf where unreachable)."""
    rev = g.matrix(cost).T.tocsr()  # reversed: distances from the destination = costs to it
    idx = None if dests is None else np.asarray(dests, dtype=np.int64)
    out: np.ndarray = dijkstra(rev, directed=True, indices=idx)
    return out.reshape(-1, g.n_nodes)


def shortest_path(g: Graph, cost: FloatArray, origin: int, dest: int) -> list[int]:
    """Return the cheapest node sequence from ``origin`` to ``dest`` ([] if there is none)."""
    _, pred = dijkstra(g.matrix(cost), directed=True, indices=origin, return_predecessors=True)
    if origin != dest and pred[dest] < 0:
        return []
    path = [dest]
    while path[-1] != origin:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def rank_actions(
    g: Graph,
    costs: FloatArray,
    day: IntArray,
    slot: IntArray,
    node: IntArray,
    dest: IntArray,
    k: int,
    allowed: npt.NDArray[np.bool_] | None = None,
) -> IntArray:
    """Return [n, k]: at each state the ``k`` actions of least (edge cost + least cost to go)
    on ``costs[day, slot]``, best first; ties keep the action order. ``allowed[*edge_shape]``:
    the edges an action may take (all finite ones when None). One shortest-path tree per
    (day, slot, destination)."""
    flat = g.flat(costs)
    ok = np.ones(g.n_edges, dtype=bool) if allowed is None else g.flat(allowed).astype(bool)
    out = np.zeros((len(day), k), dtype=np.int64)
    key = np.ravel_multi_index((day, slot), flat.shape[:2])
    for grp in np.unique(key):
        sel = np.flatnonzero(key == grp)
        cost = flat[day[sel[0]], slot[sel[0]]]
        dests, inv = np.unique(dest[sel], return_inverse=True)
        to = times_to(g, costs[day[sel[0]], slot[sel[0]]], dests)
        e = g.actions[node[sel]]  # [m, A]
        has = e >= 0
        e0 = np.where(has, e, 0)
        q = cost[e0] + to[inv[:, None], np.where(has, g.dst[e0], 0)]
        q = np.where(has & ok[e0] & np.isfinite(q), q, np.inf)
        out[sel] = np.argsort(q, axis=1, kind="stable")[:, :k]
    return out


# --- time-dependent shortest paths (numba) ----------------------------------------------------


def td_plan(
    g: Graph,
    costs: FloatArray,
    which: IntArray,
    slot_start_s: float,
    slot_s: float,
    origin: IntArray,
    t0: FloatArray,
    dest: IntArray,
    seed: IntArray | None = None,
    sigma: float = 0.0,
) -> list[np.ndarray]:
    """Return, per trip, the node sequence of its time-dependent fastest route (just the
    origin when the destination is unreachable).

    ``costs[k, slot, *edge_shape]``: anticipated traffic; trip i plans on ``costs[which[i]]``.
    Label-setting Dijkstra on arrival times, each edge timed on the slot in which it starts
    (exact when waiting never helps, which piecewise-constant slot maps satisfy up to slot
    boundaries). With ``sigma > 0`` driver ``seed[i]`` perceives each edge's time with his own
    fixed lognormal error (random utility; the same driver keeps his view when he re-plans).
    One search per trip, a few dozen microseconds each, and the backtracking, compiled: the
    GIL is released for both.
    """
    flat = np.ascontiguousarray(g.flat(costs), dtype=np.float64)
    n_slots = flat.shape[1]
    n = len(origin)
    # Contiguous: the kernels are compiled (or loaded from numba's cache, GIL held) per array
    # layout, and a strided column (a batch's origins) would compile a second version.
    seeds = np.zeros(n, dtype=np.int64) if seed is None else _vector(seed, np.int64)
    start, goal = _vector(origin, np.int64), _vector(dest, np.int64)
    pred = _td_dijkstra(
        flat.reshape(-1),
        n_slots,
        g.n_edges,
        g.actions,
        g.dst,
        float(slot_start_s),
        float(slot_s),
        _vector(which, np.int64),
        start,
        _vector(t0, np.float64),
        goal,
        seeds,
        float(sigma),
    )
    if n == 0:
        return []
    nodes, offsets = _backtrack(pred, start, goal)
    bounds = offsets.tolist()
    return [nodes[a:b] for a, b in itertools.pairwise(bounds)]


def _vector(x: npt.ArrayLike, dtype: type) -> np.ndarray:
    """Return ``x`` as a contiguous 1-d array of ``dtype``."""
    return np.ascontiguousarray(np.asarray(x, dtype=dtype).reshape(-1))


@numba.njit(cache=True, nogil=True)
def _backtrack(pred, start, goal):  # type: ignore[no-untyped-def]
    """Return (nodes, offsets): per trip ``i`` its route ``nodes[offsets[i]:offsets[i + 1]]``,
    followed back from ``goal[i]`` along ``pred[i]`` to ``start[i]`` (just the start when the
    goal was not reached, or the chain runs longer than the graph has nodes). Compiled and
    GIL-free: a batch's backtracking in Python held the GIL for tens of milliseconds."""
    n, n_nodes = pred.shape
    offsets = np.zeros(n + 1, dtype=np.int64)
    nodes = np.empty(max(n * 8, 16), dtype=np.int64)
    seq = np.empty(n_nodes + 2, dtype=np.int64)
    for i in range(n):
        v = goal[i]
        seq[0] = v
        k = 1
        while v != start[i] and pred[i, v] >= 0 and k <= n_nodes:
            v = pred[i, v]
            seq[k] = v
            k += 1
        if v != start[i]:
            seq[0] = start[i]
            k = 1
        at = offsets[i]
        if at + k > len(nodes):
            grown = np.empty(max(2 * len(nodes), at + k), dtype=np.int64)
            grown[:at] = nodes[:at]
            nodes = grown
        for j in range(k):
            nodes[at + j] = seq[k - 1 - j]
        offsets[i + 1] = at + k
    return nodes[: offsets[n]].copy(), offsets


@numba.njit(cache=True, nogil=True)
def _td_dijkstra(  # type: ignore[no-untyped-def]
    flat, n_slots, n_edges, actions, dst, slot_start, slot_s, which, start, t0, dest, seed, sigma
):
    n = start.shape[0]
    n_nodes, n_act = actions.shape
    pred = np.full((n, n_nodes), -1, dtype=np.int64)
    best = np.empty(n_nodes)
    done = np.zeros(n_nodes, dtype=np.bool_)
    for i in range(n):
        best[:] = np.inf
        done[:] = False
        best[start[i]] = t0[i]
        heap = [(t0[i], start[i])]
        base = which[i] * n_slots * n_edges
        while len(heap):
            t, node = heapq.heappop(heap)
            if done[node]:
                continue
            done[node] = True
            if node == dest[i]:
                break
            slot = int((t - slot_start) // slot_s)
            slot = min(max(slot, 0), n_slots - 1)
            for a in range(n_act):
                e = actions[node, a]
                if e < 0:
                    continue
                w = flat[base + slot * n_edges + e]
                if not np.isfinite(w):
                    continue
                nxt = dst[e]
                ta = t + w * _perception(seed[i], e, sigma)
                if ta < best[nxt]:
                    best[nxt] = ta
                    pred[i, nxt] = node
                    heapq.heappush(heap, (ta, nxt))
    return pred


@numba.njit(cache=True, nogil=True)
def _mix(x):  # type: ignore[no-untyped-def]
    """splitmix64: a well-mixed 64-bit hash."""
    x = (x + np.uint64(0x9E3779B97F4A7C15)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    return x ^ (x >> np.uint64(31))


@numba.njit(cache=True, nogil=True)
def _perception(seed, key, sigma):  # type: ignore[no-untyped-def]
    """Return exp(sigma * z), z standard normal, a fixed function of (seed, key)."""
    if sigma == 0.0:
        return 1.0
    h1 = _mix(np.uint64(seed) ^ (np.uint64(key) * np.uint64(0x2545F4914F6CDD1D)))
    h2 = _mix(h1)
    u1 = (float(h1 >> np.uint64(11)) + 1.0) / 9007199254740993.0
    u2 = float(h2 >> np.uint64(11)) / 9007199254740992.0
    z = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
    return np.exp(sigma * z)


# --- route timing (numba): the one rule every score, ETA and report follows -------------------


@dataclass(frozen=True)
class Timing:
    """Routes timed edge by edge, padded [n, m] (edge -1 past a route's end or its stop)."""

    edge: IntArray  # [n, m] the edge of each move (-1: no edge joins the two nodes)
    slot: IntArray  # [n, m] the slot it starts in
    seconds: FloatArray  # [n, m] its time (inf: no time on the maps; NaN: pad)
    fallback: npt.NDArray[np.bool_]  # [n, m] timed on the backup maps
    eta: FloatArray  # [n] arrival - departure over the moves timed (NaN: route not timed)
    blocked: npt.NDArray[np.bool_]  # [n] the route stopped at a blocked move

    @property
    def moves(self) -> int:
        """Return how many moves were timed."""
        return int((self.slot >= 0).sum())


def time_routes(
    g: Graph,
    costs: FloatArray,
    paths: list[np.ndarray],
    day: npt.ArrayLike,
    t0: npt.ArrayLike,
    *,
    slot_start: float,
    slot_s: float,
    fixed_slot: npt.ArrayLike | None = None,
    backup: FloatArray | None = None,
    blocked: npt.NDArray[np.bool_] | None = None,
    ok: npt.NDArray[np.bool_] | None = None,
) -> Timing:
    """Time every route ``paths[i]`` (a node sequence) from ``t0[i]`` on ``costs[day[i]]``.

    ``costs[day, slot, *edge_shape]``. Each move takes the cost of the slot in which it starts
    (the module's rule), or of ``fixed_slot[i]`` for every move (the paper's eq. 14). Where
    ``blocked[day, slot, *edge_shape]`` is True the route stops there (flagged, its ``eta``
    NaN); elsewhere an entry of ``costs`` that is not finite takes ``backup``'s (flagged per
    move). A route with ``ok[i]`` False is not timed (NaN). Of parallel edges between two nodes
    a move takes the cheapest.
    """
    flat = np.ascontiguousarray(g.flat(costs), dtype=np.float64)
    n = len(paths)
    take = np.ones(n, dtype=bool) if ok is None else np.asarray(ok, dtype=bool)
    pad = _padded(paths, take)
    m = max(pad.shape[1] - 1, 0)
    edge = np.full((n, m), -1, dtype=np.int64)
    slot = np.full((n, m), -1, dtype=np.int64)
    seconds = np.full((n, m), np.nan)
    fell = np.zeros((n, m), dtype=np.bool_)
    eta = np.full(n, np.nan)
    hit = np.zeros(n, dtype=np.bool_)
    empty = np.zeros((1, 1, 1))
    _time_moves(
        flat,
        empty if backup is None else np.ascontiguousarray(g.flat(backup), dtype=np.float64),
        backup is not None,
        np.zeros((1, 1, 1), np.bool_) if blocked is None else g.flat(blocked).astype(np.bool_),
        blocked is not None,
        g.actions,
        g.dst,
        pad,
        np.asarray(day, dtype=np.int64),
        np.asarray(t0, dtype=np.float64),
        np.full(n, -1, np.int64) if fixed_slot is None else np.asarray(fixed_slot, np.int64),
        float(slot_start),
        float(slot_s),
        take,
        edge,
        slot,
        seconds,
        fell,
        eta,
        hit,
    )
    return Timing(edge, slot, seconds, fell, eta, hit)


def _padded(paths: list[np.ndarray], take: npt.NDArray[np.bool_]) -> IntArray:
    """Return [n, longest] the routes ``paths[i]`` with ``take[i]``, padded with -1 (one
    vectorised scatter: a Python loop over a batch's routes held the GIL for milliseconds)."""
    n = len(paths)
    lengths = np.fromiter(map(len, paths), dtype=np.int64, count=n)
    pad = np.full((n, max(int(lengths.max(initial=1)), 1)), -1, dtype=np.int64)
    if not lengths.any():
        return pad
    nodes = np.concatenate(paths).astype(np.int64, copy=False)
    row = np.repeat(np.arange(n), lengths)
    col = np.arange(len(nodes)) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    sel = take[row]
    pad[row[sel], col[sel]] = nodes[sel]
    return pad


@numba.njit(cache=True, nogil=True)
def _time_moves(  # type: ignore[no-untyped-def]
    flat, backup, has_backup, blocked, has_blocked, actions, dst, pad, day, t0, fixed,
    slot_start, slot_s, take, edge, slot, seconds, fell, eta, hit
):  # fmt: skip
    n_slots = flat.shape[1]
    for i in range(pad.shape[0]):
        if not take[i]:
            continue
        clock = t0[i]
        for k in range(pad.shape[1] - 1):
            a, b = pad[i, k], pad[i, k + 1]
            if a < 0 or b < 0:
                break
            if fixed[i] >= 0:
                s = fixed[i]
            else:
                x = (clock - slot_start) // slot_s
                s = int(min(max(x, 0.0), n_slots - 1.0)) if np.isfinite(x) else 0
            e, w = -1, np.inf
            for j in range(actions.shape[1]):  # the cheapest edge a -> b
                c = actions[a, j]
                if c >= 0 and dst[c] == b and (e < 0 or flat[day[i], s, c] < w):
                    e, w = c, flat[day[i], s, c]
            if e >= 0 and has_blocked and blocked[day[i], s, e]:
                hit[i] = True
                break
            if e >= 0 and has_backup and not np.isfinite(w):
                w = backup[day[i], s, e]
                fell[i, k] = True
            edge[i, k], slot[i, k], seconds[i, k] = e, s, w
            clock += w
        eta[i] = np.nan if hit[i] else clock - t0[i]
