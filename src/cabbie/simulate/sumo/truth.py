"""SUMO's edge travel times -> the grid's true maps (the built-in city's truth format).

A move (cell, direction) exists where both cells hold road (at least ``MIN_ROAD_M`` of drivable
edges); its true time is the distance between the two cells' centres times the *pace* (s per
metre of progress in that direction) of the cell's roads:

    pace(c, d) = sum_p w_p (t_p / L_p) / max(cos a_p, 0.5) / sum_p w_p,  w_p = L_p max(cos a_p, 0)

over the pieces p of road in cell c (edge geometry cut into <= 50 m; t_p / L_p is its edge's
travel time per metre in that slot, a_p the angle between the piece's heading and direction d).
Roads heading the move's way weigh most, a road at 60 degrees or more counts as half as fast in
that direction; where no road in the cell heads within 90 degrees of d, the pace is twice the
cell's length-weighted mean pace (a detour). Slot times come from SUMO's ``edgeData``
(``traveltime``: mean over the slot's vehicles, queues at the edge's end included); an edge no
vehicle used in a slot takes its free-flow time.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cabbie.grid import DIRECTION_OFFSETS, Grid
from cabbie.simulate.sumo.network import Network

#: Road length (m) a cell needs to be passable.
MIN_ROAD_M = 50.0

FloatArray = npt.NDArray[np.float64]


def read_edge_data(
    path: Path, net: Network, *, begin_s: float, slot_s: int, n_slots: int
) -> FloatArray:
    """Return tt[slot, edge] (s) from an edgeData file whose intervals are the slots from
    ``begin_s``; an edge without data in a slot gets its free-flow time."""
    index = {e: i for i, e in enumerate(net.edges)}
    tt = np.full((n_slots, len(net.edges)), np.nan)
    slot = -1
    for _, el in ET.iterparse(path, events=("start",)):
        if el.tag == "interval":
            slot = round((float(el.get("begin", "0")) - begin_s) / slot_s)
        elif el.tag == "edge" and 0 <= slot < n_slots:
            i = index.get(el.get("id", ""))
            value = el.get("traveltime")
            if i is not None and value is not None:
                tt[slot, i] = float(value)
    return np.where(np.isfinite(tt) & (tt > 0), tt, net.free_time[None, :])


def move_times(grid: Grid, net: Network, tt: FloatArray) -> FloatArray:
    """Return the true maps [slot, dir, row, col] (s, NaN = no move) of edge times tt[slot, edge]
    (see the module's rule)."""
    inside = grid.contains(net.piece_lon, net.piece_lat)
    row, col = grid.cell_of(net.piece_lon[inside], net.piece_lat[inside])
    cell = row.astype(np.int64) * grid.cols + col
    e = net.piece_edge[inside]
    length = net.piece_len[inside]
    pace = tt[:, e] / net.length[e][None, :]  # [slot, piece] s/m
    road = np.bincount(cell, weights=length, minlength=grid.n_cells)
    passable = (road >= MIN_ROAD_M).reshape(grid.rows, grid.cols)
    mean_pace = _cell_sums(cell, length[None, :] * pace, grid) / np.maximum(road, 1e-9)
    h, w = grid.cell_size_m
    out = np.full((tt.shape[0], 8, grid.rows, grid.cols), np.nan)
    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS):
        east, north = float(dc) * w, -float(dr) * h
        dist = float(np.hypot(east, north))
        cos = (net.piece_east[inside] * east + net.piece_north[inside] * north) / dist
        wgt = length * np.maximum(cos, 0.0)
        num = _cell_sums(cell, (wgt / np.maximum(cos, 0.5))[None, :] * pace, grid)
        den = np.bincount(cell, weights=wgt, minlength=grid.n_cells)
        p = np.where(den > 0, num / np.where(den > 0, den, 1.0), 2.0 * mean_pace)
        ok = passable & _neighbour(passable, int(dr), int(dc))
        out[:, d] = np.where(ok[None], (dist * p).reshape(-1, grid.rows, grid.cols), np.nan)
    return out


def _cell_sums(cell: npt.NDArray[np.int64], values: FloatArray, grid: Grid) -> FloatArray:
    """Return values[slot, piece] summed per cell: [slot, cell]."""
    out = np.zeros((values.shape[0], grid.n_cells))
    for s in range(values.shape[0]):
        out[s] = np.bincount(cell, weights=values[s], minlength=grid.n_cells)
    return out


def _neighbour(passable: npt.NDArray[np.bool_], dr: int, dc: int) -> npt.NDArray[np.bool_]:
    """Return mask[row, col]: the neighbour (row + dr, col + dc) is on the grid and passable."""
    rows, cols = passable.shape
    out = np.zeros_like(passable)
    r0, r1 = max(0, -dr), min(rows, rows - dr)
    c0, c1 = max(0, -dc), min(cols, cols - dc)
    out[r0:r1, c0:c1] = passable[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
    return out
