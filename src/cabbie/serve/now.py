"""Routes at any time: now (``depart`` omitted), on the run's days, on any other day.

- A departure on one of the run's recorded days (and not on the live day) is answered by the
  run's own :class:`~cabbie.serve.service.Service`, as always.
- Any other date is answered on a one-day :class:`~cabbie.known.Known` made by
  :mod:`cabbie.live.knowledge`: history for that weekday and slot, the live maps where the fleet
  reports (``--live``), the run's forecasters' predictions on them at each slot boundary. The
  service is the run's with that Known (``dataclasses.replace``): the same routers, the same
  checks, the same answer; the methods that read the recorded truth (the oracle, the
  information ceilings) have none for such a day and are refused.
- ``now`` is the fleet's clock when live fixes arrive (the newest fix, advanced by the wall
  time since it was applied: a replayed day runs on its own time), else the wall clock.

Every answer says what it used: ``information`` (the day's source, the clock, the live moves
and coverage, the forecast and the slot it was made at, the history's days).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from datetime import date, datetime
from typing import Any, Generic, TypeVar

import numpy as np

from cabbie.errors import shorten
from cabbie.forecast.models import Forecaster
from cabbie.forecast.registry import load_forecaster
from cabbie.live.knowledge import LiveView, day_known, forecast_day, history, live_current
from cabbie.live.knowledge import with_forecast as forecast_ahead
from cabbie.live.state import LiveState
from cabbie.maps import TrafficMaps
from cabbie.run import RunError
from cabbie.serve.schemas import RouteRequest, RoutesRequest
from cabbie.serve.service import FORECASTS, FieldError, Service

#: A live day's Known is made again at most this often while fixes come (seconds of wall time).
REFRESH_S = 1.0
WEEKDAYS = ("Monday", "Tuesday", "Wednesday", "Thursday", "Friday", "Saturday", "Sunday")


#: The service a day's knowledge is served by: the grid's ``Service`` or a ``RoadService``.
S = TypeVar("S")


@dataclass(frozen=True)
class DayService(Generic[S]):
    """A service for one date that is not a recorded day (or is the live one), and what it
    was made from."""

    service: S
    information: dict[str, Any]
    made: float  # wall time it was made
    version: int  # the live state's batches when it was made
    at: float  # the time (UTC epoch s) it is the knowledge of: its "now"


class Now:
    """Answers ``POST /route`` for any departure, live or not (thread-safe)."""

    def __init__(self, service: Service, live: LiveState | None = None) -> None:
        self.service, self.live = service, live
        self.lock = threading.RLock()
        self.models: dict[str, Forecaster] = {}
        self.refused: dict[str, str] = {}
        if service.known.split == "days":
            for name in service.known.forecasts:
                try:
                    self.models[name] = load_forecaster(service.run.forecast_dir(name))
                except (RunError, OSError, ValueError) as exc:
                    self.refused[name] = shorten(str(exc), 200)
        self._history: dict[int, tuple[np.ndarray, int]] = {}
        self._days: dict[date, DayService] = {}  # replaced whole on each change, never edited
        self.live_days: frozenset[date] = frozenset()  # the live state's days (``refresh``)
        self._forecasts: dict[tuple[date, int], dict[str, np.ndarray]] = {}
        self._clock: tuple[float, float] | None = None  # (watermark, wall time it was seen)

    # --- the clock -------------------------------------------------------------------------

    def now(self) -> tuple[datetime, str]:
        """Return (now, which clock): the fleet's when live fixes arrive, else the wall's."""
        wall = time.time()
        if self.live is not None and np.isfinite(self.live.watermark):
            w = float(self.live.watermark)
            if self._clock is None or self._clock[0] != w:
                self._clock = (w, wall)
            at = w + (wall - self._clock[1])
            return datetime.fromtimestamp(at, self.service.tz), "fleet (newest fix)"
        return datetime.fromtimestamp(wall, self.service.tz), "wall clock"

    # --- routes ----------------------------------------------------------------------------

    def resolve(self, depart: datetime | None) -> tuple[Service, dict[str, Any], datetime]:
        """Return (the Service that answers a departure, what it knows, the departure in the
        run's zone): the run's own for a recorded day, a one-day one for any other (or the
        live) day; ``depart`` None is now."""
        s = self.service
        if depart is None:
            when, clock = self.now()
        else:
            when, clock = depart, "given"
        try:
            local = when.astimezone(s.tz) if when.tzinfo else when.replace(tzinfo=s.tz)
        except OverflowError:  # e.g. 9999-12-31T23:59:59-12:00 is in year 10000 here
            raise FieldError("depart", f"{when.isoformat()} is no time in {s.maps.tz}") from None
        day = local.date()
        if day in s.day_index and not self._is_live(day):
            return s, {"day": "recorded", "clock": clock, "eta_maps": s.eta_maps}, local
        ds = self.day_service(day, local)
        return ds.service, {**ds.information, "clock": clock}, local

    def route(self, req: RouteRequest) -> dict[str, Any]:
        """Return the answer of ``POST /route`` at ``req.depart`` (now if omitted)."""
        service, info, local = self.resolve(req.depart)
        if service is not self.service:
            for i, name in enumerate((req.method, *req.compare)):
                m = self.service.methods.get(name) if name is not None else None
                if m is not None and m.hindsight:
                    field = "method" if i == 0 else f"compare[{i - 1}]"
                    why = f"{name} reads the recorded truth: only the run's own days"
                    raise FieldError(field, why)
        answer = service.route(req.model_copy(update={"depart": local}))
        answer["information"] = info
        return answer

    def batch(self, req: RoutesRequest) -> tuple[Service, RoutesRequest]:
        """Return the Service that answers a ``POST /routes`` and the request with its time:
        the batch's ``depart`` (now if omitted, any date) when no pair has its own; pairs
        with their own times are answered on the run's days, as before."""
        if any(p.depart is not None for p in req.pairs):
            return self.service, req
        service, _, local = self.resolve(req.depart)
        return service, req.model_copy(update={"depart": local})

    def _is_live(self, day: date) -> bool:
        return day in self.live_days

    def day_service(self, day: date, local: datetime) -> DayService[Service]:
        """Return the Service of ``day``. A live day's is a snapshot that the ingest makes
        again after a batch (``refresh``), so a route never waits for a batch or a rebuild
        while fixes come; a route makes it itself only when the snapshot was made for a time
        more than ``REFRESH_S`` from its own (the fixes stopped coming) or another slot."""
        old = self._days.get(day)  # one read: the snapshot is swapped whole, never edited
        if old is not None and self._fits(old, day, local):
            return old
        with self.lock:
            old = self._days.get(day)  # made by the route that held the lock before this one?
            if old is not None and self._fits(old, day, local):
                return old
            made = self._make(day, local if self._is_live(day) else None)
            self._days = {**self._days, day: made}
            return made

    def _fits(self, old: DayService[Service], day: date, local: datetime) -> bool:
        """Whether ``old`` answers a departure at ``local`` on ``day``: always, for a day
        without live data; on the live day when made for a time within ``REFRESH_S`` of it,
        in its slot."""
        if not self._is_live(day):
            return True
        near = abs(local.timestamp() - old.at) <= REFRESH_S
        return near and old.information["slot"] == self._slot(local)

    def refresh(self, *, force: bool = False) -> bool:
        """Make the live day's snapshot again (the ingest calls it after each batch, with the
        state still; at most once per ``REFRESH_S`` while batches keep coming, and at once
        when the fleet's slot moved on; ``force``: whenever the state has new batches, as a
        route worker does for each view it reads). Return whether it made one."""
        if self.live is None or not np.isfinite(self.live.watermark):
            return False
        self.live_days = frozenset(d.astype(object) for d in self.live.days())
        local = datetime.fromtimestamp(float(self.live.watermark), self.service.tz)
        day = local.date()
        old = self._days.get(day)
        if old is not None and old.version == self.live.batches:
            return False
        if (
            not force
            and old is not None
            and time.time() - old.made < REFRESH_S
            and old.information["slot"] == self._slot(local)
        ):
            return False
        with self.lock:
            made = self._make(day, local)
            self._days = {**self._days, day: made}
        return True

    def use(
        self, live: LiveState, forecasts: dict[tuple[date, int], dict[str, np.ndarray]]
    ) -> None:
        """Read ``live`` from now on, with the forecasts already made from it (a route worker,
        for each view the ingest process publishes: ``live.view``), and make its snapshot."""
        with self.lock:
            self._forecasts = dict(forecasts)
            if np.isfinite(live.watermark):  # the snapshot first: no route sees the new
                local = datetime.fromtimestamp(float(live.watermark), self.service.tz)
                made = self._make(local.date(), local, live)  # clock with the old one
                self._days = {**self._days, local.date(): made}
            self.live_days = frozenset(d.astype(object) for d in live.days())
            self.live = live

    def _slot(self, local: datetime) -> int:
        m = self.service.maps
        s = local.hour * 3600 + local.minute * 60 + local.second
        return int(m.slot_of(float(s)))

    def history(self, weekday: int) -> tuple[np.ndarray, int]:
        """Return the history of a weekday (made once): ``knowledge.history``."""
        if weekday not in self._history:
            self._history[weekday] = history(self.service.maps, self.service.known, weekday)
        return self._history[weekday]

    def _make(
        self, day: date, local: datetime | None, live: LiveState | None = None
    ) -> DayService[Service]:
        s = self.service
        live = self.live if live is None else live
        m = s.maps
        hist, n_days = self.history(day.weekday())
        info: dict[str, Any] = {
            "day": "history",
            "history": {"weekday": WEEKDAYS[day.weekday()], "run_days": n_days},
            "live": None,
            "forecast": None,
            "slot": None,
        }
        forecasts = {name: hist for name in s.known.forecasts}
        current = hist
        if local is not None and live is not None:
            now_s = local.hour * 3600 + local.minute * 60 + local.second + local.microsecond / 1e6
            d64 = np.datetime64(day, "D")
            slot_maps, slot_counts = live.day_maps(d64)
            now_t = local.timestamp()
            recent, recent_counts = live.recent_map(min(now_t, float(live.watermark)))
            view = LiveView(now_s, slot_maps, slot_counts, recent, recent_counts)
            current, now_slot = live_current(view, hist, m.slot_start, float(m.slot_s))
            allowed = s.known.allowed
            info.update(
                day="live",
                slot=now_slot,
                live={
                    "moves_this_slot": int(slot_counts[now_slot].sum()),
                    "moves_last_5_min": int(recent_counts.sum()),
                    "coverage_this_slot": _share(slot_counts[now_slot] > 0, allowed),
                    "coverage_last_5_min": _share(recent_counts > 0, allowed),
                    "slots_with_live_data": int((slot_counts.sum(axis=(1, 2, 3)) > 0).sum()),
                },
            )
            preds = self.forecasts(day, now_slot, slot_maps)
            forecasts = {
                name: forecast_ahead(current, preds[name], now_slot) if name in preds else current
                for name in s.known.forecasts
            }
            if preds:
                info["forecast"] = {"models": sorted(preds), "made_at_slot": now_slot}
        known = day_known(s.known, np.datetime64(day, "D"), current, forecasts)
        eta_name = next((n for n in FORECASTS if n in known.forecasts), None)
        if eta_name is not None and s.known.split == "days":
            eta_maps, predicted = f"{eta_name} forecast", known.filled(known.forecasts[eta_name])
        else:
            eta_maps, predicted = "current map (no forecast)", known.current
        info["eta_maps"] = eta_maps
        maps = TrafficMaps(
            ttm=current[None].astype(np.float32),
            count=np.zeros((1, *current.shape), np.int32),
            day=np.array([day], dtype="datetime64[D]"),
            slot_start=m.slot_start,
            grid=m.grid,
            slot_s=m.slot_s,
            tz=m.tz,
            stat=m.stat,
        )
        fair = {k: v for k, v in s.methods.items() if not v.hindsight}
        service = replace(
            s,
            maps=maps,
            known=known,
            predicted=predicted,
            eta_maps=eta_maps,
            methods=fair,
            routers={n: r for n, r in s.routers.items() if not r.uses_truth},
            day_index={day: 0},
        )
        version = live.batches if live is not None else 0
        at = local.timestamp() if local is not None else 0.0
        return DayService(service, info, time.time(), version, at)

    def published_forecasts(self) -> dict[tuple[date, int], dict[str, np.ndarray]]:
        """Return the forecasts of the newest fix's day and slot, those the live snapshot
        uses (handed to a route worker with the live state, so that it routes on the same
        predictions; one of another slot it makes itself, as this process does when first
        asked)."""
        if self.live is None or not np.isfinite(self.live.watermark):
            return {}
        day = datetime.fromtimestamp(float(self.live.watermark), self.service.tz).date()
        made = self._days.get(day)
        if made is None or made.information["slot"] is None:
            return {}
        key = (day, int(made.information["slot"]))
        with self.lock:
            return {key: self._forecasts[key]} if key in self._forecasts else {}

    def forecasts(self, day: date, now_slot: int, slot_maps: np.ndarray) -> dict[str, np.ndarray]:
        """Return each forecaster's prediction of ``day`` made at slot ``now_slot`` (made once
        per slot: at the slot boundary, from the live maps of the slots before it)."""
        key = (day, now_slot)
        with self.lock:
            if key not in self._forecasts:
                self._forecasts = {k: v for k, v in self._forecasts.items() if k[0] == day}
                made = {}
                for name, model in self.models.items():
                    made[name] = forecast_day(model, self.service.maps, slot_maps, now_slot - 1)
                self._forecasts[key] = made
            return self._forecasts[key]


def _share(seen: np.ndarray, allowed: np.ndarray) -> float:
    n = int(allowed.sum())
    return round(float((seen & allowed).sum()) / n, 4) if n else 0.0


__all__ = ["REFRESH_S", "Now"]
