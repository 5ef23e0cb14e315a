from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.forecast.job import run_forecast
from cabbie.forecast.store import CheckpointError
from cabbie.graph import grid_graph
from cabbie.graph import times_to as graph_times_to
from cabbie.grid import DIRECTION_OFFSETS, Grid
from cabbie.maps import TrafficMaps
from cabbie.run import Run, RunError, read_split
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.specs import VINSpec
from cabbie.stages import is_done
from cabbie.vin.demos import Demonstrations, load_vin_data
from cabbie.vin.model import VINConfig, action_mask, make_model, value_iteration
from cabbie.vin.rewards import RewardMaps
from cabbie.vin.route import plan_routes
from cabbie.vin.train import (
    CHECKPOINT_KEYS,
    VINStage,
    accuracy,
    demo_batches,
    load_inputs,
    load_vin,
    logits_for,
    train,
)

ROWS = COLS = 7
GRID = Grid(0.0, 0.0, 1.0, 1.0, rows=ROWS, cols=COLS)


def times_to(tt: np.ndarray, dests: object = None) -> np.ndarray:
    """Shortest times to ``dests`` on one grid map ``tt[8, R, C]`` (``cabbie.graph``)."""
    return graph_times_to(grid_graph(*tt.shape[-2:]), tt, dests)  # type: ignore[arg-type]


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


def _triads(
    tt: np.ndarray, passable: np.ndarray, policy_dest: list[int]
) -> tuple[RewardMaps, Demonstrations]:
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
    rewards = RewardMaps(
        current=rew[None, None],
        predicted=rew[None, None],
        allowed=allowed,
        grid=GRID,
        dest_reward=VINConfig.dest_reward,
    )
    demos = Demonstrations(
        day=np.array(day),
        slot=np.array(slot),
        row=np.array(rows),
        col=np.array(cols_),
        dest=np.array(dest),
        action=np.array(act),
        role=np.full(len(act), "fit"),
    )
    return rewards, demos


@pytest.mark.parametrize("kind", ["simple", "double"])
def test_vin_learns_a_fixed_policy(kind: str) -> None:
    torch.manual_seed(0)
    tt, passable = _world()
    rewards, demos = _triads(tt, passable, [0, 6, 48, 42, 24])
    model = make_model(kind, VINConfig(k=20))
    opt = torch.optim.Adam(model.parameters(), lr=0.01)
    idx = np.arange(len(demos))
    rng = np.random.default_rng(0)
    for _ in range(40):
        for b in demo_batches(rewards, demos, idx, 64, rng):
            loss = torch.nn.functional.cross_entropy(
                logits_for(model, rewards, demos, b), torch.from_numpy(demos.action[b])
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
    acc = accuracy(model, rewards, demos, idx)
    assert acc["top1"] > 0.8 and acc["top2"] > 0.95


def test_grouped_value_iteration_equals_one_per_state() -> None:
    tt, passable = _world(1)
    rewards, demos = _triads(tt, passable, [0, 48])
    model = make_model("double", VINConfig(k=10))
    idx = np.arange(len(demos))
    grouped = logits_for(model, rewards, demos, idx)
    single = torch.cat(
        [logits_for(model, rewards, demos, idx[i : i + 1]) for i in range(0, len(idx), 7)]
    )
    np.testing.assert_allclose(grouped[::7].detach().numpy(), single.detach().numpy(), rtol=1e-5)


def test_routes_never_leave_the_map_or_enter_walls() -> None:
    tt, passable = _world(2)
    rewards, _ = _triads(tt, passable, [0])
    model = make_model("simple", VINConfig(k=10))  # untrained: arbitrary Q values
    rng = np.random.default_rng(0)
    open_nodes = np.flatnonzero(passable.ravel())
    o, d = rng.choice(open_nodes, 50), rng.choice(open_nodes, 50)
    r = plan_routes(
        model,
        rewards,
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
        assert len(path) <= GRID.step_cap + 1


def _discounted_vi_logits(rewards: RewardMaps, dest: int, k: int, gamma: float) -> np.ndarray:
    """Reference: K - 1 discounted Bellman backups, as a VI-initialised SimpleVIN runs them.

    Q = r + gamma * V(neighbour) with the border replicated, V = max Q, the destination's V
    held at 0; logits = Q of the last backup, -inf where a move is not allowed.
    """
    r = rewards.current[0, 0].numpy().astype(np.float64)  # [8, R, C]
    goal = np.zeros((ROWS, COLS), dtype=bool)
    goal[divmod(dest, COLS)] = True
    rr, cc = np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing="ij")

    def backup(v: np.ndarray) -> np.ndarray:
        q = np.empty((8, ROWS, COLS))
        for a, (dr, dc) in enumerate(DIRECTION_OFFSETS.tolist()):
            nb = v[np.clip(rr + dr, 0, ROWS - 1), np.clip(cc + dc, 0, COLS - 1)]
            q[a] = r[a] + gamma * nb
        return q

    q = r.copy()
    v = np.where(goal, 0.0, q.max(axis=0))
    for _ in range(k - 1):
        q = backup(v)
        v = np.where(goal, 0.0, q.max(axis=0))
    return np.where(rewards.allowed.numpy(), q, -np.inf)


@pytest.mark.parametrize("gamma", [1.0, 0.5])
def test_vi_initialised_vin_is_discounted_value_iteration(gamma: float) -> None:
    tt, passable = _world()
    rewards, demos = _triads(tt, passable, [48])
    model = make_model("simple", VINConfig(k=12, discount=gamma))
    idx = np.arange(len(demos))
    with torch.no_grad():
        got = logits_for(model, rewards, demos, idx).numpy()
    want = _discounted_vi_logits(rewards, 48, 12, gamma)[:, demos.row, demos.col].T
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    if gamma < 1:  # a discount shrinks the value of distant states towards 0
        far = _discounted_vi_logits(rewards, 48, 12, 1.0)[:, demos.row, demos.col].T
        finite = np.isfinite(far)
        assert (np.abs(got[finite]) <= np.abs(far[finite]) + 1e-5).all()
        assert (np.abs(got[finite]) < np.abs(far[finite]) - 1e-3).any()


@pytest.fixture(scope="module")
def small_city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("vin")
    simulate_city(CityConfig(days=11, trips_per_day=250, grid_size=(10, 10)), out, report=False)
    run_forecast(out, "ha", folds=2)
    return out


def test_train_cli_writes_model_metrics_and_figure(small_city: Path) -> None:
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
    for f in ("model.pt", "metrics.json", "log.csv", "fig5.png", "checkpoint.pt", "stage.json"):
        assert (out / f).exists(), f
    m = json.loads((out / "metrics.json").read_text())
    # Top-1 well above a uniform guess among the (at most 8) moves, top-2 at least top-1.
    assert 0.3 < m["test"]["top1"] <= m["test"]["top2"] and m["test"]["n"] > 0
    # From the exact value-iteration start, planned routes reach nearly every destination.
    assert m["test_routes"]["n"] > 0 and m["test_routes"]["success"] > 0.9
    assert "imitation of the drivers" in res.output
    assert (small_city / "vin" / "simple-vin" / "metrics.json").exists()
    res = runner.invoke(app, ["train", "--run", str(small_city), "--forecast", "gp"])
    assert res.exit_code == 2 and "cabbie forecast" in res.output


def test_train_resumes_from_its_checkpoint(small_city: Path) -> None:
    first = train(small_city, "simple", epochs=1, name="resume-check")
    log1 = (small_city / "vin" / "resume-check" / "log.csv").read_text().splitlines()
    second = train(small_city, "simple", epochs=2, resume=True, name="resume-check")
    log2 = (small_city / "vin" / "resume-check" / "log.csv").read_text().splitlines()
    # header, the start (epoch -1, a candidate), epoch 0; resumed: those kept, epoch 1 added
    assert len(log1) == 3 and len(log2) == 4 and log2[:3] == log1
    assert log1[1].startswith("-1,nan,")
    assert first["config"]["epochs"] == 1 and second["config"]["epochs"] == 2
    # The best epoch's weights are kept: validation top-1 never drops by resuming.
    assert second["val"]["top1"] >= first["val"]["top1"]
    assert second["val_routes"]["n"] > 0 and second["val_routes"]["success"] > 0.9


def test_days_come_from_the_runs_split_not_a_forecast(small_city: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(small_city, run, ignore=shutil.ignore_patterns("vin", "forecast"))
    Run(run).split_path.unlink(missing_ok=True)
    _, demos, roles, _, _ = load_vin_data(Run(run), None)  # a simple VIN needs no forecast
    split = read_split(Run(run).split_path)  # ... and writes the run's split when it has none
    maps = TrafficMaps.load(run / "ttm.npz")
    assert list(roles.fit_days) == list(split.fit)
    for role in ("fit", "val", "test"):
        days = set(np.unique(demos.day[demos.role == role]).tolist())
        assert days and days <= set(getattr(split, role)), role
    assert not set(np.unique(demos.day[demos.role == "none"]).tolist()) & set(split.train)
    assert len(maps.day) == 11
    # A forecast made on another split is refused instead of silently mixing days.
    fc = Run(small_city).forecast_npz("ha")
    (run / "forecast" / "ha").mkdir(parents=True)
    with np.load(fc) as z:
        arrays = dict(z)
    arrays["role"] = np.roll(arrays["role"], 1)
    np.savez(Run(run).forecast_npz("ha"), **arrays)
    with pytest.raises(RunError, match="another split"):
        load_vin_data(Run(run), "ha")


def test_train_records_a_fingerprint_the_pipeline_can_check(small_city: Path) -> None:
    spec = VINSpec(kind="simple", preset="demo", epochs=1, score_routes=False)

    def done(spec: VINSpec) -> bool:
        return is_done(VINStage.of(small_city, spec, "fp-check"))

    assert not done(spec)
    train(small_city, spec, name="fp-check")
    assert done(spec)
    assert not done(replace(spec, score_routes=True))
    assert not done(replace(spec, epochs=2))
    assert not done(replace(spec, seed=1))
    stage = json.loads((small_city / "vin" / "fp-check" / "stage.json").read_text())
    assert stage["split"]["kind"] == "days" and stage["split"]["trips"]["test"] > 0
    demos = small_city / "demos.parquet"
    saved = demos.read_bytes()
    try:
        demos.write_bytes(saved + b"x")  # a changed input
        assert not done(spec)
    finally:
        demos.write_bytes(saved)
    assert done(spec)


# --------------------------------------------------- checkpoints: no code runs, resume is exact


class _Payload:
    """Unpickling this creates ``marker``: what a crafted checkpoint does with a shell command."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (open, (str(self.marker), "w"))


def test_a_crafted_vin_checkpoint_or_model_is_refused_and_runs_no_code(
    small_city: Path, tmp_path: Path
) -> None:
    marker = tmp_path / "ran"
    out = small_city / "vin" / "simple-vin-s7"
    out.mkdir(parents=True, exist_ok=True)
    ck = out / "checkpoint.pt"
    torch.save({k: _Payload(marker) for k in CHECKPOINT_KEYS}, ck)
    with pytest.raises(CheckpointError, match=re.escape(str(ck))):
        train(small_city, "simple", epochs=1, resume=True, seed=7)
    args = ["train", "--run", str(small_city), "--model", "simple", "--seed", "7", "--resume"]
    res = CliRunner().invoke(app, [*args, "--epochs", "1"])
    assert res.exit_code == 2 and "not a model file" in res.output  # one line, no traceback
    assert "Traceback" not in res.output
    train(small_city, "simple", epochs=1, seed=7)  # a real model, then its weights crafted
    torch.save({"w": _Payload(marker)}, out / "model.pt")
    with pytest.raises(CheckpointError, match=re.escape(str(out / "model.pt"))):
        load_vin(out)
    assert not marker.exists()
    shutil.rmtree(out)  # no model left for the evaluation tests to meet


@pytest.mark.parametrize("planner", ["learned", "cost"])
def test_a_resumed_training_ends_with_the_uninterrupted_weights_bit_for_bit(
    small_city: Path, planner: str
) -> None:
    # The fast preset draws a random subsample of demonstrations every epoch: the generator's
    # state must come back from the checkpoint, not be re-seeded.
    kw: dict[str, Any] = {"preset": "fast", "planner": planner}
    train(small_city, "simple", epochs=2, name=f"whole-{planner}", **kw)
    train(small_city, "simple", epochs=1, name=f"parts-{planner}", **kw)
    train(small_city, "simple", epochs=2, resume=True, name=f"parts-{planner}", **kw)
    whole = torch.load(small_city / "vin" / f"whole-{planner}" / "model.pt", weights_only=True)
    parts = torch.load(small_city / "vin" / f"parts-{planner}" / "model.pt", weights_only=True)
    assert whole.keys() == parts.keys()
    for k in whole:
        assert torch.equal(whole[k], parts[k]), k
    log = (small_city / "vin" / f"parts-{planner}" / "log.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in log[1:]] == ["-1", "0", "1"]


def test_resuming_with_other_settings_is_refused(small_city: Path) -> None:
    train(small_city, "simple", epochs=1, name="settings", seed=0)
    with pytest.raises(RunError, match="other settings"):
        train(small_city, "simple", epochs=2, resume=True, name="settings", seed=1)
    spec = VINSpec(kind="simple", epochs=2)
    assert not VINStage.of(small_city, replace(spec, seed=1), "settings").resumable()
    assert VINStage.of(small_city, spec, "settings").resumable()


def test_a_model_is_loaded_with_the_input_transform_it_was_trained_on(
    small_city: Path, tmp_path: Path
) -> None:
    for planner in ("learned", "cost"):
        name = f"inputs-{planner}"
        train(small_city, "simple", epochs=0, name=name, planner=planner, score_routes=False)
        d = small_city / "vin" / name
        _, info = load_vin(d)
        cfg = VINConfig(**info["vin"])
        saved = load_inputs(d, cfg)
        assert saved is not None and (d / "inputs.npz").exists()
        refit = load_vin_data(Run(small_city), None, cfg=cfg)[4]  # the same fit, made again
        assert (saved.reward_min, saved.reward_max) == (refit.reward_min, refit.reward_max) or (
            np.isnan(saved.reward_min) and np.isnan(refit.reward_min)
        )
        if planner == "cost":
            assert saved.static is not None and refit.static is not None
            np.testing.assert_array_equal(saved.static, refit.static)
        # The saved fit, not the run's maps, is what a router sees: another run's maps (here,
        # the same run with its GPS maps doubled) leave the scaler of the trained model alone.
        other = tmp_path / planner
        shutil.copytree(small_city, other)
        maps = TrafficMaps.load(Run(other).ttm)
        maps.ttm = maps.ttm * 2
        maps.save(Run(other).ttm)
        again = load_inputs(other / "vin" / name, cfg)
        assert again is not None
        np.testing.assert_array_equal(again.reward_max, saved.reward_max)  # NaN: a cost planner
        if planner == "learned":
            moved = load_vin_data(Run(other), None, cfg=cfg)[4]
            assert moved.reward_max == 2 * saved.reward_max  # a refit would have moved
