"""The MaxEnt IRL baseline: soft value iteration, learned costs, safe weights, the router."""

from __future__ import annotations

import itertools
import json
import pickle
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.errors import CabbieError
from cabbie.graph import grid_graph, shortest_path
from cabbie.graph import times_to as graph_times_to
from cabbie.grid import DIRECTION_STEPS, Grid, direction_of
from cabbie.known import build_known
from cabbie.maps import TrafficMaps
from cabbie.maxent.model import MaxEntConfig, MaxEntCost, MaxEntError, load_weights, save_weights
from cabbie.maxent.train import (
    MaxEntStage,
    load_model,
    train_maxent,
)
from cabbie.routing.routers import ROUTERS, MaxEntRouter, Queries, Setting, States, maxent_routers
from cabbie.run import Run
from cabbie.specs import MaxEntSpec
from cabbie.stages import is_done
from cabbie.vin.values import (
    BIG,
    goal_mask,
    iterate_values,
    rank_actions,
    soft_backup,
    soft_values,
)
from conftest import make_known

ROWS, COLS = 5, 7
START, GOAL = (2, 0), (2, 6)
CORRIDOR = {(2, c) for c in range(1, 6)}  # row 2: fast on the GPS map, never driven along
NORTH = [(2, 0), (1, 1), (0, 2), (0, 3), (0, 4), (1, 5), (2, 6)]
SLOT0_S = 8 * 3600


def times_to(tt: np.ndarray, dests: object = None) -> np.ndarray:
    """Shortest times to ``dests`` on one grid map ``tt[8, R, C]`` (``cabbie.graph``)."""
    return graph_times_to(grid_graph(*tt.shape[-2:]), tt, dests)  # type: ignore[arg-type]


def static_route(tt: np.ndarray, origin: int, dest: int) -> list[int]:
    """The fastest node sequence on one grid map ``tt[8, R, C]`` (``cabbie.graph``)."""
    return shortest_path(grid_graph(*tt.shape[-2:]), tt, origin, dest)


def _map() -> np.ndarray:
    """Return [8, R, C]: 40 s a straight move, 56 s a diagonal, 10 s east or west in row 2."""
    tt = np.where(np.abs(np.array(DIRECTION_STEPS)).sum(axis=1) == 2, 56.0, 40.0)
    out = np.broadcast_to(tt[:, None, None], (8, ROWS, COLS)).copy()
    out[[2, 6], 2, :] = 10.0
    return np.where(Grid(0, 0, 1, 1, rows=ROWS, cols=COLS).valid_moves(), out, np.nan)


def _trips(main: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """Return the drivers' routes of one day: ``main`` six times, and routes across row 2."""
    across = [[(r, c) for r in range(ROWS)] for c in range(1, 6)]
    return [main] * 6 + across + [p[::-1] for p in across]


def _write_run(root: Path, days: int = 5, val_route: list[tuple[int, int]] = NORTH) -> Path:
    """Write a hand-made run: maps, trips, demonstrations and a split (3 fit, 1 val, 1 test);
    the drivers avoid the corridor (``val_route`` on the validation day)."""
    grid = Grid(116.0, 39.0, 116.07, 39.05, rows=ROWS, cols=COLS)
    ttm = np.broadcast_to(_map(), (days, 2, 8, ROWS, COLS)).astype(np.float32)
    dates = np.datetime64("2024-03-04") + np.arange(days)
    TrafficMaps(
        ttm=ttm,
        count=np.isfinite(ttm).astype(np.int32),
        day=dates,
        slot_start=np.array([SLOT0_S, SLOT0_S + 1200]),
        grid=grid,
        slot_s=1200,
        tz="Asia/Shanghai",
        stat="mean",
    ).save(root / "ttm.npz")
    trips, demos = [], []
    for d in range(days):
        for path in _trips(val_route if d == 3 else NORTH):
            tid = len(trips)
            trips.append({"trip_id": tid, "vehicle_id": f"v{tid % 4}", "day": dates[d].item()})
            (dr, dc) = path[-1]
            for step, ((r0, c0), (r1, c1)) in enumerate(itertools.pairwise(path)):
                a = int(direction_of(r1 - r0, c1 - c0))
                demos.append(
                    {"trip_id": tid, "step": step, "day": dates[d].item(), "slot": 1, "row": r0}
                    | {"col": c0, "dest_row": dr, "dest_col": dc, "action": a}
                )
    pq.write_table(pa.Table.from_pylist(trips), root / "trips.parquet")
    pq.write_table(pa.Table.from_pylist(demos), root / "demos.parquet")
    split = {"n_days": days, "fit": [0, 1, 2], "val": [3], "test": [4], "m": 0}
    (root / "split.json").write_text(json.dumps(split))
    return root


FAST = MaxEntConfig(epochs=25, lr=0.2, batch=24, max_train_demos=None, max_eval_demos=None)


@pytest.fixture(scope="module")
def corridor(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:  # type: ignore[type-arg]
    run = _write_run(tmp_path_factory.mktemp("maxent"))
    return run, train_maxent(run, cfg=FAST)


def _route(run: Path, day: int = 4) -> list[tuple[int, int]]:
    known = build_known(Run(run), "days")
    (router,) = maxent_routers(Setting(Run(run), known, None, False, []))
    q = Queries(
        origin=np.array([START[0] * COLS + START[1]]),
        dest=np.array([GOAL[0] * COLS + GOAL[1]]),
        day=np.array([day]),
        slot=np.array([1]),
        t0=np.array([SLOT0_S + 1300.0]),
    )
    (nodes,) = router.plan(q, known)
    return [divmod(int(n), COLS) for n in nodes]


def test_learned_costs_route_around_a_corridor_the_drivers_avoid(corridor: tuple) -> None:  # type: ignore[type-arg]
    run, metrics = corridor
    raw = np.nan_to_num(_map(), nan=np.inf)
    plain = [divmod(n, COLS) for n in static_route(raw, START[0] * COLS, GOAL[0] * COLS + 6)]
    assert set(plain[1:-1]) <= CORRIDOR  # Dijkstra on the raw times takes the corridor ...
    learned = _route(run)
    assert learned == NORTH  # ... the learned costs drive like the drivers
    log = (run / "maxent" / "maxent-irl" / "log.csv").read_text().splitlines()
    start = dict(zip(log[0].split(","), log[1].split(","), strict=True))
    assert start["epoch"] == "0" and float(start["top1"]) < 0.9  # the start: Dijkstra on times
    assert metrics["epoch"] >= 1 and metrics["val"]["top1"] == 1.0
    assert metrics["test"]["top1"] == 1.0 and metrics["test"]["top2"] == 1.0
    assert metrics["val"]["loglik"] > float(start["loglik"])


def test_soft_values_become_shortest_paths_as_the_temperature_falls() -> None:
    rng = np.random.default_rng(3)
    tt = rng.uniform(20.0, 90.0, size=(8, 4, 6))
    tt = np.where(Grid(0, 0, 1, 1, rows=4, cols=6).valid_moves(), tt, np.inf)
    tt[:, 1, 2] = np.inf  # a blocked move set, routes go around
    dest = np.array([5, 18])
    exact = times_to(tt, dest).reshape(2, 4, 6)  # SciPy Dijkstra, independent of maxent
    cost = torch.from_numpy(np.where(np.isfinite(tt), tt, BIG)).expand(2, -1, -1, -1)
    goal = goal_mask(torch.from_numpy(dest), 4, 6)
    reach = np.isfinite(exact)
    assert (~reach).any()  # cell (1, 2) has no way out
    errors = []
    for temp in (10.0, 1.0, 0.1, 1e-3):
        v, n = iterate_values(cost, goal, temperature=temp, iters=500, tol=1e-10)
        assert n < 500 and (v.numpy()[~reach] == BIG).all()
        gap = exact[reach] - v.numpy()[reach]  # a soft minimum is never above the minimum
        assert (gap >= -1e-9).all()
        errors.append(float(gap.max()))
    assert errors[0] > 1.0 and errors[-1] < 1e-6  # soft at T = 10 s, exact as T -> 0
    assert errors == sorted(errors, reverse=True)


def test_implicit_gradient_equals_backprop_through_the_iterations() -> None:
    rng = np.random.default_rng(1)
    valid = Grid(0, 0, 1, 1, rows=3, cols=4).valid_moves()
    c = np.where(valid, rng.uniform(2.3, 6.0, size=(2, 8, 3, 4)), BIG)
    goal = goal_mask(torch.tensor([0, 11]), 3, 4)
    w = torch.from_numpy(rng.normal(size=(2, 3, 4)))
    implicit = torch.from_numpy(c).requires_grad_()
    (soft_values(implicit, goal, iters=2000, tol=1e-13) * w).sum().backward()
    unrolled = torch.from_numpy(c).requires_grad_()
    v = torch.where(goal, 0.0, BIG).double()
    for _ in range(400):
        v = soft_backup(unrolled, v, goal, 1.0)
    (v * w).sum().backward()
    assert implicit.grad is not None and unrolled.grad is not None
    ok = torch.from_numpy(np.broadcast_to(valid, c.shape).copy())
    assert implicit.grad[ok].abs().max() > 0.1
    torch.testing.assert_close(implicit.grad[ok], unrolled.grad[ok], atol=1e-9, rtol=1e-7)


def test_the_start_is_kept_when_training_only_hurts_on_validation(tmp_path: Path) -> None:
    """Validation drivers take the corridor, fitting drivers avoid it: every trained epoch is
    worse on validation than the start (Dijkstra on times), so the start is what is kept."""
    corridor_route = [(2, c) for c in range(COLS)]
    run = _write_run(tmp_path, val_route=corridor_route)
    m = train_maxent(run, cfg=FAST, epochs=4)
    log = (run / "maxent" / "maxent-irl" / "log.csv").read_text().splitlines()
    top1 = [float(dict(zip(log[0].split(","), r.split(","), strict=True))["top1"]) for r in log[1:]]
    assert top1[-1] < top1[0]  # training moved away from the validation drivers
    assert m["epoch"] == 0 and m["val"]["top1"] == top1[0]
    model, _ = load_model(run / "maxent" / "maxent-irl")
    assert all(p.detach().abs().sum().item() == 0 for p in model.parameters())  # the start


def test_weights_round_trip_and_a_crafted_file_is_refused(tmp_path: Path) -> None:
    cfg = MaxEntConfig()
    model = MaxEntCost(ROWS, COLS, 40.0, cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn_like(p))
    save_weights(model, tmp_path / "weights.npz")
    back = load_weights(MaxEntCost(ROWS, COLS, 40.0, cfg), tmp_path / "weights.npz")
    t = torch.from_numpy(np.nan_to_num(_map(), nan=np.inf)).float()[None]
    torch.testing.assert_close(back(t, torch.zeros_like(t)), model(t, torch.zeros_like(t)))

    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self) -> tuple:  # type: ignore[type-arg]
            return (marker.write_text, ("code ran",))

    evil = tmp_path / "evil.npz"
    evil.write_bytes(pickle.dumps(Exploit()))
    with pytest.raises(MaxEntError, match="refusing to load"):
        load_weights(MaxEntCost(ROWS, COLS, 40.0, cfg), evil)
    assert not marker.exists()
    objects = tmp_path / "objects.npz"
    np.savez(objects, bias=np.array([Exploit()], dtype=object))
    with pytest.raises(MaxEntError, match="refusing to load"):
        load_weights(MaxEntCost(ROWS, COLS, 40.0, cfg), objects)
    assert not marker.exists()
    with pytest.raises(MaxEntError, match="the model needs"):
        load_weights(MaxEntCost(ROWS + 1, COLS, 40.0, cfg), tmp_path / "weights.npz")


def test_a_trained_model_loads_back_from_its_folder(corridor: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    run, _ = corridor
    model, info = load_model(run / "maxent" / "maxent-irl")
    assert info["split"] == "days" and (info["rows"], info["cols"]) == (ROWS, COLS)
    assert model.bias.detach().abs().sum().item() > 0 and not model.training  # trained
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({**info, "config": {"epochs": 1, "evil": 1}}))
    with pytest.raises(MaxEntError, match="not a maxent config"):
        load_model(bad)


def test_plans_always_end_at_the_destination_on_a_connected_map() -> None:
    rng = np.random.default_rng(7)
    rows, cols = 6, 8
    valid = Grid(0, 0, 1, 1, rows=rows, cols=cols).valid_moves()
    costs = np.where(valid, rng.uniform(2.3, 30.0, size=(2, 3, 8, rows, cols)), np.inf)
    costs = costs.astype(np.float32).astype(np.float64)  # what a model's float32 costs give

    class Given(torch.nn.Module):  # a "model" whose costs are its inputs' current maps
        def forward(self, times: torch.Tensor, blank: torch.Tensor) -> torch.Tensor:
            return times

    router = MaxEntRouter("maxent-irl", Given())
    known = make_known(costs, allowed=valid)
    n = 200
    q = Queries(
        origin=rng.integers(0, rows * cols, n),
        dest=rng.integers(0, rows * cols, n),
        day=rng.integers(0, 2, n),
        slot=rng.integers(0, 3, n),
        t0=np.full(n, SLOT0_S + 100.0),
    )
    for o, d, path in zip(q.origin, q.dest, router.plan(q, known), strict=True):
        assert path[0] == o and path[-1] == d
        (r, c) = np.divmod(path, cols)
        assert (np.maximum(np.abs(np.diff(r)), np.abs(np.diff(c))) == 1).all()
    # The router ranks as the training metrics do (move cost + cost to go).
    r, c = np.divmod(q.origin, cols)
    s = States(day=q.day, slot=q.slot, row=r, col=c, dest=q.dest)
    away = q.origin != q.dest
    want = rank_actions(costs, s.day, s.slot, s.row, s.col, s.dest, 2)
    np.testing.assert_array_equal(router.rank(s, known, 2)[away], want[away])


def test_stage_fingerprint_registry_and_clear_errors(corridor: tuple) -> None:  # type: ignore[type-arg]
    run, _ = corridor
    assert list(ROUTERS)[-2:] == ["maxent-irl", "vin"]

    def done(spec: MaxEntSpec) -> bool:
        return is_done(MaxEntStage.of(run, spec, cfg=FAST))

    assert done(MaxEntSpec())
    assert not done(MaxEntSpec(epochs=3))
    assert not done(MaxEntSpec(seed=1))
    stage = json.loads((run / "maxent" / "maxent-irl" / "stage.json").read_text())
    assert stage["method"] == "maxent-irl" and stage["split"]["trips"]["test"] > 0
    demos = run / "demos.parquet"
    saved = demos.read_bytes()
    try:
        demos.write_bytes(saved + b"x")  # a changed input
        assert not done(MaxEntSpec())
    finally:
        demos.write_bytes(saved)
    with pytest.raises(MaxEntError, match="epochs 0"):
        MaxEntConfig(epochs=0)
    with pytest.raises(CabbieError, match="--split 'taxis'"):
        MaxEntSpec(split="taxis")
    res = CliRunner().invoke(app, ["maxent", "--run", str(run), "--epochs", "0"])
    assert res.exit_code == 2 and "error:" in res.output and "epochs 0" in res.output


def test_cli_trains_and_writes_the_model(tmp_path: Path) -> None:
    run = _write_run(tmp_path)
    res = CliRunner().invoke(app, ["maxent", "--run", str(run), "--epochs", "1", "--seed", "2"])
    assert res.exit_code == 0, res.output
    assert "MaxEnt IRL" in res.output
    out = run / "maxent" / "maxent-irl-s2"
    for f in ("weights.npz", "config.json", "log.csv", "metrics.json", "stage.json"):
        assert (out / f).exists(), f
    m = json.loads((out / "metrics.json").read_text())
    assert m["seed"] == 2 and m["test"]["n"] > 0 and 0 < m["test"]["top1"] <= m["test"]["top2"]
