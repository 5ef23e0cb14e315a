"""The grid as a road graph: static shortest paths (SciPy) and time-dependent ones.

A node is a cell (index ``row * cols + col``); an edge leaves a cell in one of the 8 directions
with the traverse time of that (direction, cell) entry of a map as its weight. NaN or infinite
entries (blocked cells, moves off the map) are no edge.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from cabbie.grid import DIRECTION_OFFSETS, DIRECTION_STEPS

FloatArray = npt.NDArray[np.floating]


def _edges(tt: FloatArray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (source node, target node, weight) of every usable move of a [8, R, C] map."""
    _, rows, cols = tt.shape
    d, r, c = np.nonzero(np.isfinite(tt) & (tt > 0))
    nr, nc = r + DIRECTION_OFFSETS[d, 0], c + DIRECTION_OFFSETS[d, 1]
    ok = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
    return (r * cols + c)[ok], (nr * cols + nc)[ok], tt[d, r, c][ok].astype(np.float64)


def move_graph(tt: FloatArray) -> csr_matrix:
    """Return the sparse graph of a traverse-time map ``tt[dir, row, col]`` (seconds)."""
    _, rows, cols = tt.shape
    src, dst, w = _edges(tt)
    n = rows * cols
    return csr_matrix((w, (src, dst)), shape=(n, n))


def times_to(tt: FloatArray, dests: npt.ArrayLike | None = None) -> npt.NDArray[np.float64]:
    """Return ``T[k, node]``: shortest time from every node to destination ``dests[k]``.

    All destinations when ``dests`` is None; inf where unreachable.
    """
    g = move_graph(tt).T.tocsr()  # reversed: distances from the destination = times to it
    idx = None if dests is None else np.asarray(dests, dtype=np.int64)
    out: npt.NDArray[np.float64] = dijkstra(g, directed=True, indices=idx)
    return out


def static_route(tt: FloatArray, origin: int, dest: int) -> list[int]:
    """Return the fastest node sequence from ``origin`` to ``dest`` on a static map ([] if none)."""
    _, pred = dijkstra(move_graph(tt), directed=True, indices=origin, return_predecessors=True)
    if origin != dest and pred[dest] < 0:
        return []
    path = [dest]
    while path[-1] != origin:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def td_route(
    maps: FloatArray, slot_of: Callable[[float], int], origin: int, dest: int, t0: float
) -> tuple[list[int], float]:
    """Return (node sequence, arrival time) of the time-dependent fastest route.

    ``maps[slot, dir, row, col]``: traverse times per slot; ``slot_of(t)``: the slot index of a
    time (clamped by the caller). Label-setting Dijkstra on arrival times: exact when waiting
    never helps (FIFO), which piecewise-constant slot maps satisfy up to slot boundaries.
    """
    _, _, rows, cols = maps.shape
    best = {origin: t0}
    pred: dict[int, int] = {}
    heap = [(t0, origin)]
    done: set[int] = set()
    while heap:
        t, node = heapq.heappop(heap)
        if node in done:
            continue
        done.add(node)
        if node == dest:
            break
        r, c = divmod(node, cols)
        tt = maps[slot_of(t), :, r, c]
        for d, (dr, dc) in enumerate(DIRECTION_STEPS):
            w = float(tt[d])
            nr, nc = r + dr, c + dc
            if not (np.isfinite(w) and 0 <= nr < rows and 0 <= nc < cols):
                continue
            nxt, ta = nr * cols + nc, t + w
            if ta < best.get(nxt, np.inf):
                best[nxt], pred[nxt] = ta, node
                heapq.heappush(heap, (ta, nxt))
    if dest not in done:
        return [], np.inf
    path = [dest]
    while path[-1] != origin:
        path.append(pred[path[-1]])
    return path[::-1], best[dest]


def route_time(
    maps: FloatArray, slot_of: Callable[[float], int], nodes: list[int], t0: float, cols: int
) -> float:
    """Return the arrival time of driving ``nodes`` from ``t0`` on time-dependent ``maps``."""
    t = t0
    for a, b in itertools.pairwise(nodes):
        (ra, ca), (rb, cb) = divmod(a, cols), divmod(b, cols)
        d = DIRECTION_STEPS.index((rb - ra, cb - ca))
        t += float(maps[slot_of(t), d, ra, ca])
    return t
