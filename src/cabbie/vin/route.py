"""Read routes off a learned VIN, step by step, re-planning when a new slot begins.

From the current cell take the best allowed action under the learned Q, never into a cell the
route already visited while another allowed action exists (so it cannot oscillate), until the
destination (success) or the grid's step cap (``Grid.step_cap``, 4 x its diameter: failure).
Time advances by the current map's traverse time of the chosen move (a per-direction typical
time where the map is blank); when it enters a new slot, value iteration runs again on that
slot's current (and predicted) maps, as the paper's system re-plans every slot. Vectorised over
routes: one value iteration per distinct (day, slot, destination), one tensor step per move.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import torch
from torch import nn

from cabbie.grid import DIRECTION_OFFSETS
from cabbie.maps import TrafficMaps, direction_medians, slot_of
from cabbie.timezone import seconds_of_day
from cabbie.vin.rewards import RewardMaps, model_inputs


@dataclass
class Routes:
    """Planned routes: per route the visited nodes and the arrival flag."""

    nodes: list[list[int]]
    success: np.ndarray
    steps: np.ndarray


def plan_routes(
    model: nn.Module,
    rewards: RewardMaps,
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
    grid = rewards.grid
    n = len(origin)
    n_slots = rewards.current.shape[1]
    node, clock = origin.astype(np.int64).copy(), t0.astype(np.float64).copy()
    visited = np.zeros((n, grid.n_cells), dtype=bool)
    visited[np.arange(n), node] = True
    done = node == dest
    paths = [[int(o)] for o in origin]
    steps = np.zeros(n, dtype=np.int64)
    allowed = rewards.allowed.numpy()
    off = DIRECTION_OFFSETS.astype(np.int64)
    q_of: dict[int, np.ndarray] = {}  # Q maps by (day, slot, dest) key
    model.eval()
    for _ in range(grid.step_cap):
        act = np.flatnonzero(~done)
        if not len(act):
            break
        slot = slot_of(clock[act], first_s=first_slot_s, slot_s=slot_s, n_slots=n_slots)
        key = rewards.key(day[act], slot, dest[act])
        _value_iterations(model, rewards, key, q_of)
        r, c = grid.cell(node[act])
        logits = np.stack([q_of[int(k)][:, rr, cc] for k, rr, cc in zip(key, r, c, strict=True)])
        ok = allowed[:, r, c].T  # [n_act, 8]
        nxt = np.where(ok, grid.node(r[:, None] + off[None, :, 0], c[:, None] + off[None, :, 1]), 0)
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


def _value_iterations(
    model: nn.Module, rewards: RewardMaps, key: np.ndarray, q_of: dict[int, np.ndarray]
) -> None:
    """Add to ``q_of`` the Q maps of the keys it lacks (one batched value iteration)."""
    need = [k for k in np.unique(key) if int(k) not in q_of]
    if not need:
        return
    with torch.inference_mode():
        cur, pred = model_inputs(rewards, *rewards.unkey(np.array(need)))
        q = model(cur, pred, rewards.allowed).numpy()
    for k, qk in zip(need, q, strict=True):
        q_of[int(k)] = qk


def route_success(
    model: nn.Module,
    rewards: RewardMaps,
    maps: TrafficMaps,
    trips: pa.Table,
    trip_role: np.ndarray,
    *,
    role: str = "test",
    max_trips: int = 5000,
    typical_s: float,
) -> dict[str, float]:
    """Return the success rate of routes planned for the ``role`` trips (origin -> dest).

    ``trips``: trips.parquet; ``trip_role`` per row of it; ``typical_s``: the time of a move in
    a direction no map has data for.
    """
    day = maps.day_positions(trips["day"])
    pick = np.flatnonzero((day >= 0) & (trip_role == role))[:max_trips]
    if not len(pick):
        return {"success": float("nan"), "n": 0}
    start = trips["start"].cast("int64").to_numpy()[pick] / 1000
    grid = maps.grid
    o = grid.node(trips["origin_row"].to_numpy()[pick], trips["origin_col"].to_numpy()[pick])
    d = grid.node(trips["dest_row"].to_numpy()[pick], trips["dest_col"].to_numpy()[pick])
    r = plan_routes(
        model,
        rewards,
        maps.ttm,
        day[pick],
        seconds_of_day(start, maps.tz),
        o,
        d,
        slot_s=maps.slot_s,
        first_slot_s=float(maps.slot_start[0]),
        typical=np.nan_to_num(direction_medians(maps.ttm), nan=typical_s),
    )
    return {"success": float(r.success.mean()), "n": len(pick), "mean_steps": float(r.steps.mean())}
