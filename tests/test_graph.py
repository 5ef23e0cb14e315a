"""cabbie.graph: one graph, its kernels checked against a plain reference search; the grid and a
road-like graph (parallel edges, any out-degree) through the same code."""

from __future__ import annotations

import heapq

import numpy as np
import pytest

from cabbie.graph import (  # the private kernels: the compiled and the old backtracking
    Graph,
    _backtrack,
    _td_dijkstra,
    from_edges,
    grid_graph,
    rank_actions,
    shortest_path,
    td_plan,
    time_routes,
    times_to,
)
from cabbie.grid import DIRECTION_NAMES


def _maps(rng: np.random.Generator, slots: int, rows: int, cols: int) -> np.ndarray:
    m = rng.uniform(50, 150, (slots, 8, rows, cols))
    m[:, :, 1, 1] = np.inf  # a blocked cell cannot be left ...
    m[:, 4, 0, 1] = np.inf  # ... nor entered (S from (0, 1), etc.)
    return m


def _reference(
    g: Graph, costs: np.ndarray, slot_start: float, slot_s: float, o: int, d: int, t0: float
) -> float:
    """Plain label-setting Dijkstra on arrival times over the edge list (no numba, no CSR)."""
    flat = g.flat(costs)
    n_slots = flat.shape[0]
    best = {o: t0}
    heap = [(t0, o)]
    done: set[int] = set()
    while heap:
        t, v = heapq.heappop(heap)
        if v in done:
            continue
        done.add(v)
        if v == d:
            return t
        s = int(min(max((t - slot_start) // slot_s, 0), n_slots - 1))
        for e in np.flatnonzero((g.src == v) & (g.dst >= 0)):
            w = flat[s, e]
            if np.isfinite(w) and t + w < best.get(int(g.dst[e]), np.inf):
                best[int(g.dst[e])] = t + w
                heapq.heappush(heap, (t + w, int(g.dst[e])))
    return np.inf


def test_the_grid_graph_numbers_edges_as_the_maps_lay_out_moves() -> None:
    g = grid_graph(3, 4)
    assert g.n_nodes == 12 and g.n_edges == 8 * 12 and g.edge_shape == (8, 3, 4)
    e = DIRECTION_NAMES.index("E") * 12 + 5  # east out of (1, 1)
    assert g.src[e] == 5 and g.dst[e] == 6 and g.actions[5, DIRECTION_NAMES.index("E")] == e
    north_of_top = DIRECTION_NAMES.index("N") * 12 + 2
    assert g.dst[north_of_top] == -1 and g.actions[2, 0] == -1  # off the map: no edge
    maps = np.arange(2 * 8 * 12.0).reshape(2, 8, 3, 4)
    assert np.shares_memory(g.flat(maps), maps) and g.flat(maps)[1, e] == maps[1, 2, 1, 1]


def test_static_route_is_optimal_and_avoids_blocked_moves() -> None:
    rng = np.random.default_rng(0)
    m = _maps(rng, 1, 5, 5)
    g = grid_graph(5, 5)
    t = times_to(g, m[0])  # [dest, node]
    for o, d in ((0, 24), (20, 4), (12, 3)):
        path = shortest_path(g, m[0], o, d)
        assert path[0] == o and path[-1] == d
        timed = time_routes(g, m[None], [np.array(path)], [0], [0.0], slot_start=0.0, slot_s=1e9)
        assert timed.eta[0] == pytest.approx(t[d, o])  # the path realises the shortest time
        assert t[d, o] == pytest.approx(_reference(g, m, 0.0, 1e9, o, d, 0.0))
        assert 6 not in path[1:]  # never routed through the cell that cannot be left


def test_compiled_td_planner_matches_the_reference_search_and_beats_static() -> None:
    rng = np.random.default_rng(2)
    slots, rows, cols = 4, 6, 7
    maps = _maps(rng, slots, rows, cols)
    g = grid_graph(rows, cols)
    starts, dests = np.array([0, 5, 40, 13]), np.array([41, 36, 2, 29])
    t0 = np.array([1000.0, 1150.0, 1300.0, 900.0])
    plans = td_plan(g, maps[None], np.zeros(4, np.int64), 1000.0, 200.0, starts, t0, dests)
    timed = time_routes(g, maps[None], plans, np.zeros(4, int), t0, slot_start=1000.0, slot_s=200.0)
    for i, (p, o, d) in enumerate(zip(plans, starts, dests, strict=True)):
        ref = _reference(g, maps, 1000.0, 200.0, int(o), int(d), float(t0[i]))
        assert p[0] == o and p[-1] == d
        assert t0[i] + timed.eta[i] == pytest.approx(ref)
        static = shortest_path(g, maps[int(np.clip((t0[i] - 1000) // 200, 0, 3))], int(o), int(d))
        st = time_routes(g, maps[None], [np.array(static)], [0], [t0[i]], slot_start=1000.0,
                         slot_s=200.0)  # fmt: skip
        assert timed.eta[i] <= st.eta[0] + 1e-9  # anticipating change never loses


def test_a_road_graph_with_parallel_edges_and_any_degree_uses_the_same_kernels() -> None:
    # 0 -> 1 by two parallel edges (slow e0, fast e1), 1 -> 2, 0 -> 2 direct, 2 -> 3; node 0
    # has out-degree 3, node 3 none.
    src, dst = [0, 0, 1, 0, 2], [1, 1, 2, 2, 3]
    g = from_edges(src, dst, 4)
    assert g.actions.shape == (4, 3) and g.actions[0].tolist() == [0, 1, 3]
    assert g.actions[3].tolist() == [-1, -1, -1] and g.edge_shape == (5,)
    # slot 0: the direct edge is slow; slot 1 (from 100 s): it is fast.
    costs = np.array([[50.0, 10.0, 10.0, 100.0, 5.0], [50.0, 10.0, 10.0, 1.0, 5.0]])
    assert times_to(g, costs[0], [3])[0].tolist() == [25.0, 15.0, 5.0, 0.0]
    assert shortest_path(g, costs[0], 0, 3) == [0, 1, 2, 3]
    p = td_plan(g, costs[None], np.zeros(2, np.int64), 0.0, 100.0, np.array([0, 0]),
                np.array([0.0, 95.0]), np.array([3, 3]))  # fmt: skip
    assert p[0].tolist() == [0, 1, 2, 3]  # leaves at 0: via the parallel fast edge
    assert p[1].tolist() == [0, 1, 2, 3]  # at 95 s the direct edge is still slot 0's
    late = td_plan(g, costs[None], np.zeros(1, np.int64), 0.0, 100.0, np.array([0]),
                   np.array([100.0]), np.array([3]))  # fmt: skip
    assert late[0].tolist() == [0, 2, 3]  # from 100 s the direct edge is fast
    t = time_routes(g, costs[None], [np.array([0, 1, 2, 3])], [0], [0.0], slot_start=0.0,
                    slot_s=100.0)  # fmt: skip
    assert t.edge[0].tolist() == [1, 2, 4] and t.eta.tolist() == [25.0]  # the cheaper parallel
    ranks = rank_actions(g, costs[None], np.array([0]), np.array([0]), np.array([0]),
                         np.array([3]), 3)  # fmt: skip
    assert ranks[0].tolist() == [1, 0, 2]  # fast parallel (25), slow parallel (65), direct (105)
    with pytest.raises(ValueError, match="outside"):
        from_edges([0], [7], 4)


def test_time_routes_times_each_move_in_the_slot_it_starts_in() -> None:
    maps = np.zeros((1, 3, 8, 1, 3))
    e = DIRECTION_NAMES.index("E")
    maps[0, 0, e] = 700.0  # slot 0 (starting at 0 s, 1,000 s long): 700 s a move east
    maps[0, 1, e] = 50.0  # slot 1: 50 s
    g = grid_graph(1, 3)
    t = time_routes(g, maps, [np.array([0, 1, 2]), np.array([1])], np.zeros(2, int),
                    np.zeros(2), slot_start=0.0, slot_s=1000.0)  # fmt: skip
    # The first move starts at 0 (slot 0, 700 s), the second at 700 (slot 0 still: 700 s).
    assert t.eta.tolist() == [1400.0, 0.0] and t.moves == 2
    assert t.slot[0].tolist() == [0, 0] and (t.edge[0] // 3).tolist() == [e, e]
    # From 400 s the second move starts at 1,100 s, in slot 1 (50 s).
    t = time_routes(g, maps, [np.array([0, 1, 2])], np.zeros(1, int), np.array([400.0]),
                    slot_start=0.0, slot_s=1000.0)  # fmt: skip
    assert t.slot[0].tolist() == [0, 1] and t.eta.tolist() == [750.0]
    # eq. (14): every move on the departure slot's map.
    t = time_routes(g, maps, [np.array([0, 1, 2])], [0], [400.0], slot_start=0.0,
                    slot_s=1000.0, fixed_slot=[1])  # fmt: skip
    assert t.eta.tolist() == [100.0]


def test_time_routes_clips_slots_and_reads_slot_0_after_a_move_with_no_time() -> None:
    maps = np.full((2, 3, 8, 1, 4), 10.0)
    e = DIRECTION_NAMES.index("E")
    maps[1, :, e] = [[[100.0, 200.0, 300.0, 400.0]]] * 3  # day 1: per cell
    maps[1, 2, e, 0, 1] = 900.0  # the last slot
    maps[0, 0, e, 0, 1] = np.inf  # day 0: no time for the move out of cell 1
    path = np.array([0, 1, 2, 3])
    g = grid_graph(1, 4)
    kw = {"slot_start": 2000.0, "slot_s": 1000.0}
    # Slots of 1,000 s from 2,000 s. Before the first slot, every move reads slot 0.
    t = time_routes(g, maps, [path], np.array([1]), np.array([-5000.0]), **kw)
    assert t.slot[0].tolist() == [0, 0, 0] and t.eta.tolist() == [600.0]
    # From 4,900 s (slot 2) the clock passes the last slot's end (5,000 s): clipped to slot 2.
    t = time_routes(g, maps, [path], np.array([1]), np.array([4900.0]), **kw)
    assert t.slot[0].tolist() == [2, 2, 2] and t.eta.tolist() == [1300.0]
    # A move with no time makes the clock infinite: the moves after it read slot 0.
    t = time_routes(g, maps, [path, path[:2]], np.array([0, 0]), np.array([2000.0] * 2), **kw)
    assert t.seconds[0].tolist() == [10.0, np.inf, 10.0] and t.slot[0].tolist() == [0, 0, 0]
    assert t.eta.tolist() == [np.inf, 10.0]
    assert t.edge[1].tolist() == [e * 4, -1, -1] and np.isnan(t.seconds[1, 1:]).all()


def test_time_routes_stops_at_blocked_moves_and_falls_back_elsewhere() -> None:
    maps = np.full((1, 1, 8, 1, 4), 10.0)
    e = DIRECTION_NAMES.index("E")
    maps[0, 0, e, 0, 1] = np.nan  # no primary time out of cell 1: the backup's 99 s
    backup = np.full_like(maps, 99.0)
    blocked = np.zeros(maps.shape, dtype=bool)
    blocked[0, 0, e, 0, 2] = True  # the move out of cell 2 is blocked
    g = grid_graph(1, 4)
    routes = [np.array([0, 1, 2]), np.array([0, 1, 2, 3]), np.array([0, 1])]
    t = time_routes(g, maps, routes, [0] * 3, [0.0] * 3, slot_start=0.0, slot_s=60.0,
                    backup=backup, blocked=blocked, ok=np.array([True, True, False]))  # fmt: skip
    assert t.eta[0] == 109.0 and t.fallback[0].tolist() == [False, True, False]
    assert t.blocked.tolist() == [False, True, False] and np.isnan(t.eta[1])
    assert np.isnan(t.eta[2]) and not t.blocked[2]  # not ok: not timed, not flagged
    assert t.moves == 4  # 2 + 2 before the blocked move


def test_rank_actions_orders_moves_by_time_plus_time_to_go() -> None:
    rng = np.random.default_rng(3)
    m = _maps(rng, 1, 4, 5)[None]  # [day, slot, 8, R, C]
    g = grid_graph(4, 5)
    node, dest = np.array([0, 7, 13]), np.array([19, 0, 2])
    top = rank_actions(g, m, np.zeros(3, int), np.zeros(3, int), node, dest, 3)
    to = times_to(g, m[0, 0], dest)
    for i in range(3):
        q = [m[0, 0].reshape(-1)[e] + to[i, g.dst[e]] if e >= 0 else np.inf
             for e in g.actions[node[i]]]  # fmt: skip
        assert top[i].tolist() == np.argsort(q, kind="stable")[:3].tolist()
    allowed = np.ones(m.shape[2:], dtype=bool)
    allowed[top[0, 0], 0, 0] = False  # forbid the best first move from node 0
    again = rank_actions(g, m, np.zeros(1, int), np.zeros(1, int), node[:1], dest[:1], 1, allowed)
    assert again[0, 0] == top[0, 1]


def _python_backtrack(pred: np.ndarray, start: np.ndarray, goal: np.ndarray) -> list[list[int]]:
    """The backtracking td_plan ran in Python before it was compiled (the reference)."""
    paths = []
    for i in range(len(start)):
        v = int(goal[i])
        seq = [v]
        while v != start[i] and pred[i, v] >= 0 and len(seq) <= pred.shape[1]:
            v = int(pred[i, v])
            seq.append(v)
        paths.append(seq[::-1] if v == start[i] else [int(start[i])])
    return paths


@pytest.mark.parametrize("seed", range(6))
def test_compiled_backtracking_returns_the_python_loops_routes(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows, cols, slots, n = int(rng.integers(3, 12)), int(rng.integers(3, 12)), 3, 300
    maps = rng.uniform(20, 200, (2, slots, 8, rows, cols))
    maps[rng.random(maps.shape) < rng.uniform(0.1, 0.6)] = np.inf  # unreachable places too
    g = grid_graph(rows, cols)
    which = rng.integers(0, 2, n)
    start, goal = rng.integers(0, rows * cols, n), rng.integers(0, rows * cols, n)
    goal[:5] = start[:5]  # trips that are already there
    maps[..., 0, 0] = np.inf  # cell 0 cannot be left: trips from it reach nothing
    start[5:10], goal[5:10] = 0, rows * cols - 1
    t0 = rng.uniform(0, 600, n)
    seeds, sigma = rng.integers(0, 2**31, n), float(rng.choice([0.0, 0.3]))
    flat = np.ascontiguousarray(g.flat(maps)).reshape(-1)
    pred = _td_dijkstra(flat, slots, g.n_edges, g.actions, g.dst, 0.0, 200.0, which, start, t0,
                        goal, seeds, sigma)  # fmt: skip
    old = _python_backtrack(pred, start, goal)
    new = td_plan(g, maps, which, 0.0, 200.0, start, t0, goal, seeds, sigma)
    assert [p.tolist() for p in new] == old
    assert all(p.dtype == np.int64 for p in new)
    unreached = [i for i, p in enumerate(old) if p[-1] != goal[i]]
    assert unreached and all(old[i] == [start[i]] for i in unreached)  # the case is exercised
    # a pred chain that never reaches the start (a cycle) stops at the node cap, as before
    cyc = np.full((1, 4), -1, dtype=np.int64)
    cyc[0, 3], cyc[0, 2], cyc[0, 1] = 2, 1, 2
    got = _backtrack(cyc, np.array([0]), np.array([3]))
    assert got[0][got[1][0] : got[1][1]].tolist() == [0] == _python_backtrack(cyc, [0], [3])[0]


def test_td_plan_of_no_trips_is_no_routes() -> None:
    g = grid_graph(3, 3)
    none = np.zeros(0, np.int64)
    assert td_plan(g, np.ones((1, 1, 8, 3, 3)), none, 0.0, 1.0, none, np.zeros(0), none) == []
