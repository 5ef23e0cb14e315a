"""Split a vehicle's clean fixes into trips (vectorised over a chunk of whole vehicles).

- With an occupancy flag: a trip is a run of "carrying a passenger" fixes (the paper's choice);
  with ``occupied_only=False`` the empty runs are trips too.
- With a source trip key (Porto's TRIP_ID): a trip is a run of fixes with the same key.
- Otherwise: fixes are split at long stays (standing within ``stay_radius_m`` for ``stay_s``).
In every mode a time gap longer than ``gap_s`` or a jump faster than ``max_speed_kmh`` between
two fixes ends the trip: the path in between cannot be interpolated honestly.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from cabbie.ingest.clean import BoolArray, FloatArray, IntArray, fast_segments
from cabbie.ingest.config import IngestConfig


def segment_trips(
    vid: IntArray,
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    cfg: IngestConfig,
    *,
    occupied: BoolArray | None = None,
    trip_key: npt.NDArray[np.int64] | None = None,
    fast: BoolArray | None = None,
) -> IntArray:
    """Return the trip number (0, 1, ... in row order) of each fix, -1 for fixes in no trip.

    ``x``, ``y``: positions in metres (:func:`grid.local_metres`).
    ``occupied``: the flag per fix (False for unknown), ``trip_key``: an integer code of the
    source trip per fix; both None when the source has none. ``fast``: the rows'
    :func:`clean.fast_segments`, if already known.
    """
    n = len(t)
    brk = np.ones(n, dtype=bool)  # brk[i]: a trip cannot continue from fix i-1 to fix i
    keep = np.ones(n, dtype=bool)
    if n > 1:
        if fast is None:
            fast = fast_segments(vid, t, x, y, cfg.max_speed_kmh)
        brk[1:] = (vid[1:] != vid[:-1]) | (t[1:] - t[:-1] > cfg.gap_s) | fast
        if trip_key is not None:
            brk[1:] |= trip_key[1:] != trip_key[:-1]
        if occupied is not None:
            brk[1:] |= occupied[1:] != occupied[:-1]
    if occupied is not None and cfg.occupied_only:
        keep &= occupied
    if occupied is None and trip_key is None:
        in_stay, stay_end = _stays(brk, t, x, y, cfg)
        keep &= ~in_stay
        brk |= stay_end
    starts = keep & (brk | ~np.concatenate(([False], keep[:-1])))
    return np.where(keep, np.cumsum(starts) - 1, -1)


def _stays(
    brk: BoolArray, t: FloatArray, x: FloatArray, y: FloatArray, cfg: IngestConfig
) -> tuple[BoolArray, BoolArray]:
    """Return (fix is inside a stay, fix ends a stay) for runs of near-stationary steps."""
    n = len(t)
    still = np.zeros(n, dtype=bool)  # still[i]: the step from fix i-1 to fix i barely moves
    if n > 1:
        step = np.hypot(x[1:] - x[:-1], y[1:] - y[:-1])
        still[1:] = ~brk[1:] & (step < cfg.stay_radius_m)
    prev = np.concatenate(([False], still[:-1]))
    nxt = np.concatenate((still[1:], [False]))
    first_step = np.flatnonzero(still & ~prev)  # run of still steps s..e covers fixes s-1..e
    last_step = np.flatnonzero(still & ~nxt)
    a, e = first_step - 1, last_step
    net = np.hypot(x[e] - x[a], y[e] - y[a])
    stay = (t[e] - t[a] >= cfg.stay_s) & (net <= cfg.stay_radius_m)
    a, e = a[stay], e[stay]
    # Fixes a+1 .. e-1 are inside the stay; the trip before ends at a, the next starts at e.
    diff = np.zeros(n + 1, dtype=np.int64)
    np.add.at(diff, a + 1, 1)
    np.add.at(diff, e, -1)
    in_stay = np.cumsum(diff[:n]) > 0
    stay_end = np.zeros(n, dtype=bool)
    stay_end[e] = True
    return in_stay, stay_end
