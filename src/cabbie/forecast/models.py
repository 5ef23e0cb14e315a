"""Forecasters with one interface (:class:`Forecaster`), their settings, baselines and the GP.

``ttm[day, slot, *entry]`` holds every day (a map is [dir, row, col] on the grid, [edge] on the
roads); a model only ever reads, for a target
(day j, slot s), the maps of days before j and, with ``recent > 0``, the slots before s of day
j. ``predict`` returns seconds, [len(days), slot, *entry]. Where a model has no input
(e.g. ``last`` at the first slot of a day, or entries never observed), it falls back to the
climatology of the fitting days, so that every model is scored on the same entries.

Adding a forecaster: a class with the members of :class:`Forecaster` and one line in
``cabbie.forecast.registry.FORECASTERS``.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Self

import numpy as np
import numpy.typing as npt
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Kernel, WhiteKernel

from cabbie.forecast.data import Scaler, history, quiet
from cabbie.forecast.settings import ForecastSettings
from cabbie.forecast.store import read_arrays, read_config, save_model
from cabbie.progress import Progress
from cabbie.run import HISTORY_DAYS

FloatArray = npt.NDArray[np.float32]
SCALER_KEYS = ("scaler_mean", "scaler_std", "scaler_climatology")
#: Predictions are computed this many samples at a time (bounds the GP's kernel matrix).
GP_CHUNK = 20_000


@dataclass(frozen=True)
class Hooks:
    """What a fit may do besides fitting: checkpoint to (and resume from) a file, report
    progress; and what it may know besides the maps: on the roads, ``adjacency`` [2, L], the
    pairs (a, b) of edges where b continues a (``RoadNetwork.edge_links``). Models that train
    in one step, or see no graph, ignore them."""

    checkpoint: Path | None = None
    resume: bool = False
    progress: Progress | None = None
    adjacency: np.ndarray | None = None


class Forecaster(Protocol):
    """What every model offers; ``FORECASTERS`` maps each name to a class with these members."""

    name: str

    @classmethod
    def create(cls, name: str, settings: ForecastSettings, hooks: Hooks) -> Self:
        """Return an unfitted model called ``name`` with ``settings``."""
        ...

    def config(self) -> dict[str, Any]:
        """Return every setting that shapes the forecasts (JSON; saved and fingerprinted)."""
        ...

    def fit(self, ttm: FloatArray, fit_days: list[int], val_days: list[int]) -> Self:
        """Fit on ``fit_days`` (``val_days`` for early stopping); return self."""
        ...

    def predict(self, ttm: FloatArray, days: list[int]) -> FloatArray:
        """Return the forecast of every slot of ``days`` in seconds."""
        ...

    def state(self) -> dict[str, Any]:
        """Return the settings and what fitting found (params.json, metrics.json's model)."""
        ...

    def save(self, folder: Path) -> None:
        """Write the fitted model into ``folder`` (plain arrays and JSON; no pickles)."""
        ...

    @classmethod
    def load(cls, folder: Path) -> Self:
        """Return the fitted model that :meth:`save` wrote into ``folder``."""
        ...


@dataclass
class Baseline:
    """``last`` (today's previous slot), ``yesterday`` (same slot yesterday) or ``ha`` (mean of
    the same slot on the previous m days)."""

    name: str
    m: int = HISTORY_DAYS
    horizon: int = 1  # ``last`` is the slot this many before the target
    scaler_: Scaler | None = None

    @classmethod
    def create(cls, name: str, settings: ForecastSettings, hooks: Hooks) -> Baseline:
        return cls(name, m=settings.m, horizon=settings.horizon if name == "last" else 1)

    def config(self) -> dict[str, Any]:
        return {"name": self.name, "m": self.m, **horizon_of(self.horizon)}

    def fit(self, ttm: FloatArray, fit_days: list[int], val_days: list[int]) -> Baseline:
        self.scaler_ = Scaler.fit(ttm, fit_days)
        return self

    def predict(self, ttm: FloatArray, days: list[int]) -> FloatArray:
        out = np.full((len(days), *ttm.shape[1:]), np.nan, dtype=np.float32)
        for i, d in enumerate(days):
            if self.name == "last":
                h = self.horizon
                out[i, h:] = ttm[d, : ttm.shape[1] - h]
            elif self.name == "yesterday":
                out[i] = ttm[d - 1]
            else:
                with quiet():
                    out[i] = np.nanmean(ttm[d - self.m : d], axis=0)
        return fallback(out, self.scaler_)

    def state(self) -> dict[str, Any]:
        return self.config()

    def save(self, folder: Path) -> None:
        assert self.scaler_ is not None
        save_model(folder, self.config(), self.scaler_.arrays())

    @classmethod
    def load(cls, folder: Path) -> Baseline:
        c = read_config(folder, ("name", "m"))
        model = cls(str(c["name"]), m=int(c["m"]), horizon=int(c.get("horizon", 1)))
        model.scaler_ = Scaler.from_arrays(read_arrays(folder, SCALER_KEYS))
        return model


def horizon_of(horizon: int) -> dict[str, int]:
    """Return the horizon as a config entry; none at 1 slot (the configs, and so the
    fingerprints, of forecasts made before horizons stay what they were)."""
    return {} if horizon == 1 else {"horizon": horizon}


def fallback(pred: FloatArray, scaler: Scaler | None) -> FloatArray:
    """Fill blank predictions with the fitting days' climatology (seconds)."""
    if scaler is None:
        raise ValueError("predict called before fit")
    clim = scaler.inverse(scaler.climatology_)[None]
    return np.where(np.isfinite(pred), pred, clim).astype(np.float32)


GP_KEYS = ("gp_x", "gp_alpha", "gp_y_mean", "gp_y_std", "gp_constant", "gp_length", "gp_noise")


def gp_kernel(m: int) -> Kernel:
    """Return the GP's kernel before fitting: constant x ARD RBF over m + 1 features + noise."""
    return ConstantKernel(1.0) * RBF(
        length_scale=np.ones(m + 1), length_scale_bounds=(1e-2, 1e3)
    ) + WhiteKernel(0.1)


@dataclass
class GPState:
    """A fitted GP as plain arrays: the posterior mean at x is ``k(x, X) @ alpha``, rescaled."""

    kernel: Kernel  # with the fitted hyperparameters
    x: np.ndarray  # the training inputs
    alpha: np.ndarray  # K(X, X)^-1 y of the standardised targets
    y_mean: np.ndarray  # the targets' mean and std (the standardisation undone on predict)
    y_std: np.ndarray

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Return the posterior mean at ``x``."""
        return self.y_std * (self.kernel(x, self.x) @ self.alpha) + self.y_mean

    def arrays(self) -> dict[str, np.ndarray]:
        """Return everything as arrays (the kernel as its hyperparameters)."""
        p = self.kernel.get_params()
        return {
            "gp_x": self.x,
            "gp_alpha": self.alpha,
            "gp_y_mean": self.y_mean,
            "gp_y_std": self.y_std,
            "gp_constant": np.array(p["k1__k1__constant_value"], dtype=np.float64),
            "gp_length": np.asarray(p["k1__k2__length_scale"], dtype=np.float64),
            "gp_noise": np.array(p["k2__noise_level"], dtype=np.float64),
        }

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> GPState:
        """Return the GP that :meth:`arrays` wrote."""
        kernel = ConstantKernel(float(a["gp_constant"])) * RBF(
            length_scale=a["gp_length"]
        ) + WhiteKernel(float(a["gp_noise"]))
        return cls(kernel, a["gp_x"], a["gp_alpha"], a["gp_y_mean"], a["gp_y_std"])


@dataclass
class GPForecaster:
    """Gaussian process regression (the paper's "GS" comparison), one shared kernel.

    Each (slot, dir, cell) entry is a sample with features: its scaled values on the previous m
    days (blanks filled with the climatology) and its climatology; the target is its scaled
    value today. One GP with an ARD RBF kernel (a learned length scale per feature) plus a
    learned white-noise level, on standardised targets, is fitted on a random subsample of the
    fitting days' observed entries: per-entry GPs would each have at most ~14 points, and an
    exact GP on all ~10^5 points is out of reach (O(n^3)). ``n_train`` sets the subsample.
    """

    name: str = "gp"
    m: int = HISTORY_DAYS
    n_train: int = 1000
    seed: int = 0
    scaler_: Scaler | None = None
    gp_: GPState | None = None
    fit_seconds_: float = 0.0
    predict_seconds_: float = 0.0

    @classmethod
    def create(cls, name: str, settings: ForecastSettings, hooks: Hooks) -> GPForecaster:
        return cls(name, m=settings.m)

    def config(self) -> dict[str, Any]:
        return {"name": self.name, "m": self.m, "n_train": self.n_train, "seed": self.seed}

    def _features(self, z: FloatArray, days: list[int]) -> FloatArray:
        assert self.scaler_ is not None
        h = self.scaler_.filled(history(z, days, self.m), slice(None))  # [n, m, S, 8, R, C]
        clim = np.broadcast_to(self.scaler_.climatology_, h[:, 0].shape)
        feats = np.concatenate([h, clim[:, None]], axis=1)  # [n, m+1, S, 8, R, C]
        return np.moveaxis(feats, 1, -1).reshape(-1, self.m + 1)

    def fit(self, ttm: FloatArray, fit_days: list[int], val_days: list[int]) -> GPForecaster:
        t = time.perf_counter()
        self.scaler_ = Scaler.fit(ttm, fit_days)
        z = self.scaler_.transform(ttm)
        x = self._features(z, fit_days)
        y = z[list(fit_days)].reshape(-1)
        obs = np.flatnonzero(np.isfinite(y))
        rng = np.random.default_rng(self.seed)
        pick = rng.choice(obs, size=min(self.n_train, len(obs)), replace=False)
        self.gp_ = _fit_gp(x[pick], y[pick], self.m, self.seed)
        self.fit_seconds_ = time.perf_counter() - t
        return self

    def predict(self, ttm: FloatArray, days: list[int]) -> FloatArray:
        assert self.scaler_ is not None and self.gp_ is not None
        t = time.perf_counter()
        z = self.scaler_.transform(ttm)
        x = self._features(z, days)
        out = np.concatenate(
            [self.gp_.predict(x[i : i + GP_CHUNK]) for i in range(0, len(x), GP_CHUNK)]
        )
        pred = self.scaler_.inverse(out.reshape(len(days), *ttm.shape[1:]))
        self.predict_seconds_ = time.perf_counter() - t
        return fallback(pred, self.scaler_)

    def state(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "m": self.m,
            "n_train": self.n_train,
            "kernel": str(self.gp_.kernel) if self.gp_ is not None else None,
            "fit_seconds": self.fit_seconds_,
            "predict_seconds": self.predict_seconds_,
        }

    def save(self, folder: Path) -> None:
        assert self.scaler_ is not None and self.gp_ is not None
        save_model(folder, self.config(), {**self.scaler_.arrays(), **self.gp_.arrays()})

    @classmethod
    def load(cls, folder: Path) -> GPForecaster:
        c = read_config(folder, ("name", "m", "n_train", "seed"))
        model = cls(str(c["name"]), m=int(c["m"]), n_train=int(c["n_train"]), seed=int(c["seed"]))
        a = read_arrays(folder, SCALER_KEYS + GP_KEYS)
        model.scaler_, model.gp_ = Scaler.from_arrays(a), GPState.from_arrays(a)
        return model


def _fit_gp(x: np.ndarray, y: np.ndarray, m: int, seed: int) -> GPState:
    """Fit the GP's hyperparameters on standardised targets; return it as arrays."""
    y_mean = np.mean(y, axis=0)
    y_std = np.std(y, axis=0)
    y_std = y_std if y_std != 0 else np.float32(1.0)
    gp = GaussianProcessRegressor(kernel=gp_kernel(m), random_state=seed)
    with warnings.catch_warnings():
        # A length scale at its upper bound means that feature does not matter (ARD at work).
        warnings.simplefilter("ignore", ConvergenceWarning)
        gp.fit(x, (y - y_mean) / y_std)
    return GPState(gp.kernel_, gp.X_train_, gp.alpha_, np.asarray(y_mean), np.asarray(y_std))
