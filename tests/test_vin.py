from __future__ import annotations

import numpy as np
import pytest
import torch

from cabbie.routing.graph import times_to
from cabbie.vin.model import VINConfig, action_mask, value_iteration
from cabbie.vin.route import plan_routes
from cabbie.vin.train import Triads, accuracy, grouped_batches, logits_for, make_model

ROWS = COLS = 7


def _world(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    passable = np.ones((ROWS, COLS), dtype=bool)
    passable[2:5, 3] = False  # a wall that forces detours
    tt = rng.uniform(40, 160, (8, ROWS, COLS))
    return tt, passable


def test_value_iteration_with_known_rewards_reproduces_dijkstra() -> None:
    tt, passable = _world()
    allowed = action_mask(torch.from_numpy(passable))
    m = np.where(allowed.numpy(), tt, np.inf)
    dest = (6, 6)
    v = value_iteration(torch.from_numpy(-tt).float(), dest, allowed, iterations=60).numpy()
    t = times_to(m)[dest[0] * COLS + dest[1]].reshape(ROWS, COLS)
    ok = passable & np.isfinite(t)
    np.testing.assert_allclose(-v[ok], t[ok], rtol=1e-4)


def _triads(tt: np.ndarray, passable: np.ndarray, policy_dest: list[int]) -> Triads:
    """Demonstrations of a fixed policy: the fastest path on ``tt`` to each destination."""
    allowed = action_mask(torch.from_numpy(passable))
    m = np.where(allowed.numpy(), tt, np.inf)
    t = times_to(m)
    rows, day, slot, cols_, dest, act = [], [], [], [], [], []
    rew = torch.from_numpy(-(tt - tt.min()) / (tt.max() - tt.min())).float()
    rew = torch.where(allowed, rew, torch.tensor(-5.0))
    for g in policy_dest:
        for node in np.flatnonzero(passable.ravel()):
            if node == g or not np.isfinite(t[g, node]):
                continue
            r, c = divmod(int(node), COLS)
            best, arg = np.inf, -1
            for a, (dr, dc) in enumerate(
                [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)]
            ):
                nr, nc = r + dr, c + dc
                if allowed[a, r, c] and tt[a, r, c] + t[g, nr * COLS + nc] < best:
                    best, arg = tt[a, r, c] + t[g, nr * COLS + nc], a
            rows.append(r)
            cols_.append(c)
            dest.append(g)
            act.append(arg)
            day.append(0)
            slot.append(0)
    return Triads(
        r_cur=rew[None, None],
        r_pred=rew[None, None],
        allowed=allowed,
        day=np.array(day),
        slot=np.array(slot),
        row=np.array(rows),
        col=np.array(cols_),
        dest=np.array(dest),
        action=np.array(act),
        demo_role=np.full(len(act), "fit"),
    )


@pytest.mark.parametrize("kind", ["simple", "double"])
def test_vin_learns_a_fixed_policy(kind: str) -> None:
    torch.manual_seed(0)
    tt, passable = _world()
    t = _triads(tt, passable, [0, 6, 48, 42, 24])
    model = make_model(kind, VINConfig(k=20))
    opt = torch.optim.Adam(model.parameters(), lr=0.01)
    idx = np.arange(len(t.action))
    rng = np.random.default_rng(0)
    for _ in range(40):
        for b in grouped_batches(t, idx, 64, rng):
            loss = torch.nn.functional.cross_entropy(
                logits_for(model, t, b), torch.from_numpy(t.action[b])
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
    acc = accuracy(model, t, idx)
    assert acc["top1"] > 0.8 and acc["top2"] > 0.95


def test_grouped_value_iteration_equals_one_per_state() -> None:
    tt, passable = _world(1)
    t = _triads(tt, passable, [0, 48])
    model = make_model("double", VINConfig(k=10))
    idx = np.arange(len(t.action))
    grouped = logits_for(model, t, idx)
    single = torch.cat([logits_for(model, t, idx[i : i + 1]) for i in range(0, len(idx), 7)])
    np.testing.assert_allclose(grouped[::7].detach().numpy(), single.detach().numpy(), rtol=1e-5)


def test_routes_never_leave_the_map_or_enter_walls() -> None:
    tt, passable = _world(2)
    t = _triads(tt, passable, [0])
    model = make_model("simple", VINConfig(k=10))  # untrained: arbitrary Q values
    rng = np.random.default_rng(0)
    open_nodes = np.flatnonzero(passable.ravel())
    o, d = rng.choice(open_nodes, 50), rng.choice(open_nodes, 50)
    r = plan_routes(
        model,
        t,
        tt[None, None].astype(np.float32),
        np.zeros(50, dtype=np.int64),
        np.zeros(50),
        o,
        d,
        slot_s=1200,
        first_slot_s=0,
        typical=np.full(8, 60.0),
    )
    for path in r.nodes:
        rr, cc = np.divmod(np.array(path), COLS)
        assert ((rr >= 0) & (rr < ROWS) & (cc >= 0) & (cc < COLS)).all()
        assert passable[rr, cc].all()
        assert (np.maximum(np.abs(np.diff(rr)), np.abs(np.diff(cc))) == 1).all()
        assert len(path) <= 4 * ROWS + 1


@pytest.fixture(scope="module")
def small_city(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    from cabbie.forecast.job import run_forecast
    from cabbie.simulate.city import CityConfig
    from cabbie.simulate.scenario import simulate_city

    out = tmp_path_factory.mktemp("vin")
    simulate_city(CityConfig(days=11, trips_per_day=250, grid_size=(10, 10)), out, report=False)
    run_forecast(out, "ha", folds=2)
    return out


def test_train_cli_writes_model_metrics_and_figure(small_city) -> None:  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from cabbie.cli import app

    runner = CliRunner()
    for model in ("simple", "double"):
        res = runner.invoke(
            app,
            [
                "train",
                "--run",
                str(small_city),
                "--model",
                model,
                "--forecast",
                "ha",
                "--epochs",
                "1",
            ],
        )
        assert res.exit_code == 0, res.output
    out = small_city / "vin" / "ha-vin"
    for f in ("model.pt", "metrics.json", "log.csv", "fig5.png", "checkpoint.pt"):
        assert (out / f).exists(), f
    import json

    m = json.loads((out / "metrics.json").read_text())
    assert 0 < m["test"]["top1"] <= m["test"]["top2"] <= 1 and m["test"]["n"] > 0
    assert m["test_routes"]["n"] > 0 and 0 <= m["test_routes"]["success"] <= 1
    assert "imitation of the drivers" in res.output
    assert (small_city / "vin" / "simple-vin" / "metrics.json").exists()
    res = runner.invoke(app, ["train", "--run", str(small_city), "--forecast", "gp"])
    assert res.exit_code == 2 and "cabbie forecast" in res.output


def test_train_resumes_from_its_checkpoint(small_city) -> None:  # type: ignore[no-untyped-def]
    from cabbie.vin.train import train

    first = train(small_city, "simple", epochs=1, name="resume-check")
    log1 = (small_city / "vin" / "resume-check" / "log.csv").read_text().splitlines()
    second = train(small_city, "simple", epochs=2, resume=True, name="resume-check")
    log2 = (small_city / "vin" / "resume-check" / "log.csv").read_text().splitlines()
    assert len(log1) == 2 and len(log2) == 3 and log2[1] == log1[1]  # epoch 0 kept, 1 added
    assert first["config"]["epochs"] == 1 and second["config"]["epochs"] == 2
    assert 0 <= second["val_routes"]["success"] <= 1


def test_discount_shortens_the_horizon() -> None:
    tt, passable = _world()
    t = _triads(tt, passable, [48])
    far = make_model("simple", VINConfig(k=20))
    near = make_model("simple", VINConfig(k=20, discount=0.5))
    idx = np.arange(len(t.action))
    with torch.no_grad():
        a, b = logits_for(far, t, idx), logits_for(near, t, idx)
    assert not torch.allclose(a, b)
