"""The forecast stage's settings, light enough for the command line to import (no model code):
the neural presets, ``ForecastSettings`` and the forecasters' names.

``forecast.registry`` maps these names to their classes and checks, when it loads, that the two
lists agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from cabbie.errors import CabbieError
from cabbie.run import HISTORY_DAYS
from cabbie.specs import NETWORKS

#: Every forecaster, in Table II's order (``forecast.registry.FORECASTERS`` has their classes).
FORECASTER_NAMES = ("last", "yesterday", "ha", "gp", "lstm", "convlstm", "dcrnn")
#: The forecasters that need the grid's rows and columns (convolutions over the map).
GRID_ONLY = ("convlstm",)
#: The forecasters of the road graph (diffusion over its edges' links): roads only.
GRAPH_MODELS = ("dcrnn",)


class ForecastSettingError(CabbieError):
    """A forecast setting out of its range (the message names the value and what is allowed)."""


@dataclass
class Presets:
    """Hyperparameters of the neural forecasters."""

    hidden: int = 256
    fc: tuple[int, ...] = (1024, 1024)
    layers: int = 2
    optimizer: str = "adam"
    lr: float = 1e-3
    decay: float = 1.0  # learning rate multiplied by this after every epoch
    batch: int = 32
    epochs: int = 80
    patience: int = 12
    residual: bool = True  # predict the deviation from the m-day mean (HA) instead of the map
    recent: int = 2  # also feed today's k most recent slots
    conv_hidden: int = 16
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Presets:
        """Return the presets that ``dataclasses.asdict`` wrote (as JSON)."""
        return cls(**{**d, "fc": tuple(d["fc"])})


PRESETS: dict[str, Presets] = {
    # Table I of the paper: hidden 4000, FC 3500 / 3200 / 3200 (= 8XY for 20x20), lr 1 with
    # decay 0.93 per epoch, plain SGD, 2 layers, 4 steps (m), batch 10, keep probability 1.
    "paper": Presets(
        hidden=4000,
        fc=(3500, 3200),
        layers=2,
        optimizer="sgd",
        lr=1.0,
        decay=0.93,
        batch=10,
        epochs=50,
        patience=50,
        residual=False,
        recent=0,
    ),
    # A demo-sized network with the improvements that make it beat history (see docs).
    "default": Presets(),
    # The tests' size: a few seconds.
    "fast": Presets(hidden=64, fc=(256,), epochs=25, patience=6, batch=32, conv_hidden=8),
}


@dataclass(frozen=True)
class ForecastSettings:
    """The settings of a forecast stage (``cabbie forecast``'s options), checked on creation.

    ``m`` days of history per sample; ``preset`` names the neural hyperparameters (PRESETS),
    ``epochs`` overrides the preset's; ``folds`` groups of training days are each forecast
    out of sample (0: the test days only, for Table II; such a forecast cannot feed a VIN).
    """

    m: int = HISTORY_DAYS
    preset: str = "default"
    epochs: int | None = None
    folds: int = 3
    horizon: int = 1  # slots ahead: a forecast of slot s knows today's slots up to s - horizon

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ForecastSettingError(
                f"--preset {self.preset!r}: choose one of {', '.join(PRESETS)}"
            )
        for name, value in (("m", self.m), ("epochs", self.epochs), ("horizon", self.horizon)):
            if value is not None and value < 1:
                raise ForecastSettingError(f"--{name} {value}: must be at least 1")
        if self.folds < 0 or self.folds == 1:
            # One fold would hold out every training day and leave nothing to fit on.
            raise ForecastSettingError(
                f"--folds {self.folds}: must be 0 (the test days only) or at least 2"
            )

    def presets(self) -> Presets:
        """Return the neural hyperparameters: the preset, with ``epochs`` if given."""
        p = PRESETS[self.preset]
        return p if self.epochs is None else replace(p, epochs=self.epochs)


@dataclass(frozen=True)
class ForecastSpec:
    """A forecast to make (``cabbie forecast``'s options for one model): the forecaster and its
    settings and the network whose maps it forecasts, checked on creation. Its folder is
    RUN/forecast/<name> on the grid, RUN/roads/forecast/<name> on the roads."""

    model: str
    settings: ForecastSettings = field(default_factory=ForecastSettings)
    network: str = "grid"  # NETWORKS: RUN/ttm.npz's cells or RUN/roads/etm.npz's edges

    def __post_init__(self) -> None:
        check_model(self.model)
        if self.network not in NETWORKS:
            raise ForecastSettingError(
                f"--network {self.network!r}: choose one of {', '.join(NETWORKS)}"
            )
        if self.model not in models_of(self.network):
            why = (
                "needs a grid (its convolutions run over rows and columns)"
                if self.model in GRID_ONLY
                else "needs a road graph (it diffuses along the road segments' links)"
            )
            raise ForecastSettingError(
                f"--model {self.model}: {why}; on --network {self.network} choose from "
                f"{', '.join(models_of(self.network))}"
            )

    @property
    def name(self) -> str:
        """Return the forecast's folder name: the forecaster's, '-h<horizon>' past 1 slot."""
        h = self.settings.horizon
        return self.model if h == 1 else f"{self.model}-h{h}"


def check_model(name: str) -> str:
    """Return ``name`` if it names a forecaster; else raise ForecastSettingError."""
    if name not in FORECASTER_NAMES:
        raise ForecastSettingError(
            f"--model {name!r}: choose from {', '.join(FORECASTER_NAMES)} or 'all'"
        )
    return name


def parse_models(spec: str, network: str = "grid") -> list[str]:
    """Return the forecaster names of ``spec``: one name, a comma-separated list, or 'all'
    (every forecaster that runs on ``network``)."""
    if spec.strip() == "all":
        return list(models_of(network))
    names = [check_model(n.strip()) for n in spec.split(",") if n.strip()]
    if not names:
        raise ForecastSettingError(f"--model {spec!r}: name at least one forecaster")
    return names


def models_of(network: str) -> tuple[str, ...]:
    """Return the forecasters that run on ``network``'s maps (Table II's order)."""
    skip = GRAPH_MODELS if network == "grid" else GRID_ONLY
    return tuple(n for n in FORECASTER_NAMES if n not in skip)
