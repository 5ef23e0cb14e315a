"""What the main job runs (``cabbie demo``, ``reproduce``, ``experiment``): its presets, light
enough for the command line to import (``pipeline`` runs them)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from cabbie.errors import CabbieError
from cabbie.forecast.settings import models_of
from cabbie.specs import MAXENT, PLANNERS, MaxEntSpec, RouterSpec, VINSpec


def _vin_specs() -> dict[str, VINSpec]:
    """Return every VIN on the last map by its name: simple-vin, <forecast>-vin, and each with
    the planners on learned costs (lstm-vin-soft, ...)."""
    kinds = [VINSpec(kind="simple", planner=p) for p in PLANNERS]
    # The VINs plan on the grid: the forecasts that run there (no dcrnn, a road-graph model).
    kinds += [VINSpec(forecast=f, planner=p) for f in models_of("grid") for p in PLANNERS]
    return {spec.name: spec for spec in kinds}


#: The trainable routers by name (their method's, the folder of seed 0): what an experiment
#: names once. Each is trained with the pipeline's preset, epochs and seeds.
ROUTER_SPECS: dict[str, RouterSpec] = {**_vin_specs(), MAXENT: MaxEntSpec()}


def router_spec(name: str) -> RouterSpec:
    """Return the spec of the trainable router ``name``; CabbieError naming the known ones."""
    if name not in ROUTER_SPECS:
        raise CabbieError(f"router {name!r}: choose one of {', '.join(ROUTER_SPECS)}")
    return ROUTER_SPECS[name]


#: The VINs of Table IV: the paper's Simple-VIN, LSTM-VIN and GS-VIN (double, GP forecast).
PAPER_VINS = ("simple-vin", "lstm-vin", "gp-vin")
#: The soft planner's ablations: no forecast (Simple-VIN), the historical average, the GP.
SOFT_ABLATIONS = ("simple-vin-soft", "ha-vin-soft", "gp-vin-soft")


@dataclass(frozen=True)
class PipelineConfig:
    """What the main job runs."""

    forecasts: tuple[str, ...] = ("ha", "gp", "lstm")
    forecast_preset: str = "default"
    #: The VINs by name (ROUTER_SPECS): the paper-faithful ones and the soft planner's on the
    #: LSTM forecast, the recommended router; `cabbie demo --full` adds the soft planner's
    #: ablations (SOFT_ABLATIONS), the hard "cost" planner is one `cabbie train --planner cost`
    #: away.
    vins: tuple[str, ...] = (*PAPER_VINS, "lstm-vin-soft")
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

    def __post_init__(self) -> None:
        for name in self.vins:
            if not isinstance(router_spec(name), VINSpec):
                raise CabbieError(f"router {name!r} is not a VIN")

    def vin_specs(self) -> list[VINSpec]:
        """Return the VINs to train: each of ``vins`` with the pipeline's preset and epochs, a
        seed each of ``seeds`` (``learned_seeds`` for the paper-faithful), no route check."""
        out = []
        for name in self.vins:
            spec = router_spec(name)
            assert isinstance(spec, VINSpec)  # checked on creation
            n = self.seeds if spec.planner != "learned" else self.learned_seeds
            base = replace(spec, preset=self.vin_preset, epochs=self.vin_epochs, score_routes=False)
            out += [replace(base, seed=seed) for seed in range(n)]
        return out


PIPELINES = {
    # `make demo`: Table IV and the recommended router in minutes on two cores (docs/results.md).
    "demo": PipelineConfig(workers=2),
    # `cabbie demo --full`: the same with the soft planner's ablations.
    "demo-full": PipelineConfig(vins=(*PAPER_VINS, "lstm-vin-soft", *SOFT_ABLATIONS), workers=2),
    "paper": PipelineConfig(forecast_preset="paper", vin_preset="paper", seeds=3, learned_seeds=3),
    # An ingested run of real data (`cabbie experiment`): every forecaster, the VINs on the
    # forecasts that matter, 3 seeds each, the demo's small presets.
    "real": PipelineConfig(
        forecasts=("last", "yesterday", "ha", "gp", "lstm", "convlstm"),
        vins=(
            *PAPER_VINS,  # the paper's, then the soft planner with no forecast and each forecast
            "simple-vin-soft",
            "lstm-vin-soft",
            *(f"{fc}-vin-soft" for fc in ("gp", "ha", "last", "yesterday", "convlstm")),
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
        "simple-vin",
        "lstm-vin",
        "simple-vin-soft",
        *(f"{fc}-vin-soft" for fc in PIPELINES["real"].forecasts),
    ),
    seeds=1,
    learned_seeds=1,
)
#: The pipelines that `cabbie experiment --preset` runs on a user's own run.
EXPERIMENTS = ("fast", "real")
