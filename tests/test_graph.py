from __future__ import annotations

import numpy as np
import pytest

from cabbie.routing.graph import route_time, static_route, td_route, times_to
from cabbie.routing.td import td_plan


def _maps(rng: np.random.Generator, slots: int, rows: int, cols: int) -> np.ndarray:
    m = rng.uniform(50, 150, (slots, 8, rows, cols))
    m[:, :, 1, 1] = np.inf  # a blocked cell cannot be left ...
    m[:, 4, 0, 1] = np.inf  # ... nor entered (S from (0, 1), etc.)
    return m


def test_static_route_is_optimal_and_avoids_blocked_moves() -> None:
    rng = np.random.default_rng(0)
    m = _maps(rng, 1, 5, 5)[0]
    t = times_to(m)  # [dest, node]
    for o, d in ((0, 24), (20, 4), (12, 3)):
        path = static_route(m, o, d)
        assert path[0] == o and path[-1] == d
        cost = route_time(m[None], lambda _t: 0, path, 0.0, 5)
        assert cost == pytest.approx(t[d, o])  # the path realises the shortest time
        assert 6 not in path[1:]  # never routed through the cell that cannot be left


def test_td_route_equals_static_on_constant_maps_and_anticipates_change() -> None:
    rng = np.random.default_rng(1)
    m = _maps(rng, 1, 4, 6)[0]
    const = np.stack([m, m, m])
    _path, arrive = td_route(const, lambda t: min(int(t // 100), 2), 0, 23, 0.0)
    assert arrive == pytest.approx(times_to(m)[23, 0])
    # Make the static optimum's second half very slow from slot 1 on: the time-dependent route
    # must be no slower than the static one, scored on the changing maps.
    slow = const.copy()
    static = static_route(m, 0, 23)
    for a in static[len(static) // 2 :]:
        slow[1:, :, a // 6, a % 6] *= 5

    def slot_of(t: float) -> int:
        return min(int(t // 100), 2)

    td_path, td_arrive = td_route(slow, slot_of, 0, 23, 0.0)
    assert td_arrive <= route_time(slow, slot_of, static, 0.0, 6)
    assert td_arrive == pytest.approx(route_time(slow, slot_of, td_path, 0.0, 6))


def test_compiled_planner_matches_the_reference_search() -> None:
    rng = np.random.default_rng(2)
    slots, rows, cols = 4, 6, 7
    maps = _maps(rng, slots, rows, cols)

    def slot_of(t: float) -> int:
        return int(np.clip((t - 1000) // 200, 0, slots - 1))

    starts = np.array([0, 5, 40, 13])
    dests = np.array([41, 36, 2, 29])
    t0 = np.array([1000.0, 1150.0, 1300.0, 900.0])
    plans = td_plan(
        maps[None],
        np.zeros(4, dtype=np.int64),
        1000.0,
        200,
        starts,
        t0,
        dests,
        np.zeros(4, dtype=np.int64),
        0.0,
    )
    for p, o, d, t in zip(plans, starts, dests, t0, strict=True):
        _, ref = td_route(maps, slot_of, int(o), int(d), float(t))
        assert p[0] == o and p[-1] == d
        assert route_time(maps, slot_of, [int(v) for v in p], float(t), cols) == pytest.approx(ref)
