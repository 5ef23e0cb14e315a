"""The cost planner (``vin.model.CostVIN``): exactly Dijkstra before training, positive costs
after, and an imitation signal that moves routes toward the drivers'."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cabbie.graph import grid_graph, shortest_path
from cabbie.graph import times_to as graph_times_to
from cabbie.grid import DIRECTION_OFFSETS, Grid
from cabbie.maps import TYPICAL_S
from cabbie.vin.demos import Demonstrations
from cabbie.vin.model import (
    COST_FEATURES,
    SOFT_EPS,
    SOFT_FLOOR,
    SOFT_TEMPERATURE,
    VINConfig,
    action_mask,
    make_model,
)
from cabbie.vin.rewards import RewardMaps, model_inputs
from cabbie.vin.route import Routes, plan_routes
from cabbie.vin.train import logits_for
from cabbie.vin.values import BIG, goal_mask, iterate_values, policy

ROWS, COLS = 9, 11
GRID = Grid(0.0, 0.0, 1.0, 1.0, rows=ROWS, cols=COLS)
CFG = VINConfig(planner="cost", k=200, shape=(ROWS, COLS))
#: Both planners on learned costs: hard backups in training ("cost") and soft ("soft").
CFGS = {p: VINConfig(planner=p, k=200, shape=(ROWS, COLS)) for p in ("cost", "soft")}


def times_to(tt: np.ndarray, dests: object = None) -> np.ndarray:
    """Shortest times to ``dests`` on one grid map ``tt[8, R, C]`` (``cabbie.graph``)."""
    return graph_times_to(grid_graph(*tt.shape[-2:]), tt, dests)  # type: ignore[arg-type]


def static_route(tt: np.ndarray, origin: int, dest: int) -> list[int]:
    """The fastest node sequence on one grid map ``tt[8, R, C]`` (``cabbie.graph``)."""
    return shortest_path(grid_graph(*tt.shape[-2:]), tt, origin, dest)


def _world(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A dense random map in seconds [8, R, C] (inf: not allowed) with a wall, and the mask."""
    rng = np.random.default_rng(seed)
    passable = np.ones((ROWS, COLS), dtype=bool)
    passable[1:7, 5] = False  # a wall: routes must go round it
    allowed = action_mask(torch.from_numpy(passable)).numpy()
    tt = np.where(allowed, rng.uniform(30, 300, (8, ROWS, COLS)), np.inf)
    return tt, allowed


def _inputs(tt: np.ndarray, allowed: np.ndarray) -> RewardMaps:
    """A cost planner's inputs for one day and one slot of ``tt``."""
    t = np.where(np.isfinite(tt), tt / TYPICAL_S, 0.0)[None, None].astype(np.float32)
    return RewardMaps(
        current=torch.from_numpy(t),
        predicted=torch.from_numpy(t.copy()),
        allowed=torch.from_numpy(allowed),
        grid=GRID,
        dest_reward=CFG.dest_reward,
        observed=torch.ones(1, 1, 8, ROWS, COLS),
        static=torch.zeros(8 * (COST_FEATURES - 1), ROWS, COLS),
    )


def _plan(
    model: torch.nn.Module, rewards: RewardMaps, tt: np.ndarray, o: np.ndarray, d: np.ndarray
) -> Routes:
    return plan_routes(
        model,
        rewards,
        np.where(np.isfinite(tt), tt, np.nan)[None, None],
        np.zeros(len(o), dtype=np.int64),
        np.zeros(len(o)),
        o,
        d,
        slot_s=1e9,  # one slot: no re-planning, the static problem Dijkstra solves
        first_slot_s=0.0,
        typical=np.full(8, TYPICAL_S),
    )


@pytest.mark.parametrize("kind", ["simple", "double"])
def test_values_at_initialisation_are_minus_the_dijkstra_times(kind: str) -> None:
    tt, allowed = _world(0)
    rewards = _inputs(tt, allowed)
    model = make_model(kind, CFG)
    dest = np.array([0, GRID.node(8, 10), GRID.node(4, 7)])
    cur, pred = model_inputs(
        rewards, np.zeros(3, dtype=np.int64), np.zeros(3, dtype=np.int64), dest
    )
    with torch.no_grad():
        _, v = model.values(model.costs(cur, pred), cur[:, -1:] > 0, rewards.allowed)
    want = times_to(tt, dest) / TYPICAL_S
    reach = np.isfinite(want)
    np.testing.assert_allclose(-v[:, 0].reshape(3, -1).numpy()[reach], want[reach], rtol=1e-5)


@pytest.mark.parametrize("planner", sorted(CFGS))
def test_routes_at_initialisation_are_dijkstras_routes(planner: str) -> None:
    tt, allowed = _world(1)
    rewards = _inputs(tt, allowed)
    rng = np.random.default_rng(3)
    nodes = np.flatnonzero(allowed.any(axis=0).ravel())
    o, d = rng.choice(nodes, 60), rng.choice(nodes, 60)
    routes = _plan(make_model("simple", CFGS[planner]), rewards, tt, o, d)
    assert routes.success.all()
    for path, a, b in zip(routes.nodes, o, d, strict=True):
        assert path == static_route(tt, int(a), int(b))


def test_a_paper_vin_at_its_initialisation_is_not_dijkstra() -> None:
    """Why the cost planner exists: eq. (12) rewards and a V that starts near 0 do not add up
    times along a path, so the paper's untrained VIN routes differently (the gap this closes)."""
    tt, allowed = _world(1)
    vin = make_model("simple", VINConfig(k=40))
    t = np.where(np.isfinite(tt), tt, np.nan)
    r = -(np.nan_to_num(t, nan=300.0) - 30.0) / 270.0
    rewards = _inputs(tt, allowed)
    rewards = RewardMaps(
        current=torch.from_numpy(np.where(allowed, r, -5.0)[None, None].astype(np.float32)),
        predicted=None,
        allowed=rewards.allowed,
        grid=GRID,
        dest_reward=10.0,
    )
    rng = np.random.default_rng(3)
    nodes = np.flatnonzero(allowed.any(axis=0).ravel())
    o, d = rng.choice(nodes, 60), rng.choice(nodes, 60)
    routes = _plan(vin, rewards, tt, o, d)
    same = [
        p == static_route(tt, int(a), int(b)) for p, a, b in zip(routes.nodes, o, d, strict=True)
    ]
    assert np.mean(same) < 0.9


@pytest.mark.parametrize("planner", sorted(CFGS))
def test_learned_costs_stay_positive_so_routes_cannot_loop(planner: str) -> None:
    tt, allowed = _world(2)
    rewards = _inputs(tt, allowed)
    rewards.static.uniform_(0, 5)  # type: ignore[union-attr]
    model = make_model("simple", CFGS[planner])
    with torch.no_grad():
        model.features.weight.normal_(0, 10.0)  # an extreme learned prior
    cur, _ = model_inputs(
        rewards, np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), np.array([0])
    )
    cost = model.costs(cur, None)
    assert bool((cost[0][torch.from_numpy(allowed)] > 0).all())
    rng = np.random.default_rng(4)
    nodes = np.flatnonzero(allowed.any(axis=0).ravel())
    o, d = rng.choice(nodes, 40), rng.choice(nodes, 40)
    routes = _plan(model, rewards, tt, o, d)
    assert routes.success.all()
    for path in routes.nodes:
        assert len(set(path)) == len(path)


@pytest.mark.parametrize("planner", sorted(CFGS))
def test_imitation_moves_the_cost_planner_toward_the_drivers(planner: str) -> None:
    """Drivers avoid a corridor that looks fast on the map (its cells carry a feature the
    planner can see): a few steps of training make the planner avoid it too, whether it learns
    through hard backups or through the soft (MaxEnt) route likelihood."""
    tt, allowed = _world(3)
    tt = np.where(np.isfinite(tt), 150.0 + tt / 3.0, np.inf)  # no ties between routes
    tt[:, 8, :] = np.where(np.isfinite(tt[:, 8, :]), 40.0, np.inf)  # a fast-looking bottom row
    rewards = _inputs(tt, allowed)
    trap = np.zeros((ROWS, COLS), dtype=np.float32)
    trap[8, :] = 1.0
    rewards.static[:8] = torch.from_numpy(trap)  # type: ignore[index]
    avoid = tt.copy()
    avoid[:, 8, :] = np.where(np.isfinite(avoid[:, 8, :]), 2000.0, np.inf)
    demos = _demos(avoid, allowed, dests=[GRID.node(8, 10), GRID.node(7, 0)])
    model = make_model("simple", CFGS[planner])
    opt = torch.optim.Adam(model.parameters(), lr=0.005)
    idx = np.arange(len(demos))
    model.train()
    for _ in range(200):
        loss = torch.nn.functional.cross_entropy(
            logits_for(model, rewards, demos, idx), torch.from_numpy(demos.action)
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    o, d = np.array([GRID.node(8, 0)]), np.array([GRID.node(8, 10)])
    before = _plan(make_model("simple", CFGS[planner]), rewards, tt, o, d).nodes[0]
    after = _plan(model, rewards, tt, o, d).nodes[0]
    rows_before = {divmod(n, COLS)[0] for n in before}
    assert rows_before == {8}  # Dijkstra on the map takes the corridor
    assert after == static_route(avoid, int(o[0]), int(d[0]))  # trained: the drivers' route


def _demos(tt: np.ndarray, allowed: np.ndarray, dests: list[int]) -> Demonstrations:
    """Demonstrations of drivers who take the fastest route on ``tt`` to each destination."""
    t = times_to(tt, dests)
    rows, cols, dest, act = [], [], [], []
    for k, g in enumerate(dests):
        for node in np.flatnonzero(np.isfinite(t[k])):
            if node == g:
                continue
            r, c = divmod(int(node), COLS)
            best = np.argmin(
                [
                    tt[a, r, c] + t[k, GRID.node(r + dr, c + dc)] if allowed[a, r, c] else np.inf
                    for a, (dr, dc) in enumerate(DIRECTION_OFFSETS.tolist())
                ]
            )
            rows.append(r)
            cols.append(c)
            dest.append(g)
            act.append(best)
    n = len(act)
    z = np.zeros(n, dtype=np.int64)
    return Demonstrations(
        day=z,
        slot=z,
        row=np.array(rows),
        col=np.array(cols),
        dest=np.array(dest),
        action=np.array(act, dtype=np.int64),
        role=np.full(n, "fit"),
    )


def test_the_soft_planner_learns_through_the_maxent_route_model() -> None:
    """In training mode the soft planner's move probabilities are the MaxEnt route model's
    soft policy of its costs (at the start: times in units of SOFT_TEMPERATURE typical moves),
    which is not the hard planner's argmax; in eval mode it ranks like the hard planner."""
    tt, allowed = _world(4)
    rewards = _inputs(tt, allowed)
    dests = [GRID.node(8, 10), GRID.node(0, 0)]
    demos = _demos(tt, allowed, dests=dests)
    idx = np.arange(len(demos))
    soft = make_model("simple", CFGS["soft"]).train()
    with torch.no_grad():
        got = torch.softmax(logits_for(soft, rewards, demos, idx), dim=1).numpy()
    t = np.where(allowed, tt / TYPICAL_S, 0.0)
    nats = np.maximum(t / SOFT_TEMPERATURE, SOFT_FLOOR + SOFT_EPS)
    cost = torch.from_numpy(np.where(allowed, nats, BIG)[None].repeat(2, 0).astype(np.float32))
    goal = goal_mask(torch.tensor(dests), ROWS, COLS)
    v, _ = iterate_values(cost, goal, temperature=1.0, iters=200, tol=1e-6)
    pi = policy(cost, v, goal, 1.0).numpy()
    which = np.array([dests.index(int(g)) for g in demos.dest])
    want = pi[which, :, demos.row, demos.col]
    np.testing.assert_allclose(got, want, atol=2e-3)
    assert float(want.max(axis=1).mean()) < 0.99  # soft: not a one-hot argmax
    hard = make_model("simple", CFGS["cost"]).eval()
    soft.eval()
    with torch.no_grad():
        a_soft = logits_for(soft, rewards, demos, idx).argmax(dim=1)
        a_hard = logits_for(hard, rewards, demos, idx).argmax(dim=1)
    assert bool((a_soft == a_hard).float().mean() > 0.99)


def test_soft_costs_keep_ranking_moves_by_time_however_low_the_learned_term() -> None:
    """However far the learned term pushes costs down (an extreme negative bias), moves of
    different times keep different costs (faster: cheaper), so hard routes never fall back on
    breaking exact ties by direction index; the learned term still lowers every cost."""
    tt, allowed = _world(2)
    rewards = _inputs(tt, allowed)
    model = make_model("simple", CFGS["soft"])
    cur, _ = model_inputs(
        rewards, np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), np.array([0])
    )
    ok = torch.from_numpy(allowed)
    with torch.no_grad():
        start = model.costs(cur, None)[0][ok]
        model.features.bias.fill_(-50.0)
        low = model.costs(cur, None)[0][ok]
    times = cur[0, :8][ok]
    assert bool((low < start).all())
    order = torch.argsort(times)
    faster, slower = times[order][:-1], times[order][1:]
    distinct = slower > faster * 1.01
    assert bool(distinct.any())
    assert bool((low[order][1:][distinct] > low[order][:-1][distinct]).all())
