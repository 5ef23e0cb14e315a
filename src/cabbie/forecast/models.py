"""Forecasters with one interface: ``fit(ttm, fit_days, val_days)``, ``predict(ttm, days)``.

``ttm[day, slot, dir, row, col]`` holds every day; a model only ever reads, for a target
(day j, slot s), the maps of days before j and, with ``recent > 0``, the slots before s of day
j. ``predict`` returns seconds, [len(days), slot, dir, row, col]. Where a model has no input
(e.g. ``last`` at the first slot of a day, or entries never observed), it falls back to the
climatology of the fitting days, so that every model is scored on the same entries.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from cabbie.forecast.data import Scaler, history, quiet

FloatArray = npt.NDArray[np.float32]


class Forecaster(Protocol):
    """What every model offers."""

    name: str

    def fit(self, ttm: FloatArray, fit_days: list[int], val_days: list[int]) -> Forecaster: ...

    def predict(self, ttm: FloatArray, days: list[int]) -> FloatArray: ...

    def state(self) -> dict[str, Any]: ...


@dataclass
class Baseline:
    """``last`` (today's previous slot), ``yesterday`` (same slot yesterday) or ``ha`` (mean of
    the same slot on the previous m days)."""

    name: str
    m: int = 4
    scaler_: Scaler | None = None

    def fit(self, ttm: FloatArray, fit_days: list[int], val_days: list[int]) -> Baseline:
        self.scaler_ = Scaler.fit(ttm, fit_days)
        return self

    def predict(self, ttm: FloatArray, days: list[int]) -> FloatArray:
        out = np.full((len(days), *ttm.shape[1:]), np.nan, dtype=np.float32)
        for i, d in enumerate(days):
            if self.name == "last":
                out[i, 1:] = ttm[d, :-1]
            elif self.name == "yesterday":
                out[i] = ttm[d - 1]
            else:
                with quiet():
                    out[i] = np.nanmean(ttm[d - self.m : d], axis=0)
        return fallback(out, self.scaler_)

    def state(self) -> dict[str, Any]:
        return {"name": self.name, "m": self.m}


def fallback(pred: FloatArray, scaler: Scaler | None) -> FloatArray:
    """Fill blank predictions with the fitting days' climatology (seconds)."""
    if scaler is None:
        raise ValueError("predict called before fit")
    clim = scaler.inverse(scaler.climatology_)[None]
    return np.where(np.isfinite(pred), pred, clim).astype(np.float32)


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
    m: int = 4
    n_train: int = 1000
    seed: int = 0
    scaler_: Scaler | None = None
    gp_: Any = None
    fit_seconds_: float = 0.0
    predict_seconds_: float = 0.0

    def _features(self, z: FloatArray, days: list[int]) -> FloatArray:
        assert self.scaler_ is not None
        h = self.scaler_.filled(history(z, days, self.m), slice(None))  # [n, m, S, 8, R, C]
        clim = np.broadcast_to(self.scaler_.climatology_, h[:, 0].shape)
        feats = np.concatenate([h, clim[:, None]], axis=1)  # [n, m+1, S, 8, R, C]
        return np.moveaxis(feats, 1, -1).reshape(-1, self.m + 1)

    def fit(self, ttm: FloatArray, fit_days: list[int], val_days: list[int]) -> GPForecaster:
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

        t = time.perf_counter()
        self.scaler_ = Scaler.fit(ttm, fit_days)
        z = self.scaler_.transform(ttm)
        x = self._features(z, fit_days)
        y = z[list(fit_days)].reshape(-1)
        obs = np.flatnonzero(np.isfinite(y))
        rng = np.random.default_rng(self.seed)
        pick = rng.choice(obs, size=min(self.n_train, len(obs)), replace=False)
        kernel = ConstantKernel(1.0) * RBF(
            length_scale=np.ones(self.m + 1), length_scale_bounds=(1e-2, 1e3)
        ) + WhiteKernel(0.1)
        self.gp_ = GaussianProcessRegressor(kernel=kernel, normalize_y=True, random_state=self.seed)
        with warnings.catch_warnings():
            # A length scale at its upper bound means that feature does not matter (ARD at work).
            warnings.simplefilter("ignore", ConvergenceWarning)
            self.gp_.fit(x[pick], y[pick])
        self.fit_seconds_ = time.perf_counter() - t
        return self

    def predict(self, ttm: FloatArray, days: list[int]) -> FloatArray:
        assert self.scaler_ is not None and self.gp_ is not None
        t = time.perf_counter()
        z = self.scaler_.transform(ttm)
        x = self._features(z, days)
        out = np.concatenate(
            [self.gp_.predict(x[i : i + 20_000]) for i in range(0, len(x), 20_000)]
        )
        pred = self.scaler_.inverse(out.reshape(len(days), *ttm.shape[1:]))
        self.predict_seconds_ = time.perf_counter() - t
        return fallback(pred, self.scaler_)

    def state(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "m": self.m,
            "n_train": self.n_train,
            "kernel": str(self.gp_.kernel_) if self.gp_ is not None else None,
            "fit_seconds": self.fit_seconds_,
            "predict_seconds": self.predict_seconds_,
        }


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
