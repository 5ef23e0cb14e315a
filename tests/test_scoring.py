"""Evaluation scoring: filled maps, route times, Dijkstra as a policy, routers, statistics."""

from __future__ import annotations

from collections.abc import Callable
from itertools import pairwise

import numpy as np
import pytest

from cabbie.evaluation.scoring import mean_std, paired_bootstrap, route_times
from cabbie.graph import grid_graph
from cabbie.graph import times_to as graph_times_to
from cabbie.grid import DIRECTION_STEPS
from cabbie.maps import fill_blanks
from cabbie.routing.routers import (
    CurrentDijkstra,
    Queries,
    RecordedDriver,
    States,
    TimeDependentOracle,
)
from conftest import make_known

R = C = 6


def times_to(tt: np.ndarray, dests: list[int]) -> np.ndarray:
    return graph_times_to(grid_graph(R, C), tt, dests)


def route_time(
    maps: np.ndarray, slot_of: Callable[[float], int], nodes: list[int], t0: float, cols: int
) -> float:
    """A plain reference: drive ``nodes`` from ``t0``, each move on its starting slot's map."""
    t = t0
    for a, b in pairwise(nodes):
        (ra, ca), (rb, cb) = divmod(a, cols), divmod(b, cols)
        t += float(maps[slot_of(t), DIRECTION_STEPS.index((rb - ra, cb - ca)), ra, ca])
    return t


def _maps(days: int = 2, slots: int = 3, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(30, 120, size=(days, slots, 8, R, C))


def _queries(origin: list[int], dest: list[int], day: list[int], t0: list[float]) -> Queries:
    n = len(origin)
    return Queries(
        origin=np.array(origin),
        dest=np.array(dest),
        day=np.array(day),
        slot=np.zeros(n, dtype=np.int64),
        t0=np.array(t0, dtype=np.float64),
    )


def test_fill_blanks_uses_history_then_direction_median_and_blocks_unvisited() -> None:
    ttm = np.full((3, 2, 8, R, C), np.nan)
    ttm[0, 0, 2, 1, 1], ttm[1, 0, 2, 1, 1] = 10.0, 30.0  # history of (slot 0, dir 2, cell 1,1)
    ttm[0, 1, 3, 2, 2] = 50.0
    allowed = np.ones((8, R, C), dtype=bool)
    allowed[:, 4, 4] = False
    out = fill_blanks(ttm, np.array([0, 1]), allowed)
    assert out[2, 0, 2, 1, 1] == 20.0  # day 2 blank -> median of days 0, 1
    assert out[0, 0, 2, 1, 1] == 10.0  # observed entries are kept
    assert out[2, 1, 3, 0, 0] == 50.0  # no history there -> the direction's median
    assert np.isinf(out[:, :, :, 4, 4]).all()
    assert np.isfinite(out[:, :, :, :4, :4]).all()


def test_route_times_match_the_reference_and_count_fallbacks() -> None:
    maps = _maps()
    rng = np.random.default_rng(1)
    paths, t0, day = [], [], []
    for _ in range(20):
        node, p = int(rng.integers(0, R * C)), []
        p.append(node)
        for _ in range(int(rng.integers(1, 9))):
            r, c = divmod(p[-1], C)
            opts = [
                (r + dr) * C + c + dc
                for dr, dc in DIRECTION_STEPS
                if 0 <= r + dr < R and 0 <= c + dc < C
            ]
            p.append(int(rng.choice(opts)))
        paths.append(np.array(p))
        t0.append(float(rng.uniform(0, 250)))
        day.append(int(rng.integers(0, 2)))
    ok = np.ones(20, dtype=bool)
    ok[3] = False
    kw = {"slot_start": 0.0, "slot_s": 100.0, "ok": ok}
    timed = route_times(maps, paths, np.array(day), np.array(t0), **kw)
    for i, p in enumerate(paths):
        if i == 3:
            assert np.isnan(timed.seconds[i])
            continue

        def slot_of(t: float) -> int:
            return int(min(max(t // 100, 0), 2))

        ref = route_time(maps[day[i]], slot_of, p.tolist(), t0[i], C) - t0[i]
        assert timed.seconds[i] == pytest.approx(ref)
    fixed = route_times(
        maps, paths, np.array(day), np.array(t0), fixed_slot=np.zeros(20, int), **kw
    )
    ref0 = route_time(maps[day[0], :1], lambda _t: 0, paths[0].tolist(), 0.0, C)
    assert fixed.seconds[0] == pytest.approx(ref0)
    holes = maps.copy()
    holes[:, :, :, 0, :] = np.nan  # every move leaving row 0 falls back
    fb = route_times(holes, paths, np.array(day), np.array(t0), backup=maps, **kw)
    assert np.allclose(fb.seconds[ok], timed.seconds[ok])
    leaving_row0 = sum(int(np.sum(p[:-1] // C == 0)) for i, p in enumerate(paths) if ok[i])
    assert fb.fallback_moves == leaving_row0 and fb.moves == sum(
        len(p) - 1 for p in np.array(paths, dtype=object)[ok]
    )


def test_a_move_with_no_time_makes_the_route_infinite_not_an_error() -> None:
    maps = _maps(days=1, slots=2)
    maps[:, :, :, 0, 1] = np.inf  # leaving cell (0, 1) is impossible
    paths = [np.array([0, 1, 2, 3]), np.array([6, 7, 8])]
    ok = np.ones(2, dtype=bool)
    t = route_times(maps, paths, np.zeros(2, int), np.zeros(2), slot_start=0.0, slot_s=50.0, ok=ok)
    assert np.isinf(t.seconds[0]) and np.isfinite(t.seconds[1]) and t.moves == 5


def test_dijkstra_policy_ranks_its_own_route_first() -> None:
    maps = _maps(days=1, slots=1)
    allowed = np.ones((8, R, C), dtype=bool)
    dest = 5 * C + 5
    to = times_to(maps[0, 0], [dest])[0]
    rows, cols, best, worst = [], [], [], []
    for node in range(R * C - 1):
        if node == dest:
            continue
        r, c = divmod(node, C)
        q = []
        for a, (dr, dc) in enumerate(DIRECTION_STEPS):
            ok = 0 <= r + dr < R and 0 <= c + dc < C
            q.append(maps[0, 0, a, r, c] + to[(r + dr) * C + c + dc] if ok else np.inf)
        rows.append(r)
        cols.append(c)
        best.append(int(np.argmin(q)))
        worst.append(int(np.argsort(q)[1]))
    n = len(rows)
    zero = np.zeros(n, dtype=np.int64)
    states = States(zero, zero, np.array(rows), np.array(cols), np.full(n, dest))
    top = CurrentDijkstra().rank(states, make_known(maps, allowed=allowed), 2)
    assert top.shape == (n, 2)
    assert (top[:, 0] == best).all() and (top[:, 1] == worst).all()


def test_static_dijkstra_is_optimal_on_its_map_and_the_oracle_on_changing_maps() -> None:
    maps = _maps(days=1, slots=3, seed=3)
    maps[0, 1:] *= 3.0  # later slots are slow: planning on slot 0 underestimates
    origins, dests = [0, 7, 30, 12], [35, 28, 5, 23]
    cases = _queries(origins, dests, [0] * 4, [0.0] * 4)
    known = make_known(maps, slot_s=100.0)
    static = CurrentDijkstra().plan(cases, known)
    oracle = TimeDependentOracle(maps).plan(cases, known)
    ok = np.ones(4, dtype=bool)
    kw = {"slot_start": 0.0, "slot_s": 100.0, "ok": ok}
    t_fixed = route_times(maps, static, cases.day, cases.t0, fixed_slot=cases.slot, **kw)
    best = [times_to(maps[0, 0], [d])[0][o] for o, d in zip(origins, dests, strict=True)]
    assert np.allclose(t_fixed.seconds, best)
    t_static = route_times(maps, static, cases.day, cases.t0, **kw).seconds
    t_oracle = route_times(maps, oracle, cases.day, cases.t0, **kw).seconds
    assert np.all(t_oracle <= t_static + 1e-9) and np.all(
        [p[-1] == d for p, d in zip(oracle, dests, strict=True)]
    )
    recorded = [np.array([o, d]) for o, d in zip(origins, dests, strict=True)]
    assert RecordedDriver(recorded).plan(cases, known) is recorded
    assert TimeDependentOracle(maps).rank(States(*[np.zeros(1, int)] * 5), known, 2) is None


def test_paired_bootstrap_and_mean_std() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(0.2, 0.05, 500)
    b = a - 0.03 + rng.normal(0, 0.01, 500)
    b[:10] = np.nan
    ci = paired_bootstrap(a, b)
    assert ci["n"] == 490 and ci["lo"] < 0.03 < ci["hi"] and ci["hi"] - ci["lo"] < 0.01
    same = paired_bootstrap(a, a)
    assert same["diff"] == 0 and same["lo"] == 0 == same["hi"]
    assert mean_std([0.1, 0.3, float("nan")]) == {
        "mean": pytest.approx(0.2),
        "std": pytest.approx(np.sqrt(0.02)),
        "n": 2,
    }
