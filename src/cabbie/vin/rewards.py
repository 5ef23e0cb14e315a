"""A VIN's inputs: the paper's eq. (12) transform of traverse times into reward maps, the maps of
a run (current and predicted) and the model inputs of (day, slot, destination) keys."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from cabbie.db import connect
from cabbie.grid import Grid
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.ttm import build_ttm
from cabbie.maps import TYPICAL_S, TrafficMaps, fill_blanks
from cabbie.run import Run, RunError, read_npz
from cabbie.vin.model import (
    COST_PLANNERS,
    CURRENT_MAPS,
    TRUE_CURRENT_MAPS,
    VINConfig,
    action_mask,
)

#: A move the true current map blocks (a river) costs this many typical moves there.
BLOCKED_MOVES = 50.0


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
    known_s: np.ndarray  # [day, slot, 8, R, C] the current maps in seconds (NaN: no data)
    fit_days: np.ndarray  # the days whose statistics the rewards were fitted on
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


def load_rewards(
    run: Run,
    maps: TrafficMaps,
    *,
    split: str,
    fit_days: np.ndarray,
    fit_trips: np.ndarray,
    passable: np.ndarray,
    forecast: str | None,
    cfg: VINConfig,
    fit_moves: np.ndarray | None = None,
) -> RewardMaps:
    """Return the reward maps of RUN (with the named forecast as the predicted map, if any).

    ``split="days"``: the current map of slot s is that day's slot s - 1 (the last complete
    one: the slot's own map is built from the very trips being imitated, and their future);
    the predicted map is RUN/forecast/<forecast>. ``split="vehicles"``: the current map is the
    slot's own map built from the trips ``fit_trips`` (of the fit taxis) only, and the
    "predicted" map the same slot's mean over all days of those maps, a historical prior.
    ``passable[R, C]``: the cells a demonstration visits (the others are blocked).
    Planner "learned": eq. (12) rewards (:class:`RewardTransform`). Planners "cost" and
    "soft": the filled times (:func:`cost_inputs`; ``fit_moves[8, R, C]``: the fitting
    demonstrations per move).
    """
    if split == "days":
        known = current_maps(run, maps, cfg.current)
        pred = forecast_maps(run, forecast, fit_days) if forecast else None
    else:
        known = fit_vehicle_maps(run, fit_trips, maps)
        pred = None
        if forecast:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # entries never observed
                pred = np.broadcast_to(np.nanmean(known, axis=0), known.shape)
    allowed = action_mask(torch.from_numpy(passable))
    if cfg.planner in COST_PLANNERS:
        return cost_inputs(known, pred, maps, fit_days, allowed, cfg, fit_moves)
    rt = RewardTransform(blank=cfg.blank, upper_quantile=0.99).fit(
        known if split == "vehicles" else maps.ttm, fit_days
    )
    return RewardMaps(
        current=torch.from_numpy(rt.transform(known, maps.grid)),
        predicted=torch.from_numpy(rt.transform(pred, maps.grid)) if pred is not None else None,
        allowed=allowed,
        grid=maps.grid,
        dest_reward=cfg.dest_reward,
        known_s=known,
        fit_days=fit_days,
    )


def current_maps(run: Run, maps: TrafficMaps, which: str) -> np.ndarray:
    """Return the current map of every (day, slot) in seconds (NaN: no entry) under the split
    of days: "last", the last complete slot's GPS map (slot 0 has none); "own", the slot's own
    GPS map; "true", the last complete slot's true map (RUN/truth), a move the truth blocks
    costing ``BLOCKED_MOVES`` typical moves (GPS where the truth has no day); "own-true", the
    slot's own true map, so blocked: what the drivers see. RunError for "true" and "own-true"
    on a run without truth."""
    if which not in CURRENT_MAPS:
        raise RunError(f"current map {which!r}: choose one of {', '.join(CURRENT_MAPS)}")
    if which == "own":
        return maps.ttm.astype(np.float64)
    src = maps.ttm
    if which in TRUE_CURRENT_MAPS:
        if not run.has_truth:
            raise RunError(f"{run.root} has no true maps (RUN/truth): --current {which} needs them")
        truth = TrafficMaps.load(run.truth_ttm).on_days(maps.day)
        covered = np.asarray(np.isfinite(truth).any(axis=(1, 2, 3, 4)))
        blocked = np.where(np.isfinite(truth), truth, BLOCKED_MOVES * TYPICAL_S)
        src = np.where(covered[:, None, None, None, None], blocked, maps.ttm)
        if which == "own-true":
            return src.astype(np.float64)
    known = np.full(src.shape, np.nan)
    known[:, 1:] = src[:, :-1]
    return known


def cost_inputs(
    known: np.ndarray,
    pred: np.ndarray | None,
    maps: TrafficMaps,
    fit_days: np.ndarray,
    allowed: torch.Tensor,
    cfg: VINConfig,
    fit_moves: np.ndarray | None,
) -> RewardMaps:
    """Return a cost planner's inputs: the maps filled as every router sees them
    (``maps.fill_blanks``) in typical moves (``cfg.typical_s``; 0 where a move is not allowed:
    it is masked), the "observed now" flags and the static per-move features."""
    ok = allowed.numpy()

    def times(ttm: np.ndarray) -> torch.Tensor:
        filled = fill_blanks(ttm, fit_days, ok, typical_s=cfg.typical_s)
        t = np.where(np.isfinite(filled), filled / cfg.typical_s, 0.0)
        return torch.from_numpy(t.astype(np.float32))

    moves = np.zeros((8, *ok.shape[1:])) if fit_moves is None else fit_moves
    seen = np.isfinite(known[fit_days]).mean(axis=(0, 1))
    static = np.concatenate([np.log1p(moves), seen]).astype(np.float32)
    return RewardMaps(
        current=times(known),
        predicted=times(pred) if pred is not None else None,
        allowed=allowed,
        grid=maps.grid,
        dest_reward=cfg.dest_reward,
        known_s=known,
        fit_days=fit_days,
        observed=torch.from_numpy(np.isfinite(known).astype(np.float32)),
        static=torch.from_numpy(static),
    )


def forecast_maps(run: Run, forecast: str, fit_days: np.ndarray) -> np.ndarray:
    """Return RUN/forecast/<forecast>'s predicted maps; it must be made on the run's split and
    forecast the training days (out of sample)."""
    path = run.forecast_npz(forecast)
    made_by = f"cabbie forecast --run {run.root} --model {forecast}"
    z = read_npz(path, ("pred", "role", "fold"), made_by=made_by)
    pred, role = z["pred"], z["role"].astype(str)
    if not np.array_equal(np.flatnonzero(role == "fit"), fit_days):
        raise RunError(f"{path} was made on another split of days than {run.split_path}")
    if (np.asarray(z["fold"])[np.isin(role, ("fit", "val"))] < 0).any():
        raise RunError(
            f"{path} forecasts the test days only (--folds 0), so a VIN has no forecast of its "
            f"training days; run `{made_by} --folds 3`"
        )
    return np.asarray(pred)


def fit_vehicle_maps(run: Run, fit_trips: np.ndarray, maps: TrafficMaps) -> np.ndarray:
    """Return the TTM built from the moves of ``fit_trips`` only, on ``maps``' day axis."""
    cfg = IngestConfig.from_dict(run.read_manifest()["config"])
    ids = ",".join(str(int(i)) for i in fit_trips) or "NULL"
    sub = build_ttm(connect(), run.moves, maps.grid, cfg, where=f"trip_id IN ({ids})")
    return sub.on_days(maps.day)
