"""How routes are timed and compared: filled maps, route times, per-case metrics, statistics.

Blank entries (no GPS move observed in that slot) get, in order: the median of the same
(slot, direction, cell) over the fitting days; the median of that direction over all fitting
data. Moves out of or into a cell no driver ever visited stay unusable (inf). Every router and
every score sees maps filled this one way.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cabbie.grid import DIRECTION_STEPS
from cabbie.maps import direction_medians
from cabbie.routing.graph import times_to

# direction index by (d_row + 1) * 3 + (d_col + 1); -1 where no single move
_DIR_OF = np.full(9, -1, dtype=np.int64)
for _k, (_dr, _dc) in enumerate(DIRECTION_STEPS):
    _DIR_OF[(_dr + 1) * 3 + (_dc + 1)] = _k


def fill_blanks(
    ttm: npt.NDArray[np.floating], fit_days: np.ndarray, allowed: np.ndarray
) -> npt.NDArray[np.float64]:
    """Return ``ttm`` [day, slot, 8, R, C] with blank entries filled (see the module doc).

    ``allowed[8, R, C]``: the usable moves; all others become inf.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # entries never observed stay NaN
        hist = np.nanmedian(ttm[fit_days], axis=0)  # [slot, 8, R, C]
    typical = direction_medians(ttm[fit_days])  # [8]
    typical = np.nan_to_num(
        typical, nan=float(np.nanmedian(typical)) if np.isfinite(typical).any() else 120.0
    )
    out = np.where(np.isfinite(ttm), ttm, hist[None]).astype(np.float64)
    out = np.where(np.isfinite(out), out, typical[None, None, :, None, None])
    return np.where(allowed[None, None], out, np.inf)


@dataclass
class Timed:
    """Arrival times of routes and how many of their moves fell back from the primary map."""

    seconds: np.ndarray  # travel time; NaN for failed routes
    fallback_moves: int
    moves: int


def route_times(
    primary: np.ndarray,
    paths: list[np.ndarray],
    day: np.ndarray,
    t0: np.ndarray,
    *,
    slot_start: float,
    slot_s: float,
    ok: np.ndarray,
    fixed_slot: np.ndarray | None = None,
    backup: np.ndarray | None = None,
) -> Timed:
    """Time every route ``paths[i]`` from ``t0[i]`` on ``primary[day, slot, dir, row, col]``.

    Each move takes the entry of the slot in which it starts (time-dependent), or of
    ``fixed_slot[i]`` for every move (the paper's "TTM invariant assumption"). Where
    ``primary`` is not finite the entry of ``backup`` is used and counted. Routes with
    ``ok[i]`` false get NaN. Vectorised over routes, one step of all routes at a time.
    """
    n_slots, cols = primary.shape[1], primary.shape[-1]
    n = len(paths)
    length = max((len(p) for p in paths), default=0)
    pad = np.full((n, max(length, 1)), -1, dtype=np.int64)
    for i, p in enumerate(paths):
        if ok[i]:
            pad[i, : len(p)] = p
    clock = t0.astype(np.float64).copy()
    fallback = moves = 0
    for k in range(length - 1):
        a, b = pad[:, k], pad[:, k + 1]
        act = np.flatnonzero((a >= 0) & (b >= 0))
        if not len(act):
            break
        ra, ca, rb, cb = a[act] // cols, a[act] % cols, b[act] // cols, b[act] % cols
        d = _DIR_OF[(rb - ra + 1).clip(0, 2) * 3 + (cb - ca + 1).clip(0, 2)]
        if fixed_slot is not None:
            s = fixed_slot[act]
        else:
            s = np.clip(((clock[act] - slot_start) // slot_s).astype(np.int64), 0, n_slots - 1)
        w = primary[day[act], s, d, ra, ca]
        if backup is not None:
            miss = ~np.isfinite(w)
            fallback += int(miss.sum())
            w = np.where(miss, backup[day[act], s, d, ra, ca], w)
        moves += len(act)
        clock[act] += w
    sec = np.where(ok, clock - t0, np.nan)
    return Timed(sec, fallback, moves)


def dijkstra_policy_hits(
    maps: np.ndarray,
    allowed: np.ndarray,
    day: np.ndarray,
    slot: np.ndarray,
    row: np.ndarray,
    col: np.ndarray,
    dest: np.ndarray,
    action: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Return top-1 and top-2 hits of Dijkstra read as a policy on ``maps[day, slot]``.

    At a state the actions rank by (move time + shortest remaining time to the destination);
    one shortest-path tree per (day, slot, destination).
    """
    _, _, _, rows, cols = maps.shape
    hit1, hit2 = np.zeros(len(day), dtype=bool), np.zeros(len(day), dtype=bool)
    steps = np.array(DIRECTION_STEPS)
    key = day * 10_000 + slot
    for k in np.unique(key):
        sel = np.flatnonzero(key == k)
        tt = maps[day[sel[0]], slot[sel[0]]]
        dests, inv = np.unique(dest[sel], return_inverse=True)
        to = times_to(tt, dests)  # [dest, node]
        r, c = row[sel], col[sel]
        nr, nc = r[:, None] + steps[None, :, 0], c[:, None] + steps[None, :, 1]
        inside = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
        nxt = np.where(inside, nr * cols + nc, 0)
        q = tt[:, r, c].T + to[inv[:, None], nxt]
        q = np.where(inside & allowed[:, r, c].T, q, np.inf)
        order = np.argsort(q, axis=1, kind="stable")
        hit1[sel] = order[:, 0] == action[sel]
        hit2[sel] = hit1[sel] | (order[:, 1] == action[sel])
    return hit1, hit2


def paired_bootstrap(
    a: np.ndarray, b: np.ndarray, *, n: int = 2000, seed: int = 0
) -> dict[str, float]:
    """Return mean(a - b) and its 95% percentile bootstrap interval over cases both scored."""
    both = np.isfinite(a) & np.isfinite(b)
    diff = (a - b)[both]
    if len(diff) < 2:
        return {"diff": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": len(diff)}
    rng = np.random.default_rng(seed)
    means = np.array([diff[rng.integers(0, len(diff), len(diff))].mean() for _ in range(n)])
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"diff": float(diff.mean()), "lo": float(lo), "hi": float(hi), "n": len(diff)}


def mean_std(values: list[float]) -> dict[str, float]:
    """Return mean, standard deviation (ddof 1; 0 for one value) and count of finite values."""
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if not len(v):
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
        "n": len(v),
    }
