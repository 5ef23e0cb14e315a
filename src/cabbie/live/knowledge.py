"""What a trip may know on a day that is not one of the run's: history, live maps, forecasts.

The rule (``DayKnowledge``), per entry (slot, direction, cell) of the day being routed:

- **History** ``H[weekday, slot]``: the mean of the run's GPS maps over the run's days of that
  weekday (over all its days where those have none), then filled by the run's one blank-filling
  rule (``maps.fill_blanks`` with the run's fitting days): what a driver who knows the city
  expects at that time of the week.
- **Live**, on the day the fleet reports: for the slot of ``now`` and every slot before it,
  the first of the last 5 minutes' map (the slot of ``now`` only), the slot's own live map,
  the previous slot's live map, history. Slots after ``now`` fade from the freshest live value
  to history linearly over ``FADE_S`` (an hour, as Valhalla fades live speeds): at ``dt``
  seconds ahead the value is ``w * live + (1 - w) * history`` with ``w = max(0, 1 - dt /
  FADE_S)``; entries the fleet saw nothing of are history.
- **Forecasts**: a forecaster of the run predicts the live day's slots after ``now`` from the
  run's maps followed by the live day's maps (``Forecaster.predict``, the offline call); its
  entries without a prediction, and the slots up to ``now``, are the live rule's.

The result is a one-day :class:`cabbie.known.Known`, the same type every router is handed, so
routes are planned by the offline routers' own code.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cabbie.forecast.models import Forecaster
from cabbie.known import Known
from cabbie.maps import TrafficMaps, fill_blanks

#: Live values fade to history over this many seconds ahead of ``now``.
FADE_S = 3600.0


@dataclass(frozen=True)
class LiveView:
    """The live maps of one local day at ``now`` (seconds after local midnight)."""

    now_s: float
    slot_maps: np.ndarray  # [slot, 8, R, C] mean seconds, NaN: no live move
    slot_counts: np.ndarray  # [slot, 8, R, C]
    recent: np.ndarray  # [8, R, C] last 5 minutes, NaN: none
    recent_counts: np.ndarray


def history(maps: TrafficMaps, known: Known, weekday: int) -> tuple[np.ndarray, int]:
    """Return (H [slot, 8, R, C] filled seconds, the run days it averages) for a weekday
    (Monday 0): the mean over the run's days of that weekday, all days where none."""
    h, n_days = weekday_mean(maps.day, maps.ttm, weekday)
    fit = np.asarray(known.fit_days)
    stacked = np.concatenate([maps.ttm[fit], h[np.newaxis].astype(np.float32)])
    filled = fill_blanks(stacked, np.arange(len(fit)), known.allowed)[-1]
    return filled, n_days


def weekday_mean(day: np.ndarray, maps: np.ndarray, weekday: int) -> tuple[np.ndarray, int]:
    """Return (the mean of ``maps`` [day, ...] over its days of ``weekday`` (Monday 0; ``day``
    the dates), the mean over all its days where those have none or no entry; how many days
    it averages). Entries never observed stay NaN."""
    wd = (day.astype("datetime64[D]").astype(np.int64) + 3) % 7
    days = np.flatnonzero(wd == weekday)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # entries never observed stay NaN
        mean_all = np.nanmean(maps, axis=0)
        by_day = np.nanmean(maps[days], axis=0) if len(days) else mean_all
    h = np.asarray(by_day, dtype=np.float64).copy()
    blank = ~np.isfinite(h)
    h[blank] = np.asarray(mean_all)[blank]
    return h, len(days)


def live_current(view: LiveView, hist: np.ndarray, slot_start: np.ndarray, slot_s: float) -> Any:
    """Return [slot, 8, R, C] seconds by the live rule of the module doc (no NaN)."""
    n = len(slot_start)
    now_slot = int(np.clip((view.now_s - slot_start[0]) // slot_s, 0, n - 1))
    out = hist.copy()
    prev = np.full(hist.shape[1:], np.nan)
    for s in range(now_slot + 1):  # known so far: own slot, else the previous one, else history
        own = view.slot_maps[s]
        best = np.where(np.isfinite(own), own, prev)
        if s == now_slot:
            best = np.where(np.isfinite(view.recent), view.recent, best)
        out[s] = np.where(np.isfinite(best), best, hist[s])
        prev = np.where(np.isfinite(own), own, prev)
    fresh = out[now_slot]
    seen = np.isfinite(np.where(np.isfinite(view.recent), view.recent, prev))
    for s in range(now_slot + 1, n):
        w = max(0.0, 1.0 - (float(slot_start[s]) - view.now_s) / FADE_S)
        if w > 0:  # inf (a move off the driven cells) stays inf: no 0 * inf
            with np.errstate(invalid="ignore"):
                out[s] = np.where(seen, w * fresh + (1 - w) * hist[s], hist[s])
    return out, now_slot


def day_known(
    base: Known,
    day: np.datetime64,
    current: np.ndarray,
    forecasts: dict[str, np.ndarray],
) -> Known:
    """Return a one-day Known for ``day``: ``current`` [slot, 8, R, C] (no NaN) as its
    current maps and each forecast [slot, 8, R, C]; the run's moves, network and axes."""
    raw = current[None].astype(np.float64)
    return replace(
        base,
        day=np.array([day], dtype="datetime64[D]"),
        current_raw=raw,
        current=np.where(base.allowed[None, None], raw, np.inf),
        fit_days=np.array([0]),
        forecasts={k: v[None] for k, v in forecasts.items()},
        refused=dict(base.refused),
    )


def forecast_day(
    model: Forecaster, maps: TrafficMaps, day_maps: np.ndarray, now_slot: int
) -> np.ndarray:
    """Return the forecaster's prediction [slot, 8, R, C] of the live day from the run's maps
    followed by the day's live maps up to ``now_slot`` (later slots NaN: not yet seen)."""
    live = np.full(maps.ttm.shape[1:], np.nan, np.float32)
    live[: now_slot + 1] = day_maps[: now_slot + 1]
    ttm = np.concatenate([maps.ttm, live[None]])
    return np.asarray(model.predict(ttm, [len(maps.day)])[0], dtype=np.float64)


def with_forecast(current: np.ndarray, pred: np.ndarray, now_slot: int) -> np.ndarray:
    """Return the forecast's entries for the slots after ``now_slot`` where it has one, the
    live rule's elsewhere."""
    out = current.copy()
    ahead = np.zeros(len(current), bool)
    ahead[now_slot + 1 :] = True
    use = ahead.reshape(-1, *[1] * (pred.ndim - 1)) & np.isfinite(pred)  # any map shape
    out[use] = pred[use]
    return out


__all__ = ["FADE_S", "LiveView", "day_known", "forecast_day", "history", "live_current"]
