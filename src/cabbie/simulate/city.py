"""The built-in city: road layout, free-flow times and the true time-varying traffic.

Layout (scale-free, so 20x20, 32x32 or 64x64 grids look alike): two ring roads around the
centre, arterial rows and columns (radials), local streets elsewhere; a river crossing the city
west-east with bridges on the arterials, a palace north of the centre and two parks, all
impassable, so that detours exist.

Traffic (the truth, per day and slot): ``tt = free * (1 + congestion)`` where congestion is
- a weekday pattern: a morning peak on moves heading *inbound* (towards the business districts)
  and an evening peak on *outbound* moves, whose hot zone is a ring that spills back outward from
  the districts as the peak builds (queues grow along the arterials), plus a lighter midday load;
- day-to-day variation: demand level (lognormal), rain on some days, peak timing shifted by up to
  ~20 min;
- slot-to-slot noise, smooth in space and correlated in time (AR(1));
- incidents: a blocked or slowed 3x3 area for 20-60 min, which no history predicts.
The *pattern* (no day factors, no noise, no incidents) is what an experienced driver knows.

Regimes (``CityConfig.regime``, ``REGIMES``) set how much of this there is: "calm" (weak
peaks, slow waves, few incidents, little noise), "default" (the demo city), "volatile" (strong
peaks whose hot ring spreads twice as fast, twice the incidents, more noise and day-to-day
variation, and slower streets, so a trip spans more slots and what the map shows at departure
is further from what the trip meets).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter
from scipy.sparse.csgraph import connected_components

from cabbie.errors import CabbieError
from cabbie.graph import grid_graph
from cabbie.grid import DIRECTION_OFFSETS, Grid

#: The traffic knobs of each regime (``CityConfig.regime``): CityConfig fields -> value.
#: "default" is the demo city exactly (the fields' defaults).
REGIMES: dict[str, dict[str, float]] = {
    "calm": {
        "peak_strength": 2.0,
        "wave_speed": 0.7,
        "incidents_per_day": 1.0,
        "noise_sd": 0.06,
        "demand_sd": 0.06,
        "shift_sd_h": 0.1,
        "trip_scale": 1.0,
    },
    "default": {},
    "volatile": {
        "peak_strength": 6.0,
        "wave_speed": 2.0,
        "incidents_per_day": 6.0,
        "noise_sd": 0.2,
        "demand_sd": 0.2,
        "shift_sd_h": 0.35,
        "trip_scale": 1.5,
    },
}
#: The smallest grid side a city is made on.
MIN_GRID = 6
ARTERIAL_KMH = 60.0
LOCAL_KMH = 28.0


@dataclass
class CityConfig:
    """Shape of the scenario (all of it deterministic for a seed)."""

    days: int = 21
    trips_per_day: int = 2400
    grid_size: tuple[int, int] = (20, 20)
    bbox: str = "beijing-4th-ring"
    seed: int = 0
    start_date: str = "2026-03-02"  # a Monday; only weekdays are simulated
    hours: tuple[float, float] = (8.0, 20.0)
    slot_s: int = 1200
    naive_share: float = 0.2  # drivers who route on current traffic only
    perception_noise: float = 0.08  # sigma of each driver's lognormal error on each move's time
    fix_interval_s: float = 30.0
    gps_noise_m: float = 15.0
    dropout: float = 0.02  # share of fixes lost
    garbage: float = 0.001  # share of fixes replaced by garbage ((0,0) or a far jump)
    incidents_per_day: float = 3.0
    peak_strength: float = 4.0  # congestion factor at the heart of a peak
    #: How fast a peak's hot ring spreads outward (1: over 1.2 h in the morning).
    wave_speed: float = 1.0
    noise_sd: float = 0.12  # slot-to-slot noise: sigma of the AR(1) log congestion
    demand_sd: float = 0.12  # day-to-day demand level (lognormal sigma)
    shift_sd_h: float = 0.2  # day-to-day shift of the peaks' timing, hours
    trip_scale: float = 1.0  # free-flow times x this (> 1: trips span more slots)
    #: The regime the knobs above came from (``REGIMES``; set by :meth:`with_regime`).
    regime: str = "default"

    def __post_init__(self) -> None:
        """Refuse settings no city can be made of (CabbieError naming the option)."""
        rows, cols = self.grid_size
        checks = [
            (self.days >= 1, f"--days {self.days}: need at least 1"),
            (self.trips_per_day >= 1, f"--trips-per-day {self.trips_per_day}: need at least 1"),
            (
                min(rows, cols) >= MIN_GRID,
                f"--grid {rows}x{cols}: need at least {MIN_GRID}x{MIN_GRID} (the city's rings, "
                "radials and districts do not fit a smaller grid)",
            ),
            (
                0.0 <= self.naive_share <= 1.0,
                f"--naive-share {self.naive_share}: a share in [0, 1]",
            ),
            (self.slot_s > 0, f"slot {self.slot_s} s: must be positive"),
            (
                self.regime in REGIMES,
                f"--regime {self.regime!r}: choose one of {', '.join(REGIMES)}",
            ),
            (self.wave_speed > 0 and self.trip_scale > 0, "wave speed and trip scale: > 0"),
            (0 <= self.seed < 2**32, f"--seed {self.seed}: need 0 .. {2**32 - 1}"),
        ]
        for ok, message in checks:
            if not ok:
                raise CabbieError(message)

    @classmethod
    def with_regime(cls, regime: str, **settings: object) -> CityConfig:
        """Return the config of ``settings`` with the traffic knobs of ``regime``
        (CabbieError naming an unknown one)."""
        if regime not in REGIMES:
            raise CabbieError(f"--regime {regime!r}: choose one of {', '.join(REGIMES)}")
        return cls(**{**settings, **REGIMES[regime], "regime": regime})  # type: ignore[arg-type]

    def settings(self) -> dict[str, object]:
        """Return every setting (the fingerprint of a city), less the regime knobs where they
        are the default city's: they came later, and a city made before them stays valid."""
        out = asdict(self)
        if self.regime == "default":
            for k in ("wave_speed", "noise_sd", "demand_sd", "shift_sd_h", "trip_scale", "regime"):
                if out[k] == getattr(CityConfig, k):
                    del out[k]
        return out

    @property
    def n_slots(self) -> int:
        """Return the number of slots per day."""
        return int((self.hours[1] - self.hours[0]) * 3600 // self.slot_s)


@dataclass
class City:
    """The static city: grid, passable cells, road classes, free-flow times, districts."""

    grid: Grid
    passable: npt.NDArray[np.bool_]  # [row, col]
    arterial: npt.NDArray[np.bool_]  # [row, col] on a ring or radial road
    free: npt.NDArray[np.float64]  # [dir, row, col] seconds; inf for impossible moves
    business: npt.NDArray[np.float64]  # [row, col] attraction of the business districts
    residential: npt.NDArray[np.float64]  # [row, col] weight of homes
    inbound: npt.NDArray[np.float64]  # [dir, row, col] in [0, 1]: how much a move heads in
    centre_dist: npt.NDArray[np.float64]  # [row, col] cells to the nearest district centre
    labels: dict[str, list[tuple[int, int]]] = field(default_factory=dict)


def build_city(cfg: CityConfig) -> City:
    """Return the city layout for ``cfg.grid_size`` over ``cfg.bbox``."""
    rows, cols = cfg.grid_size
    grid = Grid.from_spec(cfg.bbox, f"{rows}x{cols}")
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    rc, cc = (rows - 1) / 2, (cols - 1) / 2
    ring_dist = np.maximum(np.abs(r - rc) / rows, np.abs(c - cc) / cols)  # 0 .. 0.5
    arterial = np.zeros((rows, cols), dtype=bool)
    for radius in (0.14, 0.32):  # "2nd" and "3rd" ring
        arterial |= np.abs(ring_dist - radius) < 0.5 / max(rows, cols)
    art_rows = {round(f * (rows - 1)) for f in (0.25, 0.5, 0.75)}
    art_cols = {round(f * (cols - 1)) for f in (0.3, 0.5, 0.7)}
    for ar in art_rows:
        arterial[ar, :] = True
    for ac in art_cols:
        arterial[:, ac] = True

    passable = np.ones((rows, cols), dtype=bool)
    river = round(0.62 * (rows - 1))
    passable[river, :] = False
    passable[river, arterial[river]] = True  # bridges where arterials cross
    palace = (
        slice(round(0.33 * rows), round(0.43 * rows)),
        slice(round(0.43 * cols), round(0.57 * cols)),
    )
    passable[palace] = False
    for pr, pc in ((0.78, 0.56), (0.2, 0.8)):  # two parks
        r0, c0 = round(pr * (rows - 1)), round(pc * (cols - 1))
        passable[r0 : r0 + max(1, rows // 10), c0 : c0 + max(1, cols // 10)] = False

    free = _free_flow(grid, passable, arterial, art_rows, art_cols)
    passable = _largest_component(free, passable)
    free = _free_flow(grid, passable, arterial, art_rows, art_cols) * cfg.trip_scale

    centres = [(0.5, 0.72), (0.45, 0.28), (0.3, 0.5)]  # east CBD, financial street, centre-north
    cent = [(f * (rows - 1), g * (cols - 1)) for f, g in centres]
    dists = np.stack([np.hypot(r - a, c - b) for a, b in cent])
    scale = max(rows, cols) / 20
    business = np.exp(-((dists / (2.0 * scale)) ** 2)).sum(axis=0) * passable
    residential = (ring_dist / 0.5) ** 2 * passable + 0.02 * passable
    inbound = _inbound(dists.min(axis=0), rows, cols)
    return City(
        grid,
        passable,
        arterial,
        free,
        business,
        residential,
        inbound,
        dists.min(axis=0) / scale,
        labels={"district centres": [(round(a), round(b)) for a, b in cent]},
    )


def _free_flow(
    grid: Grid, passable: np.ndarray, arterial: np.ndarray, art_rows: set[int], art_cols: set[int]
) -> npt.NDArray[np.float64]:
    """Free-flow traverse time [dir, row, col]: arterial speed along a road, local otherwise."""
    rows, cols = passable.shape
    h, w = grid.cell_size_m
    free = np.full((8, rows, cols), np.inf)
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS):
        nr, nc = r + dr, c + dc
        on = (nr >= 0) & (nr < rows) & (nc >= 0) & (nc < cols)
        nr, nc = np.clip(nr, 0, rows - 1), np.clip(nc, 0, cols - 1)
        ok = on & passable & passable[nr, nc]
        length = np.hypot(dr * h, dc * w)
        along = arterial & arterial[nr, nc]
        if dr == 0:
            along &= np.isin(r, list(art_rows)) | _ring_step(arterial, r, c, nr, nc)
        elif dc == 0:
            along &= np.isin(c, list(art_cols)) | _ring_step(arterial, r, c, nr, nc)
        else:
            along &= False
        speed = np.where(along, ARTERIAL_KMH, LOCAL_KMH * (0.9 if dr and dc else 1.0)) / 3.6
        free[d] = np.where(ok, length / speed, np.inf)
    return free


def _ring_step(
    arterial: np.ndarray, r: np.ndarray, c: np.ndarray, nr: np.ndarray, nc: np.ndarray
) -> np.ndarray:
    return arterial[r, c] & arterial[nr, nc]


def _largest_component(free: np.ndarray, passable: np.ndarray) -> np.ndarray:
    """Return ``passable`` reduced to its largest strongly connected part (no dead islands)."""
    _, labels = connected_components(
        grid_graph(*free.shape[1:]).matrix(free), directed=True, connection="strong"
    )
    keep = labels == np.bincount(labels[passable.ravel()]).argmax()
    return passable & keep.reshape(passable.shape)


def _inbound(dist: np.ndarray, rows: int, cols: int) -> npt.NDArray[np.float64]:
    """Return how much a move from each cell heads towards the business districts, in [0, 1]."""
    gy, gx = np.gradient(dist)  # dist grows outward: inbound = against the gradient
    norm = np.hypot(gy, gx) + 1e-9
    out = np.zeros((8, rows, cols))
    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS):
        cos = -(dr * gy + dc * gx) / (norm * np.hypot(dr, dc))
        out[d] = np.clip(cos, 0, 1)
    return out


@dataclass
class DayFactors:
    """What makes one day unlike the pattern."""

    demand: float
    rain: bool
    shift_h: float
    incidents: list[tuple[int, int, int, int, float]]  # (row, col, first slot, n slots, factor)


def day_factors(cfg: CityConfig, city: City, rng: np.random.Generator) -> list[DayFactors]:
    """Draw each day's demand level, weather, peak shift and incidents."""
    out = []
    cells = np.argwhere(city.passable)
    for _ in range(cfg.days):
        n_inc = rng.poisson(cfg.incidents_per_day)
        inc = []
        for _ in range(n_inc):
            rr, cc = cells[rng.integers(len(cells))]
            inc.append(
                (
                    int(rr),
                    int(cc),
                    int(rng.integers(cfg.n_slots)),
                    int(rng.integers(1, 4)),
                    float(rng.uniform(1.5, 4.0)),
                )
            )
        out.append(
            DayFactors(
                float(rng.lognormal(0, cfg.demand_sd)),
                bool(rng.random() < 0.25),
                float(rng.normal(0, cfg.shift_sd_h)),
                inc,
            )
        )
    return out


def congestion(
    cfg: CityConfig, city: City, hour: float, *, shift_h: float = 0.0
) -> npt.NDArray[np.float64]:
    """Return the pattern's congestion factor [dir, row, col] at local ``hour``.

    Each peak ramps up within about 40 minutes and ebbs over the following hour; its hot zone is
    a ring around the business districts that spills back outward (queues growing along the
    arterials) as the peak builds, so congestion moves through space within a trip.
    """
    t = hour - shift_h
    morning = _ramp(t, 8.0, 8.6, 9.9)
    evening = _ramp(t, 16.9, 17.6, 19.2)
    midday = 0.2 * np.exp(-(((t - 13.0) / 1.8) ** 2))
    # Ring radius (in 20x20-grid cells from the nearest district centre) grows with the peak.
    front_m = 0.5 + 3.5 * np.clip((t - 8.0) * cfg.wave_speed / 1.2, 0, 1)
    front_e = 0.5 + 4.0 * np.clip((t - 16.9) * cfg.wave_speed / 1.5, 0, 1)
    d = city.centre_dist
    zone_m = np.exp(-(((d - front_m) / 1.3) ** 2)) + 0.4 * np.exp(-((d / 1.5) ** 2))
    zone_e = np.exp(-(((d - front_e) / 1.5) ** 2)) + 0.4 * np.exp(-((d / 1.5) ** 2))
    road = np.where(city.arterial, 1.8, 0.55)  # the fast roads fill up first
    inbound, outbound = city.inbound, np.roll(city.inbound, 4, axis=0)  # the opposite heading
    c = (
        cfg.peak_strength
        * (morning * (0.2 + inbound) * zone_m + evening * (0.2 + outbound) * zone_e)
        * road
        + midday * (0.5 + city.business / max(city.business.max(), 1e-9)) * road
    )
    return np.asarray(c)


def _ramp(t: float, start: float, top: float, end: float) -> float:
    """A peak's intensity: smooth rise from ``start`` to 1 at ``top``, smooth fall to ``end``."""
    if t <= start or t >= end:
        return 0.0
    x = (t - start) / (top - start) if t < top else (end - t) / (end - top)
    return float(x * x * (3 - 2 * x))


def slot_hours(cfg: CityConfig) -> npt.NDArray[np.float64]:
    """Return the mid-slot local hour of each slot."""
    return cfg.hours[0] + (np.arange(cfg.n_slots) + 0.5) * cfg.slot_s / 3600


def pattern_maps(cfg: CityConfig, city: City) -> npt.NDArray[np.float64]:
    """Return the typical weekday maps [slot, dir, row, col] (what experience knows)."""
    mean_weather = 1 + 0.25 * 0.3
    return np.stack(
        [city.free * (1 + mean_weather * congestion(cfg, city, h)) for h in slot_hours(cfg)]
    )


def true_maps(
    cfg: CityConfig, city: City, days: list[DayFactors], rng: np.random.Generator
) -> npt.NDArray[np.float32]:
    """Return the true maps [day, slot, dir, row, col] in seconds (NaN for impossible moves)."""
    rows, cols = city.passable.shape
    out = np.empty((cfg.days, cfg.n_slots, 8, rows, cols), dtype=np.float32)
    hours = slot_hours(cfg)
    for di, f in enumerate(days):
        noise = np.zeros((8, rows, cols))
        level = f.demand * (1.3 if f.rain else 1.0)
        for s, h in enumerate(hours):
            eps = gaussian_filter(rng.normal(0, 1, (8, rows, cols)), sigma=(0, 1, 1)) * 2.5
            noise = 0.7 * noise + np.sqrt(1 - 0.49) * cfg.noise_sd * eps
            cong = level * congestion(cfg, city, h, shift_h=f.shift_h) * np.exp(noise)
            for rr, cc, s0, n, factor in f.incidents:
                if s0 <= s < s0 + n:
                    cong[:, max(rr - 1, 0) : rr + 2, max(cc - 1, 0) : cc + 2] += factor
            tt = city.free * (1 + cong)
            out[di, s] = np.where(np.isfinite(tt), tt, np.nan)
    return out
