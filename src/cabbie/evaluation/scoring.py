"""How routes are timed and compared: route times, statistics over cases and seeds.

Every route is timed on maps filled one way (``routing.fill.fill_blanks``), the same for every
router.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cabbie.grid import direction_of
from cabbie.maps import slot_of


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
        (ra, ca), (rb, cb) = np.divmod(a[act], cols), np.divmod(b[act], cols)
        d = direction_of(np.clip(rb - ra, -1, 1), np.clip(cb - ca, -1, 1))
        if fixed_slot is not None:
            s = fixed_slot[act]
        else:
            # A route that took a move with no time (inf) has no slot left: read slot 0's map.
            s = slot_of(clock[act], first_s=slot_start, slot_s=slot_s, n_slots=n_slots)
        w = primary[day[act], s, d, ra, ca]
        if backup is not None:
            miss = ~np.isfinite(w)
            fallback += int(miss.sum())
            w = np.where(miss, backup[day[act], s, d, ra, ca], w)
        moves += len(act)
        clock[act] += w
    sec = np.where(ok, clock - t0, np.nan)
    return Timed(sec, fallback, moves)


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
