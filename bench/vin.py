"""VIN cost: training steps/s (one value iteration per group vs per state) and route latency.

Usage: python bench/vin.py [--run RUN] [--k 30] [--batches 5]

On the demonstrations of RUN (default: a fresh built-in city with an `ha` forecast), with the
paper's K = 30 and batch 64:
- training steps/s of the DoubleVIN when value iteration runs once per distinct (day, slot,
  destination) of a batch and is read out at all its states, against the straightforward
  formulation of the same model and loss that runs it once per state, in the same run; the
  FLOPs of one value iteration (multiply-adds x 2) and per training step;
- the time to plan one route (20x20, K = 30, CPU): p50 / p99 over 200 random OD pairs,
  including the value iterations of the re-planning slots;
- routes/s for a batch of 10,000 OD pairs planned together.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cabbie.maps import TrafficMaps
from cabbie.vin.model import VINConfig
from cabbie.vin.route import plan_routes
from cabbie.vin.train import grouped_batches, load_triads, logits_for, make_model


def _steps_per_s(model: torch.nn.Module, t, batches: list[np.ndarray], grouped: bool) -> float:  # type: ignore[no-untyped-def]
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = torch.nn.CrossEntropyLoss()
    start = time.perf_counter()
    for b in batches:
        if grouped:
            logits = logits_for(model, t, b)
        else:  # one value iteration per state: the straightforward formulation
            logits = torch.cat([logits_for(model, t, b[i : i + 1]) for i in range(len(b))])
        loss = loss_fn(logits, torch.from_numpy(t.action[b]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return len(batches) / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path)
    ap.add_argument("--k", type=int, default=30)
    ap.add_argument("--batches", type=int, default=5)
    args = ap.parse_args()
    run = args.run
    if run is None:
        from cabbie.forecast.job import run_forecast
        from cabbie.simulate.city import CityConfig
        from cabbie.simulate.scenario import simulate_city

        run = Path(tempfile.mkdtemp(prefix="cabbie-bench-")) / "city"
        simulate_city(CityConfig(days=8), run, report=False)
        run_forecast(run, "ha")
    torch.manual_seed(0)
    t = load_triads(run, "ha")
    fit = np.flatnonzero(t.demo_role == "fit")
    rng = np.random.default_rng(0)
    batches = grouped_batches(t, fit, 64, rng)[: args.batches]
    cfg = VINConfig(k=args.k)
    model = make_model("double", cfg)
    trained = run / "vin" / "ha-vin" / "model.pt"
    if trained.exists():  # the same weights work at any K (the kernels are tied)
        model.load_state_dict(torch.load(trained))
        print(f"weights: {trained}")
    grouped = _steps_per_s(model, t, batches, grouped=True)
    single = _steps_per_s(model, t, batches, grouped=False)
    rows, cols = t.r_cur.shape[-2:]
    # One sub-VIN: q_r once (9 -> 8, 1x1), then k-1 backups of q_v (1 -> 8, 3x3) + max.
    vi_macs = rows * cols * (9 * 8 + (cfg.k - 1) * 8 * 9)
    per_vi = 2 * (2 * vi_macs + rows * cols * 8 * (2 * 9 + 2 * 9))  # two sub-VINs + fusion
    groups = np.mean(
        [len(np.unique(t.day[b] * 10**9 + t.slot[b] * 10**5 + t.dest[b])) for b in batches]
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

    maps = TrafficMaps.load(run / "ttm.npz")
    typical = np.full(8, 120.0)
    # One route is a chain of tiny convolutions: thread hand-offs cost more than they save.
    torch.set_num_threads(1)
    open_nodes = np.flatnonzero(t.allowed.any(dim=0).numpy().ravel())
    test_days = np.unique(t.day[t.demo_role == "test"])
    lat = []
    for _ in range(200):
        o, d = rng.choice(open_nodes, 2, replace=False)
        s = time.perf_counter()
        plan_routes(
            model,
            t,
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
        f"one route (20x20, K={cfg.k}): p50 {np.percentile(ms, 50):.1f} ms, "
        f"p99 {np.percentile(ms, 99):.1f} ms (goal: p50 < 5 ms)"
    )
    torch.set_num_threads(2)
    n = 10_000
    o, d = rng.choice(open_nodes, n), rng.choice(open_nodes, n)
    s = time.perf_counter()
    r = plan_routes(
        model,
        t,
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
