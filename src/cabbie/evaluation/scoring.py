"""How routes are timed and compared: route times, blocked moves, statistics over cases and seeds.

Every route is timed on maps filled one way (``maps.fill_blanks``), the same for every
router.

**Blocked moves.** A route that takes a blocked move is not a route: in the time-dependent
metrics it is a failed route (``Timed.seconds`` NaN, ``Timed.blocked`` True), never timed on a
fallback map. Which moves are blocked is the harness's rule (``evaluation.harness``):

- *with truth* (the built-in city): a move whose true entry is not finite (the simulator writes
  NaN exactly where a move is impossible: a river, a palace, the map's edge) on a day the truth
  covers; the harness's ``score`` map has inf there, so the oracle never takes one.
- *without truth*: a move (direction, row, col) with no finite entry in the run's GPS maps on
  any day and slot: no driver was ever seen making it (``never_seen``).

What still falls back (``Timed.fallback_moves``): a move whose primary entry is not finite and
which is not blocked. With truth that is only a move on a day the truth does not cover (none on
the built-in city, whose truth has every day of the GPS maps); without truth the GPS maps are
the primary maps and nothing falls back. The eq. (14) metric (the departure slot's own GPS map
for every move) is the paper's and knows no blocked moves.

**Distribution** (``regret_stats``): mean, median, p90, p99 and the share above 25% of the
regrets of the routes that were scored (successful, not blocked); ``revisits`` flags routes
that enter a cell twice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cabbie.graph import grid_graph, time_routes

#: A route's regret counts as large above this (share of routes > 25% slower than the oracle).
LARGE_REGRET = 0.25
#: A route *wanders* when it takes more moves than the oracle's route by this share plus
#: ``WANDER_MOVES`` (a detour near the destination, a loop round a block).
WANDER_SHARE, WANDER_MOVES = 0.2, 2
#: A route that does not wander takes a *wrong corridor* when one of its cells lies farther
#: than this many cells (Chebyshev) from every cell of the oracle's route; else it is *near*
#: the oracle's (the same corridor, other cells or timing).
CORRIDOR_CELLS = 1
#: The causes a successful route's regret is put down to (``route_causes``), in report order.
CAUSES = ("wander", "corridor", "near")


@dataclass
class Timed:
    """Arrival times of routes, which took a blocked move, how many moves fell back."""

    seconds: np.ndarray  # travel time; NaN for failed and blocked routes
    blocked: np.ndarray  # bool: the route (one that reached) took a blocked move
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
    blocked: np.ndarray | None = None,
) -> Timed:
    """Time every route ``paths[i]`` from ``t0[i]`` on ``primary[day, slot, dir, row, col]``
    (``graph.time_routes``, the one timing rule): each move on the slot in which it starts, or
    on ``fixed_slot[i]`` (eq. 14); a move where ``blocked`` is True stops its route (flagged,
    NaN); elsewhere a move ``primary`` has no time for takes ``backup``'s (counted). Routes with
    ``ok[i]`` false get NaN and are never flagged. Returns the ``Timed`` routes."""
    g = grid_graph(*primary.shape[-2:])
    t = time_routes(
        g,
        primary,
        paths,
        day,
        t0,
        slot_start=slot_start,
        slot_s=slot_s,
        fixed_slot=fixed_slot,
        backup=backup,
        blocked=blocked,
        ok=ok,
    )
    return Timed(t.eta, t.blocked, int(t.fallback.sum()), t.moves)


def reaches(paths: list[np.ndarray], dest: np.ndarray, cap: int) -> np.ndarray:
    """Return per route whether it ends at its destination within ``cap`` moves."""
    return np.array(
        [len(p) > 0 and p[-1] == d and len(p) - 1 <= cap for p, d in zip(paths, dest, strict=True)],
        dtype=bool,
    )


def revisits(paths: list[np.ndarray]) -> np.ndarray:
    """Return per route whether it enters some cell more than once."""
    return np.array([len(np.unique(p)) < len(p) for p in paths], dtype=bool)


def route_causes(paths: list[np.ndarray], oracle: list[np.ndarray], cols: int) -> np.ndarray:
    """Return per case the cause of a route's regret against the oracle's route: "wander",
    "corridor" or "near" (see ``CAUSES``; "" where either route is empty)."""
    out = np.full(len(paths), "", dtype=object)
    for i, (p, o) in enumerate(zip(paths, oracle, strict=True)):
        if not len(p) or not len(o):
            continue
        if len(p) > len(o) * (1 + WANDER_SHARE) + WANDER_MOVES:
            out[i] = "wander"
            continue
        pr, pc = np.divmod(np.asarray(p), cols)
        orr, oc = np.divmod(np.asarray(o), cols)
        gap = np.maximum(np.abs(pr[:, None] - orr[None]), np.abs(pc[:, None] - oc[None]))
        out[i] = "corridor" if int(gap.min(axis=1).max()) > CORRIDOR_CELLS else "near"
    return out.astype(str)


def regret_causes(regret: np.ndarray, cause: np.ndarray) -> dict[str, float]:
    """Return, over the routes scored (finite regret), each cause's share of routes
    (``<cause>``) and its part of the mean regret (``regret_<cause>``: the causes' parts add
    up to the mean); NaN for each when no route was scored."""
    ok = np.isfinite(regret)
    n = int(ok.sum())
    out: dict[str, float] = {}
    for c in CAUSES:
        sel = ok & (cause == c)
        out[c] = float(sel.sum() / n) if n else float("nan")
        out[f"regret_{c}"] = float(regret[sel].sum() / n) if n else float("nan")
    return out


def regret_stats(regret: np.ndarray) -> dict[str, float]:
    """Return mean, median, p90, p99 and the share above ``LARGE_REGRET`` of the finite values
    of ``regret`` (the routes scored); NaN for each when there is none."""
    v = regret[np.isfinite(regret)]
    if not len(v):
        return dict.fromkeys(
            ("regret", "regret_median", "regret_p90", "regret_p99", "regret_over_25"), np.nan
        )
    median, p90, p99 = np.percentile(v, [50, 90, 99])
    return {
        "regret": float(v.mean()),
        "regret_median": float(median),
        "regret_p90": float(p90),
        "regret_p99": float(p99),
        "regret_over_25": float(np.mean(v > LARGE_REGRET)),
    }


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
