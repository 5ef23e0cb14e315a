"""The forecasting data set (the paper's Algorithm 1) and training-only statistics.

A map is whatever follows the day and slot axes: [8, R, C] moves on the grid (RUN/ttm.npz),
[E] road segments on the roads (RUN/roads/etm.npz); everything here works on any such trailing
shape. A sample predicts the map of slot ``s`` of day ``j`` from the maps of slot ``s`` on the
previous ``m`` days (``cabbie.run.HISTORY_DAYS``), optionally with the ``k`` most recent slots of
day ``j`` itself (known online; the paper does not use them). The days are split once per run
(``cabbie.run.Split``, RUN/split.json). Every statistic a model uses (scalers, the climatology
that fills blank inputs) is fitted on the fitting days only.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cabbie.errors import CabbieError

FloatArray = npt.NDArray[np.float32]


class ForecastDataError(CabbieError):
    """Data a forecaster cannot be fitted on (e.g. no observed time on the fitting days)."""


@dataclass(frozen=True)
class SlotMaps:
    """The maps a forecast reads, on either network: ``values[day, slot, *entry]`` seconds (NaN:
    no data), ``count`` behind each entry, the day and slot axes, and the name of an entry (by
    its flat index over the trailing axes) for figures."""

    values: FloatArray
    count: np.ndarray
    day: np.ndarray
    slot_start: np.ndarray
    slot_s: int
    entry_name: Callable[[int], str]


@dataclass
class Scaler:
    """log1p then standardise with training-only mean and std; blanks filled by climatology.

    ``climatology[slot, *entry]``: the mean of the fitting days' observed values of that
    entry (in the scaled space); 0 (the global mean) where never observed.
    """

    mean_: float
    std_: float
    climatology_: FloatArray

    @classmethod
    def fit(cls, ttm: FloatArray, days: tuple[int, ...] | list[int]) -> Scaler:
        """Fit on ``ttm[days]`` only."""
        x = np.log1p(ttm[list(days)].astype(np.float64))
        obs = x[np.isfinite(x)]
        if obs.size == 0:
            raise ForecastDataError("no observed traverse time on the fitting days")
        mean, std = float(obs.mean()), float(obs.std() or 1.0)
        z = (x - mean) / std
        with np.errstate(invalid="ignore"), quiet():
            clim = np.nanmean(z, axis=0)
        return cls(mean, std, np.nan_to_num(clim, nan=0.0).astype(np.float32))

    def arrays(self) -> dict[str, np.ndarray]:
        """Return the fitted statistics as plain arrays (for an .npz)."""
        return {
            "scaler_mean": np.array(self.mean_, dtype=np.float64),
            "scaler_std": np.array(self.std_, dtype=np.float64),
            "scaler_climatology": self.climatology_,
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> Scaler:
        """Return the scaler that :meth:`arrays` wrote."""
        return cls(
            float(arrays["scaler_mean"]),
            float(arrays["scaler_std"]),
            np.asarray(arrays["scaler_climatology"], dtype=np.float32),
        )

    def transform(self, ttm: np.ndarray) -> FloatArray:
        """Return scaled values (NaN stays NaN)."""
        return ((np.log1p(ttm.astype(np.float64)) - self.mean_) / self.std_).astype(np.float32)

    def inverse(self, z: np.ndarray) -> FloatArray:
        """Return traverse times in seconds from scaled values."""
        return np.expm1(np.asarray(z, dtype=np.float64) * self.std_ + self.mean_).astype(np.float32)

    def filled(self, z: np.ndarray, slot: np.ndarray | slice) -> FloatArray:
        """Return ``z[..., slot, *entry]`` with NaN replaced by the climatology."""
        return np.where(np.isfinite(z), z, self.climatology_[slot]).astype(np.float32)


@contextmanager
def quiet() -> Iterator[None]:
    """Silence numpy's 'mean of empty slice' warnings (blank entries are expected)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def history(z: FloatArray, days: list[int] | tuple[int, ...], m: int) -> FloatArray:
    """Return X[sample, step, slot, *entry]: the m previous days' maps of each day."""
    return (
        np.stack([z[d - m : d] for d in days])
        if len(days)
        else np.zeros((0, m, *z.shape[1:]), np.float32)
    )


def recent(
    z: FloatArray, days: list[int] | tuple[int, ...], k: int, horizon: int = 1
) -> FloatArray:
    """Return R[sample, slot, k, *entry]: for each slot s, the k slots of the same day that end
    ``horizon`` slots before it, s-horizon-k+1 .. s-horizon (NaN before the first slot): what
    is known when slot s is forecast ``horizon`` slots ahead."""
    n_slots = z.shape[1]
    out = np.full((len(days), n_slots, k, *z.shape[2:]), np.nan, dtype=np.float32)
    for i, d in enumerate(days):
        for j in range(1, k + 1):
            shift = horizon - 1 + j
            if shift < n_slots:
                out[i, shift:, k - j] = z[d, : n_slots - shift]
    return out
