"""The forecasting data set (the paper's Algorithm 1), day splits and training-only statistics.

A sample predicts the map of slot ``s`` of day ``j`` from the maps of slot ``s`` on the previous
``m`` days (default 4), optionally with the ``k`` most recent slots of day ``j`` itself (known
online; the paper does not use them). Days are split in time order: the first target days are
for training (the last ``n_val`` of them held out for early stopping and model selection), the
last ``n_test`` for testing. Every statistic a model uses (scalers, the climatology that fills
blank inputs) is fitted on the fitting days only.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float32]


class ForecastDataError(ValueError):
    """Too few days for the requested history and split."""


@dataclass(frozen=True)
class Split:
    """Target-day indices (into the maps' day axis) of each role, in time order."""

    fit: tuple[int, ...]
    val: tuple[int, ...]
    test: tuple[int, ...]

    @property
    def train(self) -> tuple[int, ...]:
        """Return fit + validation days (the training range)."""
        return tuple(sorted(self.fit + self.val))

    def role(self, day: int) -> str:
        """Return 'fit', 'val', 'test' or 'history' (a day with no forecast target)."""
        for name in ("fit", "val", "test"):
            if day in getattr(self, name):
                return name
        return "history"


def split_days(n_days: int, *, m: int = 4, n_test: int = 3, n_val: int = 2) -> Split:
    """Return the time-ordered split of the target days ``m .. n_days-1``.

    With 21 days and m = 4 that is 17 target days: 14 for training (as in the paper; the last 2
    held out for validation) and the last 3 for testing.
    """
    targets = list(range(m, n_days))
    if len(targets) < n_test + n_val + 1:
        raise ForecastDataError(
            f"{n_days} days leave {len(targets)} target days after m={m} days of history; "
            f"need at least {n_test + n_val + 1} (test {n_test}, validation {n_val}, fit >= 1)"
        )
    test = targets[len(targets) - n_test :]
    train = targets[: len(targets) - n_test]
    return Split(
        fit=tuple(train[: len(train) - n_val]),
        val=tuple(train[len(train) - n_val :]),
        test=tuple(test),
    )


@dataclass
class Scaler:
    """log1p then standardise with training-only mean and std; blanks filled by climatology.

    ``climatology[slot, dir, row, col]``: the mean of the fitting days' observed values of that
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

    def transform(self, ttm: np.ndarray) -> FloatArray:
        """Return scaled values (NaN stays NaN)."""
        return ((np.log1p(ttm.astype(np.float64)) - self.mean_) / self.std_).astype(np.float32)

    def inverse(self, z: np.ndarray) -> FloatArray:
        """Return traverse times in seconds from scaled values."""
        return np.expm1(np.asarray(z, dtype=np.float64) * self.std_ + self.mean_).astype(np.float32)

    def filled(self, z: np.ndarray, slot: np.ndarray | slice) -> FloatArray:
        """Return ``z[..., slot, dir, row, col]`` with NaN replaced by the climatology."""
        return np.where(np.isfinite(z), z, self.climatology_[slot]).astype(np.float32)


@contextmanager
def quiet() -> Iterator[None]:
    """Silence numpy's 'mean of empty slice' warnings (blank entries are expected)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def history(z: FloatArray, days: list[int] | tuple[int, ...], m: int) -> FloatArray:
    """Return X[sample, step, slot, dir, row, col]: the m previous days' maps of each day."""
    return (
        np.stack([z[d - m : d] for d in days])
        if len(days)
        else np.zeros((0, m, *z.shape[1:]), np.float32)
    )


def recent(z: FloatArray, days: list[int] | tuple[int, ...], k: int) -> FloatArray:
    """Return R[sample, slot, k, dir, row, col]: the k slots before each slot, same day (NaN
    before the first slot)."""
    n_slots = z.shape[1]
    out = np.full((len(days), n_slots, k, *z.shape[2:]), np.nan, dtype=np.float32)
    for i, d in enumerate(days):
        for j in range(1, k + 1):
            out[i, j:, k - j] = z[d, : n_slots - j]
    return out
