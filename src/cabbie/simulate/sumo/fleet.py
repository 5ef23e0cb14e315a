"""The taxis: their fares, what they know, and their GPS.

- Fares follow the background's OD pattern (``demand.od_trips``) with ``cfg.fare_peak_share``
  in each peak (a quarter: taxis work all day), ``cfg.fares_per_day`` x the day's level a day;
  each fare is one SUMO vehicle of type ``taxi`` from the pickup edge to the drop-off edge.
  Fares are put on taxis afterwards (``simulate.drivers.assign_vehicles``, the built-in city's
  rule: a taxi is free 150 s after a drop-off); the empty drive between fares
  is not simulated, a taxi reports two empty fixes where it dropped off.
- What a taxi knows (:func:`history`, :func:`anticipate`): for every edge and slot, the median
  of the edge's slot times over all previous days (before the first day: the equilibrium's
  times), scaled by what it sees now: every ``cfg.replan_s`` each edge's
  current travel time (SUMO's, from the vehicles on it now; 1 where it is empty) divided by its
  known time gives a ratio r, and the taxis expect ``known[k] * r ** (0.5 ** (k - now))`` in
  slot k, today's deviation fading by half a slot (the built-in city's experienced drivers).
  These times are set as SUMO's global edge weights per slot (``edge.adaptTraveltime``); a
  taxi is routed on them when it departs (``vehicle.rerouteTraveltime``) and every taxi on the
  road is re-routed at each re-plan from its next edge on (``simulation.findRoute``,
  ``vehicle.setRoute``; see :mod:`day`), time-dependent: an edge costs the weight of the slot
  the taxi is expected to enter it in.
- GPS: a fix every ``cfg.fix_interval_s`` of each fare, its position as SUMO has it (in the
  mesoscopic model, the vehicle's segment), with the built-in city's noise, dropout and garbage.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cabbie.simulate.sumo.config import SumoConfig
from cabbie.simulate.sumo.demand import DayFactors, Trips, od_trips
from cabbie.simulate.sumo.roads import Network

FloatArray = npt.NDArray[np.float64]
_M_PER_DEG = 111_195.0
#: A taxi's ratio of seen to known time is clipped to this range.
RATIO = (0.25, 20.0)


def fares(cfg: SumoConfig, net: Network, factors: DayFactors, rng: np.random.Generator) -> Trips:
    """Return one day's taxi fares (pickup and drop-off edges, departure times)."""
    n = max(1, round(cfg.fares_per_day * factors.level))
    peaks = (cfg.fare_peak_share, cfg.fare_peak_share)
    return od_trips(n, cfg, net, rng, shift_h=factors.shift_h, peaks=peaks)


def history(previous: list[FloatArray], prior: FloatArray) -> FloatArray:
    """Return what the taxis know before a day: the median of the previous days' tt[slot, edge],
    else ``prior`` (the equilibrium's)."""
    if not previous:
        return prior.copy()
    return np.median(np.stack(previous), axis=0)


def anticipate(known: FloatArray, now: int, ratio: FloatArray) -> FloatArray:
    """Return the expected tt[slot, edge] for slots ``now`` .. end: ``known`` scaled by the ratio
    seen now, fading by half a slot."""
    k = np.arange(known.shape[0] - now)[:, None]
    r = np.clip(ratio, *RATIO)[None, :]
    return known[now:] * r ** (0.5**k)


def gps(
    cfg: SumoConfig,
    lon: FloatArray,
    lat: FloatArray,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Return noisy (lon, lat) of the true positions and the mask of fixes kept (dropout);
    garbage fixes are (0, 0) or a jump 0.08 degrees east."""
    finite = lat[np.isfinite(lat)]
    lat0 = np.radians(float(np.median(finite))) if len(finite) else 0.0
    lon = lon + rng.normal(0, cfg.gps_noise_m, len(lon)) / (_M_PER_DEG * np.cos(lat0))
    lat = lat + rng.normal(0, cfg.gps_noise_m, len(lat)) / _M_PER_DEG
    u = rng.random(len(lon))
    zero = u < cfg.garbage / 2
    jump = (u >= cfg.garbage / 2) & (u < cfg.garbage)
    lon = np.where(zero, 0.0, np.where(jump, lon + 0.08, lon))
    lat = np.where(zero, 0.0, lat)
    return lon, lat, (u >= cfg.dropout) | zero | jump
