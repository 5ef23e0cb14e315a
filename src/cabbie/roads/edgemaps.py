"""Traversals -> edge traverse-time maps etm[day, slot, edge] and edge-level demonstrations.

Rule: a traversal counts in the slot (of the run's maps: same days, slots and time zone as
ttm.npz) in which the edge was entered; its time is ``(t_exit - t_enter) / share``, the time of
the part driven scaled to the whole edge, and only traversals that drove at least
``MIN_SHARE`` of their edge count (a few metres of an edge say little about its time). An
entry is the mean of its traversals; ``count`` holds how many; no data is NaN.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from cabbie.maps import EPOCH_DAY, TrafficMaps
from cabbie.run import FINGERPRINT_KEY, read_npz, write_npz
from cabbie.timezone import utc_offsets

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
#: The least share of an edge a traversal must drive to give the edge a time.
MIN_SHARE = 0.5
_KEYS = ("etm", "count", "day", "slot_start", "slot_s", "tz", "edge_id", "stat")


@dataclass
class EdgeMaps:
    """Edge traverse times [day, slot, edge] (s, NaN = no data) with their axes."""

    etm: npt.NDArray[np.float32]
    count: npt.NDArray[np.int32]
    day: npt.NDArray[np.datetime64]
    slot_start: IntArray  # seconds after local midnight
    slot_s: int
    tz: str
    edge_id: npt.NDArray[np.str_]
    stat: str  # "mean" (GPS) or "truth"

    def save(self, path: Path, *, fingerprint: str = "") -> None:
        """Write the maps (.npz, atomically), recording ``fingerprint`` if given."""
        made = {FINGERPRINT_KEY: np.array(fingerprint)} if fingerprint else {}
        write_npz(
            path,
            **made,
            etm=self.etm,
            count=self.count,
            day=self.day,
            slot_start=self.slot_start,
            slot_s=np.array(self.slot_s),
            tz=np.array(self.tz),
            edge_id=self.edge_id.astype(str),
            stat=np.array(self.stat),
        )

    @classmethod
    def load(cls, path: Path) -> EdgeMaps:
        """Return the maps written by :meth:`save` (ArtifactError naming a bad file)."""
        z = read_npz(path, _KEYS, made_by="cabbie match")
        return cls(
            etm=z["etm"],
            count=z["count"],
            day=z["day"],
            slot_start=z["slot_start"],
            slot_s=int(z["slot_s"]),
            tz=str(z["tz"]),
            edge_id=z["edge_id"],
            stat=str(z["stat"]),
        )

    def coverage_by_slot(self) -> FloatArray:
        """Return, per slot, the share of (day with data, edge) entries that hold a time."""
        seen = np.isfinite(self.etm)
        days = seen.any(axis=(1, 2))
        if not days.any():
            return np.zeros(self.etm.shape[1])
        return np.asarray(seen[days].mean(axis=(0, 2)), dtype=np.float64)


def day_slot(
    t_utc: FloatArray, axes: TrafficMaps
) -> tuple[IntArray, IntArray, npt.NDArray[np.bool_]]:
    """Return (day index, slot index, inside) of UTC times on the maps' axes; ``inside`` is False
    for a time on a day the maps lack or outside their hours."""
    day_no, slot, hours = local_day_slot(t_utc, axes.tz, axes.slot_start, axes.slot_s)
    days = (axes.day - EPOCH_DAY).astype(np.int64)
    pos = np.clip(np.searchsorted(days, day_no), 0, len(days) - 1)
    inside = (days[pos] == day_no) & hours
    return pos, np.clip(slot, 0, len(axes.slot_start) - 1), inside


def local_day_slot(
    t_utc: FloatArray, tz: str, slot_start: IntArray, slot_s: float
) -> tuple[IntArray, IntArray, npt.NDArray[np.bool_]]:
    """Return (local day number since 1970-01-01, slot, inside the slots' hours) of UTC times:
    :func:`day_slot` on any day (the live edge maps', ``cabbie.live.roads``)."""
    local = t_utc + utc_offsets(t_utc, tz)
    day_no = np.floor(local / 86400).astype(np.int64)
    second = local - day_no * 86400
    slot = np.floor((second - slot_start[0]) / slot_s).astype(np.int64)
    return day_no, slot, (slot >= 0) & (slot < len(slot_start))


def timed(t_enter: FloatArray, t_exit: FloatArray, share: FloatArray) -> npt.NDArray[np.bool_]:
    """Return which traversals give their edge a time (the module's rule)."""
    return (share >= MIN_SHARE) & (t_exit >= t_enter)


def edge_seconds(t_enter: FloatArray, t_exit: FloatArray, share: FloatArray) -> FloatArray:
    """Return the time of each traversal's edge: the part driven scaled to the whole edge."""
    return (t_exit - t_enter) / share


def build_etm(
    edge: IntArray,
    t_enter: FloatArray,
    t_exit: FloatArray,
    share: FloatArray,
    edge_id: npt.NDArray[np.str_],
    axes: TrafficMaps,
) -> EdgeMaps:
    """Return the GPS edge maps of traversals (the module's rule) on ``axes``' days and slots."""
    n_days, n_slots, n_edges = len(axes.day), len(axes.slot_start), len(edge_id)
    day, slot, inside = day_slot(t_enter, axes)
    ok = inside & timed(t_enter, t_exit, share)
    key = (day[ok] * n_slots + slot[ok]) * n_edges + edge[ok]
    size = n_days * n_slots * n_edges
    seconds = edge_seconds(t_enter[ok], t_exit[ok], share[ok])
    total = np.bincount(key, weights=seconds, minlength=size)
    count = np.bincount(key, minlength=size)
    with np.errstate(invalid="ignore", divide="ignore"):
        etm = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    shape = (n_days, n_slots, n_edges)
    return EdgeMaps(
        etm=etm.reshape(shape).astype(np.float32),
        count=count.reshape(shape).astype(np.int32),
        day=axes.day,
        slot_start=axes.slot_start,
        slot_s=axes.slot_s,
        tz=axes.tz,
        edge_id=edge_id,
        stat="mean",
    )


def edge_demos(
    trip_id: IntArray,
    seq: IntArray,
    edge: IntArray,
    t_enter: FloatArray,
    v: IntArray,
    axes: TrafficMaps,
) -> pa.Table:
    """Return the edge-level demonstrations: per traversal (trip, step, day, slot, edge) the
    trip's destination node (the end node of its last edge) and the next edge driven (-1 at
    the destination). Rows are in trip and step order (traversals as written)."""
    last = np.r_[trip_id[1:] != trip_id[:-1], True] if len(trip_id) else np.zeros(0, bool)
    next_edge = np.r_[edge[1:], -1] if len(edge) else edge
    next_edge = np.where(last, -1, next_edge)
    end_of_trip = np.flatnonzero(last)
    trip_of_row = np.cumsum(np.r_[0, last[:-1]]) if len(last) else last.astype(np.int64)
    dest = v[edge[end_of_trip]][trip_of_row] if len(edge) else v[:0]
    day, slot, _ = day_slot(t_enter, axes)
    return pa.table(
        {
            "trip_id": pa.array(trip_id, pa.int64()),
            "step": pa.array(seq, pa.int32()),
            "day": pa.array(axes.day[day].astype("datetime64[D]"), pa.date32()),
            "slot": pa.array(slot, pa.int16()),
            "edge": pa.array(edge, pa.int32()),
            "dest_node": pa.array(dest, pa.int32()),
            "next_edge": pa.array(next_edge, pa.int32()),
        }
    )
