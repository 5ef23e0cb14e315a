"""The main job, end to end: built-in city -> ingest -> forecasts -> VINs -> evaluation.

``cabbie demo`` runs it with small presets (minutes on two cores), ``cabbie reproduce`` with the
paper's (Table I forecaster, Table III VIN: 200 epochs). A stage is skipped only when its own
record (``stage.json``: a fingerprint of its settings and input artifacts) matches what it would
do now, so an interrupted run picks up where it stopped, a changed setting redoes what depends
on it, and the neural stages resume from their own checkpoints.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from cabbie.evaluation.job import evaluate, evaluate_done
from cabbie.forecast.job import forecast_done, forecast_resumable, run_forecast
from cabbie.maxent.train import maxent_done, model_name, train_maxent
from cabbie.progress import Progress
from cabbie.run import Run, fingerprint
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.vin.train import resumable, train, train_done, vin_name

Say = Callable[[str], None]


@dataclass(frozen=True)
class PipelineConfig:
    """What the main job runs."""

    forecasts: tuple[str, ...] = ("ha", "gp", "lstm")
    forecast_preset: str = "default"
    #: (model, forecast, planner): the paper-faithful VINs ("learned") and the best planner's
    #: ("soft"; the hard "cost" planner stays one `cabbie train --planner cost` away). The demo
    #: trains the soft planner on the LSTM forecast and on none (the Simple-VIN) only: a third
    #: soft model would take it past 15 minutes (docs/results.md).
    vins: tuple[tuple[str, str, str], ...] = (
        ("simple", "lstm", "learned"),
        ("double", "lstm", "learned"),
        ("double", "gp", "learned"),
        ("simple", "lstm", "soft"),
        ("double", "lstm", "soft"),
    )
    vin_preset: str = "demo"
    seeds: int = 1  # training seeds of the soft planner's models
    learned_seeds: int = 1  # of the paper-faithful models
    days: int = 21
    trips_per_day: int = 2400
    grid: tuple[int, int] = (20, 20)
    city_seed: int = 0
    regime: str = "default"  # the built-in city's traffic (simulate.city.REGIMES)
    forecast_epochs: int | None = None  # None: the preset's
    vin_epochs: int | None = None
    maxent: bool = True  # the MaxEnt IRL baseline (seed 0), after the VINs
    maxent_epochs: int | None = None  # None: MaxEntConfig's
    city: bool = True  # make the built-in city first; False: OUT is a run ingested by the user


PIPELINES = {
    "demo": PipelineConfig(),
    "paper": PipelineConfig(forecast_preset="paper", vin_preset="paper", seeds=3, learned_seeds=3),
    # An ingested run of real data (`cabbie experiment`): every forecaster, the VINs on the
    # forecasts that matter, 3 seeds each, the demo's small presets.
    "real": PipelineConfig(
        forecasts=("last", "yesterday", "ha", "gp", "lstm", "convlstm"),
        vins=(
            *PipelineConfig.vins,  # the demo's, then the cost planner on every other forecast
            *(("double", fc, "soft") for fc in ("gp", "ha", "last", "yesterday", "convlstm")),
        ),
        seeds=3,
        learned_seeds=3,
        city=False,
    ),
}
# `cabbie experiment --preset fast` (`make sf`): the same forecasters on their fast preset, one
# seed, 9 VINs (the paper's Simple- and LSTM-VIN, the soft planner with no forecast and with each
# forecast): about half an hour on this 2-core machine (docs/results.md).
PIPELINES["fast"] = replace(
    PIPELINES["real"],
    forecast_preset="fast",
    vins=(
        ("simple", "lstm", "learned"),
        ("double", "lstm", "learned"),
        ("simple", "lstm", "soft"),
        *(("double", fc, "soft") for fc in PIPELINES["real"].forecasts),
    ),
    seeds=1,
    learned_seeds=1,
)
#: The pipelines that `cabbie experiment --preset` runs on a user's own run.
EXPERIMENTS = ("fast", "real")


def run_pipeline(
    out: Path,
    cfg: PipelineConfig,
    *,
    progress: Progress | None = None,
    say: Say = print,
) -> dict[str, Any]:
    """Run every stage into ``out``; return the evaluation results (see evaluation.job)."""
    t_all = time.perf_counter()
    run = Run(out)

    def stage(name: str, done: bool, fn: Callable[[], object]) -> None:
        if done:
            say(f"{name}: done before with the same settings and inputs, kept")
            return
        t = time.perf_counter()
        fn()
        say(f"{name}: {time.perf_counter() - t:.0f} s")

    city = CityConfig.with_regime(
        cfg.regime,
        days=cfg.days,
        trips_per_day=cfg.trips_per_day,
        grid_size=cfg.grid,
        seed=cfg.city_seed,
    )
    city_fp = fingerprint({"city": city.settings()})

    def make_city() -> None:
        simulate_city(city, out, progress=progress)
        run.mark_done(run.truth_dir, city_fp, stage="city")

    if cfg.city:
        stage("built-in city + ingest", run.stage_done(run.truth_dir, city_fp), make_city)
    else:
        run.read_manifest()  # an ingested run, or a clear error
    fc_settings: dict[str, Any] = {"preset": cfg.forecast_preset, "epochs": cfg.forecast_epochs}
    for name in cfg.forecasts:
        stage(
            f"forecast {name}",
            forecast_done(out, name, **fc_settings),
            lambda name=name: run_forecast(  # type: ignore[misc]
                out,
                name,
                resume=forecast_resumable(out, name, **fc_settings),
                progress=progress,
                **fc_settings,
            ),
        )
    for kind, fc, planner in cfg.vins:
        for seed in range(cfg.seeds if planner != "learned" else cfg.learned_seeds):
            vin: dict[str, Any] = {
                "forecast": fc,
                "preset": cfg.vin_preset,
                "epochs": cfg.vin_epochs,
                "seed": seed,
                "score_routes": False,
                "planner": planner,
            }
            stage(
                f"train {vin_name(kind, fc, seed, planner)}",
                train_done(out, kind, **vin),
                lambda kind=kind, vin=vin: train(  # type: ignore[misc]
                    out, kind, resume=resumable(out, kind, **vin), progress=progress, **vin
                ),
            )
    if cfg.maxent:
        me: dict[str, Any] = {"epochs": cfg.maxent_epochs, "seed": 0}
        stage(
            f"train {model_name(0)}",
            maxent_done(out, **me),
            lambda: train_maxent(out, progress=progress, **me),
        )
    t = time.perf_counter()
    if evaluate_done(out):
        say("evaluate: done before with the same settings and inputs, kept")
        results: dict[str, Any] = Run(out).read_results()
    else:
        results = evaluate(out, progress=progress)
    say(
        f"evaluate: {time.perf_counter() - t:.0f} s; all stages {time.perf_counter() - t_all:.0f} s"
    )
    return results
