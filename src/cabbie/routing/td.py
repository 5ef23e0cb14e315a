"""Time-dependent shortest paths for many trips at once, compiled with numba.

One label-setting Dijkstra on arrival times per trip, each move's time taken from the slot in
which it starts (exact for piecewise-constant slot maps when waiting never helps). With
``sigma = 0`` it is the exact time-dependent (or, on a one-slot map, static) fastest route; with
``sigma > 0`` each driver perceives move times with his own fixed lognormal error (the built-in
city's drivers).
"""

from __future__ import annotations

import heapq

import numba
import numpy as np

from cabbie.grid import DIRECTION_STEPS


def td_plan(
    maps: np.ndarray,
    which: np.ndarray,
    slot_start_s: float,
    slot_s: int,
    start: np.ndarray,
    t0: np.ndarray,
    dest: np.ndarray,
    seed: np.ndarray,
    sigma: float,
) -> list[np.ndarray]:
    """Return, per trip, the node sequence of its time-dependent fastest route.

    ``maps[k, slot, dir, row, col]``: anticipated traffic; trip i plans on ``maps[which[i]]``.
    Each driver perceives each move's time with a lognormal error (``sigma``) that is a fixed
    function of his ``seed`` and the move (random utility: near-equal routes share the drivers;
    the same driver keeps his view when he re-plans).
    Time-dependent Dijkstra on arrival times, each move's time taken from the slot in which it
    starts; compiled with numba (one search per trip, a few dozen microseconds each).
    """
    flat = np.ascontiguousarray(maps, dtype=np.float64)
    _, n_slots, _, rows, cols = flat.shape
    pred = _td_dijkstra(
        flat.reshape(-1),
        n_slots,
        rows,
        cols,
        float(slot_start_s),
        float(slot_s),
        which.astype(np.int64),
        start.astype(np.int64),
        t0.astype(np.float64),
        dest.astype(np.int64),
        seed.astype(np.int64),
        float(sigma),
        np.array(DIRECTION_STEPS, dtype=np.int64),
    )
    paths = []
    for i in range(len(start)):  # backtrack (a loop over trips, each a few dozen steps)
        node = int(dest[i])
        seq = [node]
        while node != start[i] and pred[i, node] >= 0 and len(seq) <= rows * cols:
            node = int(pred[i, node])
            seq.append(node)
        paths.append(np.array(seq[::-1] if node == start[i] else [int(start[i])]))
    return paths


@numba.njit(nogil=True, cache=True)
def _td_dijkstra(  # type: ignore[no-untyped-def]
    flat, n_slots, rows, cols, slot_start, slot_s, which, start, t0, dest, seed, sigma, steps
):
    n = start.shape[0]
    n_nodes = rows * cols
    per_slot = 8 * n_nodes
    pred = np.full((n, n_nodes), -1, dtype=np.int64)
    best = np.empty(n_nodes)
    done = np.zeros(n_nodes, dtype=np.bool_)
    for i in range(n):
        best[:] = np.inf
        done[:] = False
        best[start[i]] = t0[i]
        heap = [(t0[i], start[i])]
        base = which[i] * n_slots * per_slot
        while len(heap):
            t, node = heapq.heappop(heap)
            if done[node]:
                continue
            done[node] = True
            if node == dest[i]:
                break
            slot = int((t - slot_start) // slot_s)
            slot = min(max(slot, 0), n_slots - 1)
            r, c = node // cols, node % cols
            for d in range(8):
                nr, nc = r + steps[d, 0], c + steps[d, 1]
                if nr < 0 or nr >= rows or nc < 0 or nc >= cols:
                    continue
                w = flat[base + slot * per_slot + d * n_nodes + node]
                if not np.isfinite(w):
                    continue
                nxt = nr * cols + nc
                ta = t + w * _perception(seed[i], d * n_nodes + node, sigma)
                if ta < best[nxt]:
                    best[nxt] = ta
                    pred[i, nxt] = node
                    heapq.heappush(heap, (ta, nxt))
    return pred


@numba.njit(nogil=True, cache=True)
def _mix(x):  # type: ignore[no-untyped-def]
    """splitmix64: a well-mixed 64-bit hash."""
    x = (x + np.uint64(0x9E3779B97F4A7C15)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & np.uint64(0xFFFFFFFFFFFFFFFF)
    return x ^ (x >> np.uint64(31))


@numba.njit(nogil=True, cache=True)
def _perception(seed, key, sigma):  # type: ignore[no-untyped-def]
    """Return exp(sigma * z), z standard normal, a fixed function of (seed, key)."""
    h1 = _mix(np.uint64(seed) ^ (np.uint64(key) * np.uint64(0x2545F4914F6CDD1D)))
    h2 = _mix(h1)
    u1 = (float(h1 >> np.uint64(11)) + 1.0) / 9007199254740993.0
    u2 = float(h2 >> np.uint64(11)) / 9007199254740992.0
    z = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
    return np.exp(sigma * z)
