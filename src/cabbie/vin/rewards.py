"""A VIN's inputs: the paper's eq. (12) transform of traverse times into reward maps, the maps of
a run (current and predicted) and the model inputs of (day, slot, destination) keys."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from cabbie.grid import Grid
from cabbie.known import Known
from cabbie.maps import fill_blanks
from cabbie.run import RunError, read_npz, write_npz
from cabbie.vin.model import COST_PLANNERS, VINConfig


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


@dataclass
class RewardMaps:
    """A VIN's inputs: eq. (12) reward maps of every (day, slot) and the moves it may take.

    ``current[day, slot]`` are the rewards of the map known when slot ``slot`` begins (the last
    complete slot's, or with the vehicle split the slot's map of the fit taxis); ``predicted``
    those of the forecast of that slot (a DoubleVIN's second input; None for a SimpleVIN). A
    model input adds a destination layer (:func:`model_inputs`). Inputs are looked up by
    (day, slot, destination), packed into one integer by :meth:`key`.
    """

    current: torch.Tensor  # [day, slot, 8, R, C] float32 rewards
    predicted: torch.Tensor | None  # [day, slot, 8, R, C] or None
    allowed: torch.Tensor  # [8, R, C] bool: the move stays on the map between passable cells
    grid: Grid
    dest_reward: float  # the destination layer's value at the destination cell
    #: Planner "cost" only: [day, slot, 8, R, C] 1 where the current map observed the move.
    observed: torch.Tensor | None = None
    #: Planner "cost" only: [16, R, C] per-move log(1 + fitting demonstrations) and the share
    #: of fitting slots whose map observed the move (what the roads look like).
    static: torch.Tensor | None = None

    @property
    def key_shape(self) -> tuple[int, int, int]:
        """Return (days, slots, cells): the ranges of the three parts of a key."""
        days, slots = self.current.shape[:2]
        return int(days), int(slots), self.grid.n_cells

    def key(self, day: np.ndarray, slot: np.ndarray, dest: np.ndarray) -> np.ndarray:
        """Return one integer per (day, slot, destination node): the identity of a model input.

        Keys sort like the (day, slot, dest) triples they pack (row-major over ``key_shape``).
        """
        return np.ravel_multi_index((day, slot, dest), self.key_shape).astype(np.int64)

    def unkey(self, key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (day, slot, dest) of each key (the inverse of :meth:`key`)."""
        day, slot, dest = np.unravel_index(key, self.key_shape)
        return day.astype(np.int64), slot.astype(np.int64), dest.astype(np.int64)


def model_inputs(
    rewards: RewardMaps, day: np.ndarray, slot: np.ndarray, dest: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Return the model inputs [n, 9, R, C] (current, and predicted) of (day, slot, dest) keys:
    the 8 rewards of the slot's map and a destination layer."""
    rows, cols = rewards.grid.rows, rewards.grid.cols
    goal = torch.zeros(len(day), 1, rows, cols)
    r, c = rewards.grid.cell(dest)
    goal[torch.arange(len(day)), 0, torch.from_numpy(r), torch.from_numpy(c)] = rewards.dest_reward
    d, s = torch.from_numpy(day), torch.from_numpy(slot)
    parts = [rewards.current[d, s]]
    if rewards.observed is not None and rewards.static is not None:
        parts += [rewards.observed[d, s], rewards.static.expand(len(day), -1, -1, -1)]
    cur = torch.cat([*parts, goal], dim=1)
    pred = None
    if rewards.predicted is not None:
        pred = torch.cat([rewards.predicted[d, s], goal], dim=1)
    return cur, pred


@dataclass(frozen=True)
class InputFit:
    """A VIN's fitted input transform, saved with the model (RUN/vin/<name>/inputs.npz) so that
    every router built from it sees the inputs it was trained on: the eq. (12) scaler's min and
    max (planner "learned"), or the cost planners' static per-move features [16, R, C]."""

    reward_min: float = float("nan")
    reward_max: float = float("nan")
    static: np.ndarray | None = None

    def save(self, path: Path) -> None:
        """Write the fit to ``path`` (npz, no pickles), atomically."""
        arrays: dict[str, Any] = {"reward_min": self.reward_min, "reward_max": self.reward_max}
        if self.static is not None:
            arrays["static"] = self.static
        write_npz(path, **arrays)

    @classmethod
    def load(cls, path: Path, *, static: bool, made_by: str) -> InputFit:
        """Return the fit saved at ``path`` (with static features: a cost planner's);
        ArtifactError naming it if missing or damaged."""
        keys = ("reward_min", "reward_max", *(("static",) if static else ()))
        z = read_npz(path, keys, made_by=made_by)
        return cls(float(z["reward_min"]), float(z["reward_max"]), z.get("static"))


def fit_inputs(
    known: Known, cfg: VINConfig, *, current_raw: np.ndarray, ttm: np.ndarray, fit_moves: np.ndarray
) -> InputFit:
    """Return the input transform of a VIN trained on ``known``'s fitting days: eq. (12)'s
    scaler fitted on the GPS maps ``ttm`` of the fitting days (the current maps under the
    vehicle split), or the cost planners' static features from the fitting demonstrations per
    move ``fit_moves[8, R, C]`` and how often the current maps ``current_raw`` observed each."""
    if cfg.planner in COST_PLANNERS:
        seen = np.isfinite(current_raw[known.fit_days]).mean(axis=(0, 1))
        return InputFit(static=np.concatenate([np.log1p(fit_moves), seen]).astype(np.float32))
    src = current_raw if known.split == "vehicles" else ttm
    rt = RewardTransform(blank=cfg.blank, upper_quantile=0.99).fit(src, known.fit_days)
    assert rt.min_ is not None and rt.max_ is not None
    return InputFit(reward_min=rt.min_, reward_max=rt.max_)


def reward_maps(
    known: Known,
    cfg: VINConfig,
    fit: InputFit,
    *,
    forecast: str | None,
    current_raw: np.ndarray | None = None,
) -> RewardMaps:
    """Return a VIN's inputs on ``known`` through its fitted transform: the current maps
    (``current_raw``, else ``known.current_raw``; seconds, NaN: none) and, for a double model,
    the forecast ``forecast`` (``Known.predicted``). Planner "learned": eq. (12) rewards;
    "cost" and "soft": the filled times (:func:`cost_inputs`)."""
    cur = known.current_raw if current_raw is None else current_raw
    pred = known.predicted(forecast) if forecast else None
    allowed = torch.from_numpy(known.allowed)
    if cfg.planner in COST_PLANNERS:
        if fit.static is None:
            raise RunError("a cost planner's input fit has no static features")
        return cost_inputs(cur, pred, known, allowed, cfg, fit.static)
    rt = RewardTransform(cfg.blank, 0.99, max_=fit.reward_max, min_=fit.reward_min)
    return RewardMaps(
        current=torch.from_numpy(rt.transform(cur, known.grid)),
        predicted=torch.from_numpy(rt.transform(pred, known.grid)) if pred is not None else None,
        allowed=allowed,
        grid=known.grid,
        dest_reward=cfg.dest_reward,
    )


def cost_inputs(
    current_raw: np.ndarray,
    pred: np.ndarray | None,
    known: Known,
    allowed: torch.Tensor,
    cfg: VINConfig,
    static: np.ndarray,
) -> RewardMaps:
    """Return a cost planner's inputs: the maps filled as every router sees them
    (``maps.fill_blanks``) in typical moves (``cfg.typical_s``; 0 where a move is not allowed:
    it is masked), the "observed now" flags and the fitted static per-move features."""
    ok = known.allowed

    def times(ttm: np.ndarray) -> torch.Tensor:
        filled = fill_blanks(ttm, known.fit_days, ok, typical_s=cfg.typical_s)
        t = np.where(np.isfinite(filled), filled / cfg.typical_s, 0.0)
        return torch.from_numpy(t.astype(np.float32))

    return RewardMaps(
        current=times(current_raw),
        predicted=times(pred) if pred is not None else None,
        allowed=allowed,
        grid=known.grid,
        dest_reward=cfg.dest_reward,
        observed=torch.from_numpy(np.isfinite(current_raw).astype(np.float32)),
        static=torch.from_numpy(static),
    )
