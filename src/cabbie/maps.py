"""Traverse-time maps (TTM): the tensor, its axes, slots and peak hours, direction medians.

``ttm[day, slot, dir, row, col]`` is the mean (or median / trimmed mean) traverse time in seconds
of the moves that leave cell (row, col) in direction ``dir`` and entered it during that slot;
``count`` holds the number of moves behind each entry; no data is NaN, never 0.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.run import FINGERPRINT_KEY, READ_ERRORS, damaged, read_npz, write_npz

EPOCH_DAY = np.datetime64("1970-01-01", "D")
#: Local hours counted as peak in reports and metrics (the paper's morning and evening rush).
PEAK_HOURS = ((8.0, 10.0), (17.0, 19.0))
#: The traverse time assumed for a move no map gives a time for (planning clock, filling).
TYPICAL_S = 120.0


def slot_of(
    seconds: npt.ArrayLike, *, first_s: float, slot_s: float, n_slots: int
) -> npt.NDArray[np.int64]:
    """Return the slot index of each time ``seconds`` (on the same clock as ``first_s``, the start
    of slot 0), clipped into ``0 .. n_slots - 1`` so that a time before the first slot or after
    the last one reads the nearest slot's map."""
    s = (np.asarray(seconds, dtype=np.float64) - first_s) // slot_s
    # A time that is not finite (a route through a blocked move) has no slot: read slot 0, as
    # NaN would otherwise cast to -2**63 and break every index taken with it.
    s = np.where(np.isfinite(s), s, 0)
    return np.clip(s, 0, n_slots - 1).astype(np.int64)


def peak_mask(slot_start: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """Return which slots (seconds after local midnight) start inside the peak hours."""
    h = np.asarray(slot_start) / 3600
    return np.any([(h >= a) & (h < b) for a, b in PEAK_HOURS], axis=0)


#: The arrays of a maps file (ttm.npz), besides the fingerprint of what made it.
_KEYS = ("ttm", "count", "day", "slot_start", "grid", "slot_s", "tz", "stat")


@dataclass
class TrafficMaps:
    """The TTM tensor of a run with its axes."""

    ttm: npt.NDArray[np.float32]  # [day, slot, dir, row, col] seconds, NaN = no data
    count: npt.NDArray[np.int32]  # [day, slot, dir, row, col] moves behind each entry
    day: npt.NDArray[np.datetime64]  # [day] local calendar dates
    slot_start: npt.NDArray[np.int64]  # [slot] seconds after local midnight
    grid: Grid
    slot_s: int
    tz: str
    stat: str

    def save(self, path: Path, *, fingerprint: str = "") -> None:
        """Write the maps to ``path`` (.npz, atomically), recording ``fingerprint`` if given."""
        made = {FINGERPRINT_KEY: np.array(fingerprint)} if fingerprint else {}
        write_npz(
            path,
            **made,
            ttm=self.ttm,
            count=self.count,
            day=self.day,
            slot_start=self.slot_start,
            grid=np.array(json.dumps(self.grid.to_dict())),
            slot_s=np.array(self.slot_s),
            tz=np.array(self.tz),
            stat=np.array(self.stat),
        )

    @classmethod
    def load(cls, path: Path) -> TrafficMaps:
        """Return the maps written by :meth:`save`; ArtifactError naming ``path`` if it is missing,
        damaged or its arrays do not fit together."""
        # The true maps are a simulator's (RUN/truth/), the others the ingest's.
        made_by = "cabbie simulate" if Path(path).parent.name == "truth" else "cabbie ingest"
        z = read_npz(path, _KEYS, made_by=made_by)
        try:
            maps = cls(
                ttm=z["ttm"],
                count=z["count"],
                day=z["day"],
                slot_start=z["slot_start"],
                grid=Grid.from_dict(json.loads(str(z["grid"]))),
                slot_s=int(z["slot_s"]),
                tz=str(z["tz"]),
                stat=str(z["stat"]),
            )
        except (*READ_ERRORS, CabbieError) as exc:
            raise damaged(path, exc, made_by) from None
        shape = (len(maps.day), len(maps.slot_start), 8, maps.grid.rows, maps.grid.cols)
        if maps.ttm.shape != shape or maps.count.shape != shape:
            why = ValueError(f"maps of shape {maps.ttm.shape}, axes say {shape}")
            raise damaged(path, why, made_by)
        return maps

    def slot_of(self, seconds_of_day: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Return the slot index of each local time of day (seconds after midnight), clipped."""
        return slot_of(
            seconds_of_day,
            first_s=float(self.slot_start[0]),
            slot_s=self.slot_s,
            n_slots=len(self.slot_start),
        )

    def peak_slots(self) -> npt.NDArray[np.bool_]:
        """Return which slots start inside the peak hours."""
        return peak_mask(self.slot_start)

    def day_positions(self, dates: pa.Array | pa.ChunkedArray) -> npt.NDArray[np.int64]:
        """Return each date's index on the ``day`` axis (-1 for dates the maps do not have)."""
        d = pc.cast(dates, pa.int32()).to_numpy(zero_copy_only=False).astype(np.int64)
        axis = (self.day - EPOCH_DAY).astype(np.int64)
        if not len(axis):
            return np.full(len(d), -1, dtype=np.int64)
        pos = np.clip(np.searchsorted(axis, d), 0, len(axis) - 1)
        return np.where(axis[pos] == d, pos, -1)

    def on_days(self, days: npt.NDArray[np.datetime64]) -> npt.NDArray[np.float32]:
        """Return the TTM on another day axis ``days`` (NaN for the days these maps lack)."""
        out = np.full((len(days), *self.ttm.shape[1:]), np.nan, dtype=np.float32)
        index = {d: i for i, d in enumerate(self.day.tolist())}
        for j, d in enumerate(days.tolist()):
            if d in index:
                out[j] = self.ttm[index[d]]
        return out

    def coverage_by_slot(self) -> npt.NDArray[np.float64]:
        """Return, per slot of day, the share of on-map (day, dir, cell) entries with data."""
        valid = self.grid.valid_moves()  # [dir, row, col]
        has = (self.count > 0) & valid[None, None]
        denom = valid.sum() * self.count.shape[0]
        return has.sum(axis=(0, 2, 3, 4)) / max(int(denom), 1)


def direction_medians(ttm: npt.NDArray[np.floating]) -> npt.NDArray[np.float64]:
    """Return the median finite traverse time per direction of ``ttm[..., 8, R, C]`` (NaN: none)."""
    finite = np.where(np.isfinite(ttm), ttm, np.nan).astype(np.float64)
    flat = np.moveaxis(finite, -3, 0).reshape(finite.shape[-3], -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a direction with no data stays NaN
        return np.asarray(np.nanmedian(flat, axis=1))


def fill_blanks(
    ttm: npt.NDArray[np.floating],
    fit_days: np.ndarray,
    allowed: np.ndarray,
    *,
    typical_s: float = TYPICAL_S,
) -> npt.NDArray[np.float64]:
    """Return ``ttm`` [day, slot, 8, R, C] with blank entries filled one way, as every router,
    score and time-reward VIN sees them.

    Blank entries (no GPS move observed in that slot) get, in order: the median of the same
    (slot, direction, cell) over the fitting days; the median of that direction over all
    fitting data (``typical_s`` where no direction has any). Moves outside ``allowed[8, R, C]``
    (out of or into a cell no driver ever visited) become inf.
    """
    if allowed.ndim == 1:  # a road network's maps [day, slot, edge]
        return _fill_edges(ttm, fit_days, allowed, typical_s)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # entries never observed stay NaN
        hist = np.nanmedian(ttm[fit_days], axis=0)  # [slot, 8, R, C]
    typical = direction_medians(ttm[fit_days])  # [8]
    typical = np.nan_to_num(
        typical, nan=float(np.nanmedian(typical)) if np.isfinite(typical).any() else typical_s
    )
    out = np.where(np.isfinite(ttm), ttm, hist[None]).astype(np.float64)
    out = np.where(np.isfinite(out), out, typical[None, None, :, None, None])
    return np.where(allowed[None, None], out, np.inf)


def _fill_edges(
    etm: npt.NDArray[np.floating], fit_days: np.ndarray, allowed: np.ndarray, typical_s: float
) -> npt.NDArray[np.float64]:
    """``fill_blanks`` of edge maps [day, slot, edge]: the median of the same (slot, edge) over
    the fitting days, then the edge's median over all fitting data, then the median edge."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # entries never observed stay NaN
        hist = np.nanmedian(etm[fit_days], axis=0)  # [slot, edge]
        typical = np.nanmedian(etm[fit_days], axis=(0, 1))  # [edge]
    fallback = float(np.nanmedian(typical)) if np.isfinite(typical).any() else typical_s
    out = np.where(np.isfinite(etm), etm, hist[None]).astype(np.float64)
    out = np.where(np.isfinite(out), out, np.nan_to_num(typical, nan=fallback)[None, None])
    return np.where(allowed[None, None], out, np.inf)


def never_seen(ttm: np.ndarray) -> np.ndarray:
    """Return mask[dir, row, col]: True where ``ttm[day, slot, dir, row, col]`` has no finite
    entry on any day and slot (a move no GPS trace ever made)."""
    return ~np.isfinite(ttm).any(axis=(0, 1))
