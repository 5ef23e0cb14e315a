"""Reward maps as model inputs: the paper's eq. (12) transform of traverse times."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from cabbie.grid import Grid


@dataclass
class RewardTransform:
    """Eq. (12) of the paper: traverse times min-max scaled into rewards in [-1, 0].

    As printed, eq. (12) reads ``(TTM - max) / (max - min)``, which gives the fastest move -1 and
    the slowest 0; we use ``-(TTM - min) / (max - min)`` so that a slower move is a lower reward
    (fastest 0, slowest -1), which is what value iteration on a reward needs. ``max`` and ``min``
    are fitted on the training days only. ``upper_quantile`` < 1 uses that
    quantile as ``max`` (times above it map to -1), so a few GPS outliers cannot squash every
    other reward towards 0. Blank entries and moves off the map get ``blank`` (a large negative).
    """

    blank: float = -5.0
    upper_quantile: float = 1.0
    max_: float | None = None
    min_: float | None = None

    def fit(self, ttm: npt.NDArray[np.floating], train_days: npt.ArrayLike) -> RewardTransform:
        """Fit max and min on ``ttm[train_days]``; return self."""
        obs = np.asarray(ttm)[np.asarray(train_days)]
        obs = obs[np.isfinite(obs)]
        if obs.size == 0:
            raise ValueError("no observed traverse times on the training days")
        self.min_ = float(obs.min())
        self.max_ = float(np.quantile(obs, self.upper_quantile))
        return self

    def transform(self, ttm: npt.NDArray[np.floating], grid: Grid) -> npt.NDArray[np.float32]:
        """Return rewards of the same shape as ``ttm`` ([..., 8, rows, cols])."""
        if self.max_ is None or self.min_ is None:
            raise ValueError("RewardTransform.transform called before fit")
        span = max(self.max_ - self.min_, 1e-9)
        r = -(np.minimum(np.asarray(ttm, dtype=np.float64), self.max_) - self.min_) / span
        r = np.where(np.isfinite(r), r, self.blank)
        r = np.where(grid.valid_moves(), r, self.blank)
        return r.astype(np.float32)
