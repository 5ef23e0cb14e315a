"""The one list of forecasters: a name per model, the class that makes it.

Adding a forecaster is a class with the members of ``models.Forecaster`` and one line here; the
CLI's ``--model`` help, ``--model all``, Table II's order and loading a saved model follow.
"""

from __future__ import annotations

from pathlib import Path

from cabbie.forecast.models import Baseline, Forecaster, GPForecaster, Hooks
from cabbie.forecast.neural import NeuralForecaster
from cabbie.forecast.settings import FORECASTER_NAMES, ForecastSettings, check_model
from cabbie.forecast.store import CONFIG, CheckpointError, read_config

FORECASTERS: dict[str, type[Forecaster]] = {
    "last": Baseline,
    "yesterday": Baseline,
    "ha": Baseline,
    "gp": GPForecaster,
    "lstm": NeuralForecaster,
    "convlstm": NeuralForecaster,
    "dcrnn": NeuralForecaster,
}
if tuple(FORECASTERS) != FORECASTER_NAMES:  # the command line reads the names alone
    raise ImportError("forecast.registry and forecast.settings list other forecasters")


def make_forecaster(
    name: str, settings: ForecastSettings | None = None, hooks: Hooks | None = None
) -> Forecaster:
    """Return the unfitted forecaster ``name`` with ``settings`` (default: the defaults)."""
    cls = FORECASTERS[check_model(name)]
    return cls.create(name, settings or ForecastSettings(), hooks or Hooks())


def load_forecaster(folder: Path) -> Forecaster:
    """Return the fitted forecaster saved in ``folder`` (no code runs from its files)."""
    name = read_config(folder)["name"]
    if not isinstance(name, str) or name not in FORECASTERS:
        raise CheckpointError(f"{folder / CONFIG}: unknown forecaster {name!r}")
    return FORECASTERS[name].load(folder)
