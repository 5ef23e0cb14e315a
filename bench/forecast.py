"""Forecasting cost: parameters, peak memory and seconds per epoch of the LSTM presets; GP times.

Usage: python bench/forecast.py [--run RUN] [--steps 5]

On the maps of RUN (default: a fresh built-in city, 21 days, 20x20), for the ``paper`` preset
(Table I: hidden 4000, FC 3500/3200/3200, ~280 M parameters) and the ``default`` preset:
parameter count, peak resident memory of a process that builds and trains it, and seconds per
epoch, measured over ``--steps`` mini-batches and scaled to the epoch's number of batches (a
full paper-preset epoch takes minutes on 2 cores). The baseline measured in the same run is the
default preset, so the printed ratio is what the paper's size costs. GP: fit and predict time.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child(run: Path, preset: str, steps: int) -> None:
    import numpy as np
    import torch

    from cabbie.forecast.models import PRESETS
    from cabbie.forecast.neural import NeuralForecaster, masked_rmse
    from cabbie.maps import TrafficMaps
    from cabbie.run import split_days

    maps = TrafficMaps.load(run / "ttm.npz")
    split = split_days(len(maps.day))
    p = PRESETS[preset]
    f = NeuralForecaster("lstm", p)
    from cabbie.forecast.data import Scaler

    f.scaler_ = Scaler.fit(maps.ttm, list(split.fit))
    z = f.scaler_.transform(maps.ttm)
    x, ha, y, mask = f._tensors(z, list(split.fit))
    f.net_ = f._net(z)
    params = sum(q.numel() for q in f.net_.parameters())
    opt = (
        torch.optim.SGD(f.net_.parameters(), lr=p.lr)
        if p.optimizer == "sgd"
        else torch.optim.Adam(f.net_.parameters(), lr=p.lr)
    )
    batches = int(np.ceil(len(x) / p.batch))
    t = time.perf_counter()
    for i in range(min(steps, batches)):
        b = torch.arange(i * p.batch, min((i + 1) * p.batch, len(x)))
        loss = masked_rmse(f._forward(x[b], ha[b]), y[b], mask[b])
        opt.zero_grad()
        loss.backward()
        opt.step()
    per_step = (time.perf_counter() - t) / min(steps, batches)
    print(
        json.dumps(
            {
                "preset": preset,
                "parameters": params,
                "samples": len(x),
                "batches_per_epoch": batches,
                "seconds_per_step": per_step,
                "seconds_per_epoch": per_step * batches,
                "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--child", nargs=2)
    args = ap.parse_args()
    if args.child:
        _child(args.run, args.child[0], int(args.child[1]))
        return
    run = args.run
    if run is None:
        from cabbie.simulate.city import CityConfig
        from cabbie.simulate.scenario import simulate_city

        run = Path(tempfile.mkdtemp(prefix="cabbie-bench-")) / "city"
        simulate_city(CityConfig(), run, report=False)
    rows = {}
    for preset in ("default", "paper"):
        res = subprocess.run(
            [sys.executable, __file__, "--run", str(run), "--child", preset, str(args.steps)],
            check=True,
            capture_output=True,
            text=True,
        )
        rows[preset] = json.loads(res.stdout.strip().splitlines()[-1])
    for r in rows.values():
        print(
            f"lstm {r['preset']:>7}: {r['parameters']:>12,} parameters, "
            f"peak {r['peak_mb']:7.0f} MB,"
            f" {r['seconds_per_step']:.3f} s/step x {r['batches_per_epoch']} steps = "
            f"{r['seconds_per_epoch']:.1f} s/epoch ({r['samples']} samples)"
        )
    ratio = rows["paper"]["seconds_per_epoch"] / rows["default"]["seconds_per_epoch"]
    print(f"paper / default seconds per epoch: {ratio:.1f}x")

    from cabbie.forecast.models import GPForecaster
    from cabbie.maps import TrafficMaps
    from cabbie.run import split_days

    maps = TrafficMaps.load(run / "ttm.npz")
    split = split_days(len(maps.day))
    gp = GPForecaster().fit(maps.ttm, list(split.fit), list(split.val))
    gp.predict(maps.ttm, list(split.test))
    n = len(split.test) * maps.ttm[0].size
    print(
        f"gp: fit {gp.fit_seconds_:.1f} s on {gp.n_train} points; predict {gp.predict_seconds_:.1f}"
        f" s for {n:,} entries; kernel {gp.gp_.kernel_}"
    )


if __name__ == "__main__":
    main()
