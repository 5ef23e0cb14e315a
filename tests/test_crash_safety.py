"""Crash safety (issue 11): `cabbie ingest`, `forecast` and `train`, SIGKILLed at seeded random
points (as subprocesses of the CLI), then re-run, end exactly as an uninterrupted run does,
including when the killed run had other settings than the re-run.

``CABBIE_CRASH_KILLS`` sets how many kill points each command gets (default 1). The forecast
and training cases take minutes on two cores, so `make test` runs the ingest case only and
`make fuzz` (which sets the variable) runs all three.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from cabbie.forecast.job import run_forecast
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.job import IngestRequest, run_ingest
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.vin.train import train

pytestmark = pytest.mark.slow

KILLS = int(os.environ.get("CABBIE_CRASH_KILLS", "1"))
#: The neural stages' cases run only when asked for (``make fuzz``).
neural = pytest.mark.skipif(
    "CABBIE_CRASH_KILLS" not in os.environ, reason="minutes long: `make fuzz` runs it"
)
CABBIE = str(Path(sys.executable).with_name("cabbie"))
GRID = CityConfig(grid_size=(6, 6))
TABLES = ("points", "rejects", "trips", "moves", "demos")
FORECAST = ["--model", "lstm", "--preset", "fast", "--folds", "2"]
TRAIN = ["--model", "simple", "--preset", "fast"]


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("crash") / "city"
    simulate_city(CityConfig(days=11, trips_per_day=60, grid_size=(6, 6)), run, report=False)
    return run


def _killed(args: list[str], at_s: float) -> None:
    """Run the CLI with ``args`` and SIGKILL it ``at_s`` seconds in (if it is still running)."""
    proc = subprocess.Popen([CABBIE, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=at_s)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()


def _timed(args: list[str]) -> float:
    """Return how long one uninterrupted run of the CLI with ``args`` takes."""
    t = time.perf_counter()
    subprocess.run([CABBIE, *args], check=True, capture_output=True)
    return time.perf_counter() - t


def _kill_points(name: str, full_s: float) -> list[float]:
    """Return KILLS seeded points in the second half of a run (the first is mostly imports)."""
    rng = random.Random(f"crash-{name}")
    return sorted(rng.uniform(0.45, 0.98) * full_s for _ in range(KILLS))


def _ingest_args(city: Path, out: Path, slot: str) -> list[str]:
    bbox = GRID.bbox
    src = str(city / "input" / "fixes.parquet")
    where = ["--out", str(out), "--bbox", bbox, "--grid", "6x6", "--tz", "Asia/Shanghai"]
    return ["ingest", src, "--format", "parquet", *where, "--slot", slot]


def _ingest_content(run: Path) -> dict[str, Any]:
    got: dict[str, Any] = {t: pq.read_table(run / f"{t}.parquet").to_pylist() for t in TABLES}
    with np.load(run / "ttm.npz") as z:
        got["ttm"] = {k: z[k].tobytes() for k in z.files if k != "cabbie_fingerprint"}
    return got


def test_a_killed_ingest_reruns_to_the_uninterrupted_run(city: Path, tmp_path: Path) -> None:
    """A re-ingest with --slot 20min over a 60min run, killed, then re-run with 60min (the old
    settings) or 20min (the new): each equals its uninterrupted ingest."""
    ref = {}
    for slot in ("60min", "20min"):
        ref[slot] = tmp_path / f"ref{slot}"
        full_s = _timed(_ingest_args(city, ref[slot], slot))
    for i, at_s in enumerate(_kill_points("ingest", full_s)):
        for rerun in ("60min", "20min"):
            out = tmp_path / f"kill{i}-{rerun}"
            shutil.copytree(ref["60min"], out)
            _killed(_ingest_args(city, out, "20min"), at_s)
            slot_s = {"60min": 3600, "20min": 1200}[rerun]
            run_ingest(
                IngestRequest(
                    "parquet",
                    city / "input" / "fixes.parquet",
                    out,
                    bbox=GRID.bbox,
                    size="6x6",
                    cfg=IngestConfig(tz="Asia/Shanghai", slot_s=slot_s),
                )
            )
            assert _ingest_content(out) == _ingest_content(ref[rerun]), f"killed at {at_s:.1f} s"


def _arrays(path: Path) -> dict[str, bytes]:
    with np.load(path) as z:
        return {k: z[k].tobytes() for k in z.files}


@neural
def test_a_killed_forecast_resumes_to_the_uninterrupted_forecast(
    city: Path, tmp_path: Path
) -> None:
    """LSTM forecasts killed mid-training, then `--resume`d, give the uninterrupted forecast.npz
    bit for bit; a checkpoint left by a forecast of other settings is never resumed."""
    ref = tmp_path / "ref"
    shutil.copytree(city, ref)
    full_s = _timed(["forecast", "--run", str(ref), *FORECAST, "--epochs", "2"])
    want = _arrays(ref / "forecast" / "lstm" / "forecast.npz")
    for i, at_s in enumerate(_kill_points("forecast", full_s)):
        out = tmp_path / f"kill{i}"
        shutil.copytree(city, out)
        _killed(["forecast", "--run", str(out), *FORECAST, "--epochs", "2"], at_s)
        run_forecast(out, "lstm", preset="fast", folds=2, epochs=2, resume=True)
        assert _arrays(out / "forecast" / "lstm" / "forecast.npz") == want, f"at {at_s:.1f} s"
    # other settings: killed with 3 epochs, resumed with 2 -> refused, started over, the same
    out = tmp_path / "other"
    shutil.copytree(city, out)
    _killed(["forecast", "--run", str(out), *FORECAST, "--epochs", "3"], full_s * 0.9)
    if list((out / "forecast" / "lstm").glob("checkpoint*.pt")):
        with pytest.raises(ValueError, match="other settings or inputs"):
            run_forecast(out, "lstm", preset="fast", folds=2, epochs=2, resume=True)
    run_forecast(out, "lstm", preset="fast", folds=2, epochs=2)
    assert _arrays(out / "forecast" / "lstm" / "forecast.npz") == want


@neural
def test_a_killed_training_resumes_to_the_uninterrupted_weights(city: Path, tmp_path: Path) -> None:
    """A VIN training killed mid-way and `--resume`d ends with the uninterrupted weights."""
    ref = tmp_path / "ref"
    shutil.copytree(city, ref)
    full_s = _timed(["train", "--run", str(ref), *TRAIN, "--epochs", "2"])
    want = torch.load(ref / "vin" / "simple-vin" / "model.pt", weights_only=True)
    for i, at_s in enumerate(_kill_points("train", full_s)):
        out = tmp_path / f"kill{i}"
        shutil.copytree(city, out)
        _killed(["train", "--run", str(out), *TRAIN, "--epochs", "2"], at_s)
        train(out, "simple", preset="fast", epochs=2, resume=True)
        got = torch.load(out / "vin" / "simple-vin" / "model.pt", weights_only=True)
        assert got.keys() == want.keys()
        assert all(torch.equal(got[k], want[k]) for k in want), f"killed at {at_s:.1f} s"
