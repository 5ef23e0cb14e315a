"""What the main job runs (``cabbie demo``, ``reproduce``, ``experiment``): its presets, light
enough for the command line to import (``pipeline`` runs them)."""

from __future__ import annotations

from dataclasses import dataclass, replace

#: The VINs of Table IV: the paper's Simple-VIN, LSTM-VIN and GS-VIN (double, GP forecast).
PAPER_VINS = (
    ("simple", "lstm", "learned"),
    ("double", "lstm", "learned"),
    ("double", "gp", "learned"),
)
#: The soft planner's ablations: no forecast (Simple-VIN), the historical average, the GP.
SOFT_ABLATIONS = (("simple", "lstm", "soft"), ("double", "ha", "soft"), ("double", "gp", "soft"))


@dataclass(frozen=True)
class PipelineConfig:
    """What the main job runs."""

    forecasts: tuple[str, ...] = ("ha", "gp", "lstm")
    forecast_preset: str = "default"
    #: (model, forecast, planner): the paper-faithful VINs ("learned") and the best planner's
    #: ("soft") on the LSTM forecast, the recommended router; `cabbie demo --full` adds the
    #: soft planner's ablations (SOFT_ABLATIONS), the hard "cost" planner is one `cabbie train
    #: --planner cost` away.
    vins: tuple[tuple[str, str, str], ...] = (*PAPER_VINS, ("double", "lstm", "soft"))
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
    #: Forecasts and trainings at a time, each in a one-thread process (1: in this process).
    workers: int = 1


PIPELINES = {
    # `make demo`: Table IV and the recommended router in minutes on two cores (docs/results.md).
    "demo": PipelineConfig(workers=2),
    # `cabbie demo --full`: the same with the soft planner's ablations.
    "demo-full": PipelineConfig(
        vins=(*PAPER_VINS, ("double", "lstm", "soft"), *SOFT_ABLATIONS), workers=2
    ),
    "paper": PipelineConfig(forecast_preset="paper", vin_preset="paper", seeds=3, learned_seeds=3),
    # An ingested run of real data (`cabbie experiment`): every forecaster, the VINs on the
    # forecasts that matter, 3 seeds each, the demo's small presets.
    "real": PipelineConfig(
        forecasts=("last", "yesterday", "ha", "gp", "lstm", "convlstm"),
        vins=(
            *PAPER_VINS,  # the paper's, then the soft planner with no forecast and each forecast
            ("simple", "lstm", "soft"),
            ("double", "lstm", "soft"),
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
