"""VIN cost: training steps/s (one value iteration per group vs per state) and route latency.

Usage: python bench/vin.py [--run RUN] [--k 30] [--batches 5] [--smoke]

On the demonstrations of RUN (default: a fresh built-in city with an `ha` forecast), with the
paper's K = 30 and batch 64:
- training steps/s of the DoubleVIN when value iteration runs once per distinct (day, slot,
  destination) of a batch and is read out at all its states, against the straightforward
  formulation of the same model and loss that runs it once per state, in the same run; the
  FLOPs of one value iteration (multiply-adds x 2) and per training step;
- the time to plan one route (20x20, K = 30, CPU): p50 / p99 over 200 random OD pairs,
  including the value iterations of the re-planning slots;
- routes/s for a batch of 10,000 OD pairs planned together.
The fresh city has 10 days, the fewest the run's day split accepts (m = 4 days of history, then
fit, 2 validation and 3 test days).

``--smoke``: a 10-day 10x10 city, K = 5, one batch, 10 routes and a batch of 200 (seconds; for
the test that keeps this script working, not a measurement).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cabbie.forecast.job import run_forecast
from cabbie.maps import TrafficMaps
from cabbie.run import HISTORY_DAYS, Run
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.vin.demos import Demonstrations, load_vin_data
from cabbie.vin.model import VINConfig, make_model
from cabbie.vin.rewards import RewardMaps
from cabbie.vin.route import plan_routes
from cabbie.vin.train import demo_batches, logits_for

#: The fewest days the day split accepts: m history days + 1 fit, 2 validation and 3 test days.
CITY_DAYS = HISTORY_DAYS + 6


@dataclass(frozen=True)
class Sizes:
    """What one bench run measures."""

    city: CityConfig
    k: int
    batches: int
    routes: int = 200
    batch_routes: int = 10_000


SMOKE = Sizes(CityConfig(days=CITY_DAYS, trips_per_day=250, grid_size=(10, 10)), 5, 1, 10, 200)


def _steps_per_s(
    model: nn.Module,
    rewards: RewardMaps,
    demos: Demonstrations,
    batches: list[np.ndarray],
    grouped: bool,
) -> float:
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = nn.CrossEntropyLoss()
    start = time.perf_counter()
    for b in batches:
        if grouped:
            logits = logits_for(model, rewards, demos, b)
        else:  # one value iteration per state: the straightforward formulation
            logits = torch.cat(
                [logits_for(model, rewards, demos, b[i : i + 1]) for i in range(len(b))]
            )
        loss = loss_fn(logits, torch.from_numpy(demos.action[b]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return len(batches) / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path)
    ap.add_argument("--k", type=int, default=30)
    ap.add_argument("--batches", type=int, default=5)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: check the script runs")
    args = ap.parse_args()
    if args.smoke:
        with tempfile.TemporaryDirectory(prefix="cabbie-bench-smoke-") as tmp:
            _bench(_fresh_city(Path(tmp), SMOKE.city), SMOKE)
        return
    sizes = Sizes(CityConfig(days=CITY_DAYS), args.k, args.batches)
    run = args.run or _fresh_city(Path(tempfile.mkdtemp(prefix="cabbie-bench-")), sizes.city)
    _bench(run, sizes)


def _fresh_city(root: Path, cfg: CityConfig) -> Path:
    run = root / "city"
    simulate_city(cfg, run, report=False)
    run_forecast(run, "ha")
    return run


def _bench(run: Path, sizes: Sizes) -> None:
    torch.manual_seed(0)
    cfg = VINConfig(k=sizes.k)
    rewards, demos, _roles, _, _ = load_vin_data(Run(run), "ha", cfg=cfg)
    rng = np.random.default_rng(0)
    batches = demo_batches(rewards, demos, demos.of_role("fit"), 64, rng)[: sizes.batches]
    model = make_model("double", cfg)
    trained = Run(run).vin_dir("ha-vin") / "model.pt"
    if trained.exists():  # the same weights work at any K (the kernels are tied)
        model.load_state_dict(torch.load(trained))
        print(f"weights: {trained}")
    # Warm-up, untimed: a process's first optimiser and training step pay one-off set-up
    # (seconds), which would otherwise be charged to whichever formulation runs first.
    _steps_per_s(model, rewards, demos, batches[:1], grouped=True)
    grouped = _steps_per_s(model, rewards, demos, batches, grouped=True)
    single = _steps_per_s(model, rewards, demos, batches, grouped=False)
    rows, cols = rewards.grid.rows, rewards.grid.cols
    # One sub-VIN: q_r once (9 -> 8, 1x1), then k-1 backups of q_v (1 -> 8, 3x3) + max.
    vi_macs = rows * cols * (9 * 8 + (cfg.k - 1) * 8 * 9)
    per_vi = 2 * (2 * vi_macs + rows * cols * 8 * (2 * 9 + 2 * 9))  # two sub-VINs + fusion
    groups = np.mean(
        [len(np.unique(rewards.key(demos.day[b], demos.slot[b], demos.dest[b]))) for b in batches]
    )
    states = np.mean([len(b) for b in batches])
    print(
        f"training steps/s (batch {states:.0f} states in {groups:.1f} groups, K={cfg.k}): "
        f"grouped {grouped:.2f}, per-state {single:.3f} -> {grouped / single:.1f}x "
        "(goal >= 10x)"
    )
    print(
        f"forward FLOPs: {per_vi / 1e6:.2f} M per value iteration; per step "
        f"{per_vi * groups / 1e9:.3f} G grouped vs {per_vi * states / 1e9:.3f} G per-state "
        "(backward about 2x more)"
    )

    maps = TrafficMaps.load(Run(run).ttm)
    typical = np.full(8, cfg.typical_s)
    # One route is a chain of tiny convolutions: thread hand-offs cost more than they save.
    torch.set_num_threads(1)
    open_nodes = np.flatnonzero(rewards.allowed.any(dim=0).numpy().ravel())
    test_days = np.unique(demos.day[demos.of_role("test")])
    lat = []
    for _ in range(sizes.routes):
        o, d = rng.choice(open_nodes, 2, replace=False)
        s = time.perf_counter()
        plan_routes(
            model,
            rewards,
            maps.ttm,
            np.array([test_days[0]]),
            np.array([8.5 * 3600]),
            np.array([o]),
            np.array([d]),
            slot_s=maps.slot_s,
            first_slot_s=float(maps.slot_start[0]),
            typical=typical,
        )
        lat.append(time.perf_counter() - s)
    ms = np.array(lat) * 1000
    print(
        f"one route ({rows}x{cols}, K={cfg.k}): p50 {np.percentile(ms, 50):.1f} ms, "
        f"p99 {np.percentile(ms, 99):.1f} ms (goal: p50 < 5 ms)"
    )
    torch.set_num_threads(2)
    n = sizes.batch_routes
    o, d = rng.choice(open_nodes, n), rng.choice(open_nodes, n)
    s = time.perf_counter()
    r = plan_routes(
        model,
        rewards,
        maps.ttm,
        np.full(n, test_days[0]),
        np.full(n, 8.5 * 3600),
        o,
        d,
        slot_s=maps.slot_s,
        first_slot_s=float(maps.slot_start[0]),
        typical=typical,
    )
    dt = time.perf_counter() - s
    print(
        f"batch of {n:,} OD pairs: {n / dt:,.0f} routes/s ({dt:.1f} s; "
        f"success {100 * r.success.mean():.0f}%)"
    )


if __name__ == "__main__":
    main()
