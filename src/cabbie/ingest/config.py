"""Ingest settings: one dataclass, parsed from the command line, recorded in the manifest."""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import re
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from cabbie.errors import CabbieError
from cabbie.timezone import TimeZoneError, zone

TtmStat = Literal["mean", "median", "trimmed"]


class ConfigError(CabbieError):
    """A setting that cannot be used; the message names the option and the value."""


#: The settings that must be positive and finite: field -> (option, unit, largest value).
_POSITIVE = {
    "max_speed_kmh": ("--max-speed", "km/h", 2000.0),
    "gap_s": ("--gap", "seconds", 86400.0),
    "stay_s": ("--stay", "seconds", 86400.0),
    "stay_radius_m": ("stay_radius_m", "metres", 100_000.0),
}
_MAX_MIN_CELLS = 10_000


@dataclass(frozen=True)
class IngestConfig:
    """How raw fixes become trips, moves, traverse-time maps and demonstrations.

    Defaults follow the paper: weekdays only, 08:00-20:00 local time, 20-minute slots, only the
    "carrying a passenger" parts of a taxi's day when the source has an occupancy flag.
    """

    tz: str = "UTC"
    slot_s: int = 1200
    hours: tuple[float, float] = (8.0, 20.0)
    weekdays_only: bool = True
    max_speed_kmh: float = 150.0
    gap_s: float = 300.0  # a longer gap between fixes ends the trip (cannot interpolate honestly)
    stay_s: float = 300.0  # standing still this long splits a trip (sources without occupancy)
    stay_radius_m: float = 100.0
    min_cells: int = 3  # trips visiting fewer cells are dropped
    occupied_only: bool = True
    ttm_stat: TtmStat = "mean"
    trim: float = 0.1  # share cut from each tail by ttm_stat="trimmed"
    holidays: tuple[str, ...] = ()  # local dates (YYYY-MM-DD) dropped from weekday runs

    def __post_init__(self) -> None:
        try:
            zone(self.tz)
        except TimeZoneError as exc:
            raise ConfigError(f"--tz: {exc}") from exc
        lo, hi = self.hours
        if not all(isinstance(h, numbers.Real) and math.isfinite(h) for h in self.hours) or not (
            0 <= lo < hi <= 24
        ):
            raise ConfigError(f"--hours {lo:g}-{hi:g}: need 0 <= start < end <= 24 (hours)")
        if (
            not isinstance(self.slot_s, numbers.Integral)
            or not (0 < self.slot_s <= 86400)
            or 86400 % self.slot_s
        ):
            raise ConfigError(
                f"--slot {self.slot_s}s: must be a whole number of seconds from 1 s to 24 h "
                "that divides a day evenly (e.g. 5min, 15min, 20min, 1h)"
            )
        if round((hi - lo) * 3600) % self.slot_s or (hi - lo) * 3600 < self.slot_s:
            raise ConfigError(
                f"--hours {lo:g}-{hi:g} is not a whole number of --slot {self.slot_s}s slots"
            )
        if self.ttm_stat not in ("mean", "median", "trimmed"):
            raise ConfigError(f"--ttm-stat {self.ttm_stat!r}: choose mean, median or trimmed")
        if not (0 <= self.trim < 0.5):  # False for NaN
            raise ConfigError(f"--trim {self.trim}: must be in [0, 0.5)")
        for name, (option, unit, top) in _POSITIVE.items():
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and 0 < value <= top):
                raise ConfigError(
                    f"{option} {value}: must be a number of {unit} above 0 and at most {top:g}"
                )
        if not isinstance(self.min_cells, numbers.Integral) or not (
            2 <= self.min_cells <= _MAX_MIN_CELLS
        ):
            raise ConfigError(
                f"--min-cells {self.min_cells}: must be a whole number from 2 (a trip needs at "
                f"least 2 cells) to {_MAX_MIN_CELLS}"
            )

        self._check_holidays()

    def _check_holidays(self) -> None:
        if self.holidays and not self.weekdays_only:
            raise ConfigError(
                "--holidays: only weekday runs drop holidays; --all-days keeps every day"
            )
        for day in self.holidays:
            if not (isinstance(day, str) and re.fullmatch(r"\d{4}-\d{2}-\d{2}", day)):
                raise ConfigError(f"--holidays {day!r}: expected a date such as 2008-05-26")
            try:
                np.datetime64(day, "D")
            except ValueError:
                raise ConfigError(f"--holidays {day!r}: not a calendar date") from None

    @property
    def holiday_days(self) -> npt.NDArray[np.int64]:
        """Return the holidays as day numbers (days since 1970-01-01), sorted."""
        days = np.array(sorted(self.holidays), dtype="datetime64[D]")
        return days.astype(np.int64)

    @property
    def first_slot_s(self) -> float:
        """Return when slot 0 starts: local seconds after midnight (the start of --hours)."""
        return self.hours[0] * 3600

    @property
    def n_slots(self) -> int:
        """Return the number of slots per day inside the hours window."""
        return int((self.hours[1] - self.hours[0]) * 3600 // self.slot_s)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> IngestConfig:
        """Rebuild settings from :meth:`to_dict` output (a manifest's ``config``)."""
        return cls(**{**d, "hours": tuple(d["hours"]), "holidays": tuple(d.get("holidays", ()))})

    def to_dict(self) -> dict[str, Any]:
        """Return the settings as a JSON-friendly dict."""
        d = asdict(self)
        d["hours"] = list(self.hours)
        d["holidays"] = list(self.holidays)
        return d

    def fingerprint(self, *extra: Any) -> str:
        """Return a short hash of the settings (and extra inputs) for resume checks."""
        blob = json.dumps([self.to_dict(), *extra], sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def parse_hours(text: str) -> tuple[float, float]:
    """Parse ``8-20`` or ``07:30-19:30`` into (start, end) hours."""
    m = re.fullmatch(r"\s*(\d{1,2})(?::(\d{2}))?\s*-\s*(\d{1,2})(?::(\d{2}))?\s*", text)
    if not m:
        raise ConfigError(f"--hours {text!r}: expected START-END such as 8-20 or 07:30-19:30")
    for h, mins in ((m[1], m[2]), (m[3], m[4])):
        if int(mins or 0) >= 60 or int(h) + int(mins or 0) / 60 > 24:
            raise ConfigError(
                f"--hours {text!r}: {h}:{mins or '00'} is not a time of day "
                "(hours 0-24, minutes 00-59)"
            )
    lo = int(m[1]) + int(m[2] or 0) / 60
    hi = int(m[3]) + int(m[4] or 0) / 60
    if not lo < hi:
        raise ConfigError(f"--hours {text!r}: the start must come before the end")
    return lo, hi


def parse_duration(text: str) -> int:
    """Parse ``20min``, ``1h``, ``90s`` or a bare number of minutes into seconds."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*(s|sec|m|min|h|hr)?\s*", text.lower())
    if not m:
        raise ConfigError(f"duration {text!r}: expected e.g. 20min, 1h or 90s")
    unit = {"s": 1, "sec": 1, "m": 60, "min": 60, "h": 3600, "hr": 3600, None: 60}[m[2]]
    return round(float(m[1]) * unit)


def parse_holidays(text: str) -> tuple[str, ...]:
    """Parse ``2008-05-26,2008-07-04`` into sorted unique dates (the config checks them)."""
    return tuple(sorted({part.strip() for part in text.split(",") if part.strip()}))
