"""The settings of a SUMO scenario (``cabbie simulate sumo``), validated at the boundary."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from cabbie.errors import CabbieError

#: The built-in city's place and time zone: the same grid settings apply to both.
BBOX = "beijing-4th-ring"
TZ = "Asia/Shanghai"
SPIDER = "spider"
#: The north-SF OpenStreetMap extract of ../shared/data (``--city sf``), relative to it.
SF_OSM = "osm-sf/san-francisco-north.osm"
#: The named cities of ``cabbie simulate sumo --city``: what each sets unless an option is given.
#: ``sf``: northern San Francisco from OpenStreetMap, cut to the extract's mapped bounds (the
#: README's box: the Golden Gate bridge's approach beyond it goes), Pacific time, and a demand
#: sized to this machine (5,283 edges, 15x the spider's: marouter's equilibrium of 39,000
#: template trips had not converged after 16 minutes here, 15,600 took 83 s of CPU).
CITIES: dict[str, dict[str, object]] = {
    SPIDER: {},
    "sf": {
        "tz": "America/Los_Angeles",
        "cut": "-122.485,37.7805,-122.3942,37.811",
        "background_per_day": 12000,
        "fares_per_day": 1000,
    },
}


@dataclass(frozen=True)
class SumoConfig:
    """Shape of a SUMO scenario (deterministic for a seed, up to SUMO's own version)."""

    days: int = 15
    seed: int = 0
    net: str = SPIDER  # "spider" or a path to a .net.xml / .osm file
    bbox: str = BBOX  # where the spider (or a net without projection) is placed; the grid's box
    grid_size: tuple[int, int] = (20, 20)
    start_date: str = "2026-03-02"  # a Monday; only weekdays are simulated
    hours: tuple[float, float] = (8.0, 20.0)
    slot_s: int = 1200
    warmup_s: float = 1800.0  # simulated before hours[0], so the roads are loaded at the start
    micro: bool = False  # microscopic simulation instead of the mesoscopic default
    background_per_day: int = 44000  # background vehicles on an average day
    fares_per_day: int = 2400  # taxi fares (occupied trips) on an average day
    fares_per_taxi: int = 8  # fleet size = fares_per_day / this
    # The spider: arms, rings, ring spacing (m); every 3rd arm and rings 3 and 6 are arterials.
    spider_arms: int = 12
    spider_rings: int = 8
    spider_spacing_m: float = 1050.0
    morning_share: float = 0.4  # of the day's trips: inbound around 08:30
    evening_share: float = 0.4  # outbound around 18:00
    fare_peak_share: float = 0.25  # of the taxis' fares in each peak (more of them at midday)
    demand_sd: float = 0.1  # day-to-day demand level (lognormal sigma)
    shift_sd_h: float = 0.2  # day-to-day shift of the peaks' timing, hours
    incidents_per_day: float = 3.0  # Poisson mean; an incident lasts 20-60 min
    incident_speed: float = 1.5  # m/s on the closed stretch (a capacity drop)
    replan_s: float = 300.0  # taxis re-plan this often on what they know and see
    fix_interval_s: float = 30.0
    gps_noise_m: float = 15.0
    dropout: float = 0.02  # share of fixes lost
    garbage: float = 0.001  # share of fixes replaced by garbage ((0,0) or a far jump)
    tz: str = TZ  # the city's time zone (days, slots and hours are local)
    cut: str = ""  # an OSM net is cut to this lon/lat box (min_lon,min_lat,max_lon,max_lat)

    def __post_init__(self) -> None:
        """Refuse settings no scenario can be made of (CabbieError naming the option)."""
        h0, h1 = self.hours
        checks = [
            (self.days >= 1, f"--days {self.days}: need at least 1"),
            (0 <= self.seed < 2**31, f"--seed {self.seed}: need 0 .. {2**31 - 1}"),
            (0 <= h0 < h1 <= 24, f"hours {h0}-{h1}: need 0 <= start < end <= 24"),
            (self.slot_s > 0, f"slot {self.slot_s} s: must be positive"),
            (self.background_per_day >= 0, "--background: need >= 0 vehicles a day"),
            (self.fares_per_day >= 1, f"--fares {self.fares_per_day}: need at least 1 a day"),
            (self.fares_per_taxi >= 1, "fares per taxi: need at least 1"),
            (
                self.spider_arms >= 3 and self.spider_rings >= 2,
                f"spider {self.spider_arms} arms x {self.spider_rings} rings: need >= 3 x 2",
            ),
            (self.morning_share + self.evening_share <= 1, "peak shares: must add up to <= 1"),
            (0 <= self.fare_peak_share <= 0.5, "fare peak share: need 0 .. 0.5"),
            (self.replan_s > 0 and self.fix_interval_s > 0, "re-plan and fix intervals: > 0"),
        ]
        if self.cut:
            try:
                x0, y0, x1, y1 = (float(v) for v in self.cut.split(","))
                ok = x0 < x1 and y0 < y1
            except ValueError:
                ok = False
            checks.append((ok, f"cut {self.cut}: need min_lon,min_lat,max_lon,max_lat"))
        if self.net != SPIDER:
            checks.append(
                (
                    Path(self.net).is_file()
                    and self.net.endswith((".net.xml", ".osm", ".osm.xml")),
                    f"--net {self.net}: neither 'spider' nor an existing .net.xml / .osm file",
                )
            )
        for ok, message in checks:
            if not ok:
                raise CabbieError(message)

    @property
    def begin_s(self) -> float:
        """Return the simulation's start, seconds after local midnight (warm-up included)."""
        return max(0.0, self.hours[0] * 3600 - self.warmup_s)

    @property
    def end_s(self) -> float:
        """Return the simulation's end, seconds after local midnight."""
        return self.hours[1] * 3600

    @property
    def n_slots(self) -> int:
        """Return the number of slots of a day's hours."""
        return round((self.hours[1] - self.hours[0]) * 3600 / self.slot_s)

    @property
    def fleet(self) -> int:
        """Return the number of taxis."""
        return max(1, self.fares_per_day // self.fares_per_taxi)

    def settings(self) -> dict[str, object]:
        """Return every setting but the number of days (the fingerprint of one day's run); the
        settings added later only where they differ from their default, so a run made before
        them keeps its fingerprint (and its simulated days)."""
        out = asdict(self)
        del out["days"]
        for key, default in _LATER.items():
            if out[key] == default:
                del out[key]
        return out


#: Settings added after runs were made with the others, and their defaults.
_LATER = {"tz": TZ, "cut": ""}


def shared_data() -> Path:
    """Return the shared data folder: $CABBIE_SHARED_DATA, else ../shared/data beside the
    checkout this cabbie runs from."""
    env = os.environ.get("CABBIE_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[4].parent / "shared" / "data"


#: A tiny spider (6 arms, 3 rings, one morning hour a day cut from a weekday of 2,500 background
#: vehicles and 425 fares: about 900 and 110 in the hour): seconds to simulate, for the tests
#: and the benchmarks' smoke runs.
TINY_SPIDER: dict[str, Any] = {
    "days": 1,
    "spider_arms": 6,
    "spider_rings": 3,
    "spider_spacing_m": 500.0,
    "bbox": "116.36,39.895,116.40,39.925",
    "grid_size": (8, 8),
    "hours": (8.0, 9.0),
    "warmup_s": 600.0,
    "background_per_day": 2500,
    "fares_per_day": 425,
}


def tiny_spider(**settings: Any) -> SumoConfig:
    """Return the scenario of ``TINY_SPIDER`` with ``settings`` over it."""
    return SumoConfig(**{**TINY_SPIDER, **settings})


def city_config(city: str, *, net: str | None = None, **settings: Any) -> SumoConfig:
    """Return the scenario of the named ``city`` (``CITIES``) with ``settings`` over its own;
    ``net`` replaces the city's net (``sf``: the extract in :func:`shared_data`). CabbieError
    for an unknown city or an SF extract that is not there."""
    if city not in CITIES:
        raise CabbieError(f"--city {city}: choose one of {', '.join(CITIES)}")
    preset: dict[str, Any] = dict(CITIES[city])
    if city != SPIDER and net is None:
        path = shared_data() / SF_OSM
        if not path.is_file():
            raise CabbieError(
                f"--city {city}: the OpenStreetMap extract {path} is not there; give it with --net"
            )
        net = str(path)
    return SumoConfig(**{**preset, **({"net": net} if net else {}), **settings})
