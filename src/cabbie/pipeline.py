"""The main job, end to end: built-in city -> ingest -> forecasts -> VINs -> evaluation.

``cabbie demo`` runs it with small presets (minutes on two cores), ``cabbie reproduce`` with the
paper's (Table I forecaster, Table III VIN: 200 epochs). Every stage whose output exists is
skipped, so an interrupted run picks up where it stopped (and the neural stages resume from
their own checkpoints).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

Progress = Callable[[str, int, int], None]
Say = Callable[[str], None]


@dataclass(frozen=True)
class PipelineConfig:
    """What the main job runs."""

    forecasts: tuple[str, ...] = ("ha", "gp", "lstm")
    forecast_preset: str = "default"
    vins: tuple[tuple[str, str], ...] = (("simple", "lstm"), ("double", "lstm"), ("double", "gp"))
    vin_preset: str = "demo"
    seeds: int = 3
    days: int = 21
    trips_per_day: int = 2400
    grid: tuple[int, int] = (20, 20)
    city_seed: int = 0
    forecast_epochs: int | None = None  # None: the preset's
    vin_epochs: int | None = None


PIPELINES = {
    "demo": PipelineConfig(),
    "paper": PipelineConfig(forecast_preset="paper", vin_preset="paper"),
}


def run_pipeline(
    out: Path,
    cfg: PipelineConfig,
    *,
    progress: Progress | None = None,
    say: Say = print,
) -> dict[str, Any]:
    """Run every stage into ``out``; return the evaluation results (see evaluation.job)."""
    from cabbie.evaluation.job import evaluate
    from cabbie.forecast.job import run_forecast
    from cabbie.simulate.city import CityConfig
    from cabbie.simulate.scenario import simulate_city
    from cabbie.vin.train import train, vin_name

    t_all = time.perf_counter()

    def stage(name: str, done: bool, fn: Callable[[], object]) -> None:
        if done:
            say(f"{name}: done before, kept")
            return
        t = time.perf_counter()
        fn()
        say(f"{name}: {time.perf_counter() - t:.0f} s")

    city = CityConfig(
        days=cfg.days, trips_per_day=cfg.trips_per_day, grid_size=cfg.grid, seed=cfg.city_seed
    )
    stage(
        "built-in city + ingest",
        (out / "demos.parquet").exists() and (out / "truth" / "scenario.json").exists(),
        lambda: simulate_city(city, out, progress=progress),
    )
    for name in cfg.forecasts:
        stage(
            f"forecast {name}",
            (out / "forecast" / name / "metrics.json").exists(),
            lambda name=name: run_forecast(  # type: ignore[misc]
                out,
                name,
                preset=cfg.forecast_preset,
                epochs=cfg.forecast_epochs,
                resume=True,
                progress=progress,
            ),
        )
    for seed in range(cfg.seeds):
        for kind, fc in cfg.vins:
            name = vin_name(kind, fc, seed)
            stage(
                f"train {name}",
                (out / "vin" / name / "metrics.json").exists(),
                lambda kind=kind, fc=fc, seed=seed: train(  # type: ignore[misc]
                    out,
                    kind,
                    forecast=fc,
                    preset=cfg.vin_preset,
                    epochs=cfg.vin_epochs,
                    seed=seed,
                    resume=True,
                    progress=progress,
                    score_routes=False,
                ),
            )
    t = time.perf_counter()
    results = evaluate(out, progress=progress)
    say(
        f"evaluate: {time.perf_counter() - t:.0f} s; all stages {time.perf_counter() - t_all:.0f} s"
    )
    return results
