"""Read routes off a learned VIN, step by step, re-planning when a new slot begins.

From the current cell take the best allowed action under the learned Q, never into a cell the
route already visited while another allowed action exists (so it cannot oscillate), until the
destination (success) or a step cap of 4 x the grid diameter (failure). Time advances by the
current map's traverse time of the chosen move (a per-direction typical time where the map is
blank); when it enters a new slot, value iteration runs again on that slot's current (and
predicted) maps, as the paper's system re-plans every slot. Vectorised over routes: one value
iteration per distinct (day, slot, destination), one tensor step per move.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from cabbie.grid import DIRECTION_OFFSETS
from cabbie.vin.train import Triads, _inputs


@dataclass
class Routes:
    """Planned routes: per route the visited nodes and the arrival flag."""

    nodes: list[list[int]]
    success: np.ndarray
    steps: np.ndarray


def plan_routes(
    model: nn.Module,
    t: Triads,
    ttm: np.ndarray,
    day: np.ndarray,
    t0: np.ndarray,
    origin: np.ndarray,
    dest: np.ndarray,
    *,
    slot_s: float,
    first_slot_s: float,
    typical: np.ndarray,
) -> Routes:
    """Plan one route per (day, departure time t0 in seconds after local midnight, origin, dest).

    ``ttm[day, slot, dir, row, col]``: the current maps used to advance time; ``typical[dir]``:
    the traverse time used where they are blank.
    """
    n = len(origin)
    rows, cols = t.r_cur.shape[-2:]
    n_slots = t.r_cur.shape[1]
    cap = 4 * max(rows, cols)  # 4 x the grid's diameter in 8-connected moves (rounded up)
    node, clock = origin.astype(np.int64).copy(), t0.astype(np.float64).copy()
    visited = np.zeros((n, rows * cols), dtype=bool)
    visited[np.arange(n), node] = True
    done = node == dest
    paths = [[int(o)] for o in origin]
    steps = np.zeros(n, dtype=np.int64)
    allowed = t.allowed.numpy()
    off = DIRECTION_OFFSETS.astype(np.int64)
    cache: dict[int, np.ndarray] = {}
    model.eval()
    for _ in range(cap):
        act = np.flatnonzero(~done)
        if not len(act):
            break
        slot = np.clip(((clock[act] - first_slot_s) // slot_s).astype(np.int64), 0, n_slots - 1)
        key = (day[act] * 1000 + slot) * 100_000 + dest[act]
        need = [k for k in np.unique(key) if int(k) not in cache]
        if need:
            nk = np.array(need)
            with torch.inference_mode():
                d_, s_, g_ = nk // 100_000 // 1000, nk // 100_000 % 1000, nk % 100_000
                cur, pred = _inputs(t, d_, s_, g_)
                q = model(cur, pred, t.allowed).numpy()
            for k, qk in zip(need, q, strict=True):
                cache[int(k)] = qk
        r, c = node[act] // cols, node[act] % cols
        logits = np.stack([cache[int(k)][:, rr, cc] for k, rr, cc in zip(key, r, c, strict=True)])
        ok = allowed[:, r, c].T  # [n_act, 8]
        nxt = (r[:, None] + off[None, :, 0]) * cols + (c[:, None] + off[None, :, 1])
        nxt = np.where(ok, nxt, 0)
        fresh = ok & ~visited[act[:, None], nxt]
        choice: np.ndarray = np.where(np.any(fresh, axis=1)[:, None], fresh, ok)
        a = np.argmax(np.where(choice, logits, -np.inf), axis=1)
        stuck: np.ndarray = ~np.any(choice, axis=1)
        new = nxt[np.arange(len(act)), a]
        tt = ttm[day[act], slot, a, r, c]
        tt = np.where(np.isfinite(tt), tt, typical[a])
        node[act] = np.where(stuck, node[act], new)
        clock[act] += np.where(stuck, 0.0, tt)
        visited[act, node[act]] = True
        steps[act] += ~stuck
        for i, v, s in zip(act, node[act], stuck, strict=True):
            if not s:
                paths[i].append(int(v))
        done[act] = (node[act] == dest[act]) | stuck
    return Routes(paths, node == dest, steps)
