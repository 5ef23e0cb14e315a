"""Forecasting cost: parameters, peak memory and seconds per epoch of the LSTM presets; GP times.

Usage: python bench/forecast.py [--run RUN] [--steps 5] [--smoke]

On the maps of RUN (default: a fresh built-in city, 21 days, 20x20), for the ``paper`` preset
(Table I: hidden 4000, FC 3500/3200/3200, ~280 M parameters) and the ``default`` preset:
parameter count, peak resident memory of a process that builds and trains it, and seconds per
epoch, measured over ``--steps`` mini-batches and scaled to the epoch's number of batches (a
full paper-preset epoch takes minutes on 2 cores). The baseline measured in the same run is the
default preset, so the printed ratio is what the paper's size costs; the paper preset again
without transparent huge pages (``THP_MEM_ALLOC_ENABLE=0``) gives the ratio those save. GP: fit
and predict time.

``--smoke``: a 10-day 10x10 city, one step, the paper preset's layers at 1/20 of their width and
a GP on 100 points (seconds; for the test that keeps this script working, not a measurement).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from cabbie.forecast.data import Scaler
from cabbie.forecast.models import GPForecaster
from cabbie.forecast.neural import NeuralForecaster, masked_rmse
from cabbie.forecast.settings import PRESETS, Presets
from cabbie.maps import TrafficMaps
from cabbie.run import HISTORY_DAYS, Run
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city

#: The smoke city: the fewest days the day split accepts (m history days + 1 fit, 2 val, 3 test).
SMOKE_CITY = CityConfig(days=HISTORY_DAYS + 6, trips_per_day=250, grid_size=(10, 10))
SMOKE_SHRINK = 20  # the smoke's "paper" preset: every layer 1/20 as wide
SMOKE_GP_POINTS = 100


def _preset(name: str, smoke: bool) -> Presets:
    p = PRESETS[name]
    if smoke and name == "paper":
        p = replace(p, hidden=p.hidden // SMOKE_SHRINK, fc=tuple(f // SMOKE_SHRINK for f in p.fc))
    return p


def _child(run: Path, preset: str, steps: int, smoke: bool) -> None:
    # One training step at a time needs the forecaster's own pieces (its tensors, network and
    # optimiser): the private methods of NeuralForecaster, on purpose.
    maps = TrafficMaps.load(Run(run).ttm)
    split = Run(run).split(len(maps.day))
    p = _preset(preset, smoke)
    f = NeuralForecaster("lstm", p)
    f.scaler_ = Scaler.fit(maps.ttm, list(split.fit))
    z = f.scaler_.transform(maps.ttm)
    x, ha, y, mask = f._tensors(z, list(split.fit))
    f.net_ = f._net(z)
    params = sum(q.numel() for q in f.net_.parameters())
    opt = f._optimizer()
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
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: check the script runs")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.run, args.child[0], int(args.child[1]), args.smoke)
        return
    if args.smoke:
        with tempfile.TemporaryDirectory(prefix="cabbie-bench-smoke-") as tmp:
            run = Path(tmp) / "city"
            simulate_city(SMOKE_CITY, run, report=False)
            _bench(run, 1, smoke=True)
        return
    run = args.run
    if run is None:
        run = Path(tempfile.mkdtemp(prefix="cabbie-bench-")) / "city"
        simulate_city(CityConfig(), run, report=False)
    _bench(run, args.steps, smoke=False)


def _bench(run: Path, steps: int, *, smoke: bool) -> None:
    rows = {}
    # cabbie turns on transparent huge pages for torch's allocator (cabbie/__init__.py); the
    # last child runs the paper preset without them, the baseline of that claim.
    for key, preset, thp in (
        ("default", "default", "1"),
        ("paper", "paper", "1"),
        ("4k", "paper", "0"),
    ):
        cmd = [sys.executable, __file__, "--run", str(run), "--child", preset, str(steps)]
        env = {**os.environ, "THP_MEM_ALLOC_ENABLE": thp}
        res = subprocess.run(
            [*cmd, "--smoke"] if smoke else cmd, capture_output=True, text=True, env=env
        )
        if res.returncode:
            sys.exit(f"the {preset} preset's process failed:\n{res.stderr}")
        rows[key] = json.loads(res.stdout.strip().splitlines()[-1])
    for key, r in rows.items():
        label = f"{r['preset']}/{SMOKE_SHRINK}" if smoke and r["preset"] == "paper" else r["preset"]
        label += ", 4 KiB pages" if key == "4k" else ""
        print(
            f"lstm {label:>7}: {r['parameters']:>12,} parameters, "
            f"peak {r['peak_mb']:7.0f} MB,"
            f" {r['seconds_per_step']:.3f} s/step x {r['batches_per_epoch']} steps = "
            f"{r['seconds_per_epoch']:.1f} s/epoch ({r['samples']} samples)"
        )
    ratio = rows["paper"]["seconds_per_epoch"] / rows["default"]["seconds_per_epoch"]
    print(f"paper / default seconds per epoch: {ratio:.1f}x")
    thp = rows["4k"]["seconds_per_step"] / rows["paper"]["seconds_per_step"]
    print(f"paper preset, 4 KiB pages / huge pages seconds per step: {thp:.2f}x")

    maps = TrafficMaps.load(Run(run).ttm)
    split = Run(run).split(len(maps.day))
    gp = GPForecaster(n_train=SMOKE_GP_POINTS) if smoke else GPForecaster()
    gp.fit(maps.ttm, list(split.fit), list(split.val))
    gp.predict(maps.ttm, list(split.test))
    n = len(split.test) * maps.ttm[0].size
    print(
        f"gp: fit {gp.fit_seconds_:.1f} s on {gp.n_train} points; predict {gp.predict_seconds_:.1f}"
        f" s for {n:,} entries; kernel {gp.state()['kernel']}"
    )


if __name__ == "__main__":
    main()
