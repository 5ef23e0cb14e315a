"""SUMO's edge travel times -> the grid's true maps (the built-in city's truth format).

A cell's *roads* are the edges with at least ``MIN_ROAD_M`` of their geometry in it (geometry
cut into pieces of <= 50 m, each put into the cell of its midpoint); a cell with a road is
passable, and a move (cell, direction) exists where both cells are passable. Its true time in a
slot is the distance between the two cells' centres times the pace (s per metre of progress
that way) of the best road for it:

    time(c, d) = D_d * min_e  pace_e / cos_e(c, d)     over roads e of c with cos_e >= 0.5

where pace_e is the edge's travel time in that slot over its length and cos_e the
length-weighted mean cosine between the edge's heading in the cell and direction d (a road
within 60 degrees of the move's way; one at 45 degrees needs 1.41 m per metre of progress).
Where no road of the cell heads within 60 degrees of d, the best road's pace counts double (a
detour). This is what a driver who knows the roads needs to cross the cell that way, and what
GPS-matched traverse times measure on average. Slot times come from SUMO's ``edgeData``
(``traveltime``: mean over the slot's vehicles, queues at the edge's end included); an edge no
vehicle used in a slot takes its free-flow time.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import numpy.typing as npt

from cabbie.grid import DIRECTION_OFFSETS, Grid
from cabbie.simulate.sumo.roads import Network

#: Length (m) of an edge in a cell for it to be one of the cell's roads.
MIN_ROAD_M = 50.0
#: A road counts for a direction when its heading is within 60 degrees of it.
MIN_COS = 0.5
#: Pace factor of a move no road of the cell heads towards (a detour).
DETOUR = 2.0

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
    # One group per (cell, edge): its length in the cell, its heading there.
    key = cell * len(net.edges) + net.piece_edge[inside]
    groups, group = np.unique(key, return_inverse=True)
    length = net.piece_len[inside]
    g_len = np.bincount(group, weights=length)
    g_east = np.bincount(group, weights=length * net.piece_east[inside])
    g_north = np.bincount(group, weights=length * net.piece_north[inside])
    road = g_len >= MIN_ROAD_M
    g_cell, g_edge = groups[road] // len(net.edges), groups[road] % len(net.edges)
    g_len, g_east, g_north = g_len[road], g_east[road], g_north[road]
    pace = tt[:, g_edge] / net.length[g_edge][None, :]  # [slot, road] s/m
    passable = np.zeros(grid.n_cells, dtype=bool)
    passable[g_cell] = True
    best_any = _cell_min(g_cell, pace, grid.n_cells)
    h, w = grid.cell_size_m
    out = np.full((tt.shape[0], 8, grid.rows, grid.cols), np.nan)
    grid_ok = passable.reshape(grid.rows, grid.cols)
    for d, (dr, dc) in enumerate(DIRECTION_OFFSETS):
        east, north = float(dc) * w, -float(dr) * h
        dist = float(np.hypot(east, north))
        cos = (g_east * east + g_north * north) / (g_len * dist)
        ahead = cos >= MIN_COS
        best = _cell_min(g_cell[ahead], pace[:, ahead] / cos[ahead][None, :], grid.n_cells)
        p = np.where(np.isfinite(best), best, DETOUR * best_any)
        ok = grid_ok & _neighbour(grid_ok, int(dr), int(dc))
        out[:, d] = np.where(ok[None], (dist * p).reshape(-1, grid.rows, grid.cols), np.nan)
    return out


def _cell_min(cell: npt.NDArray[np.int64], values: FloatArray, n_cells: int) -> FloatArray:
    """Return values[slot, road] minimised per cell: [slot, cell] (inf where a cell has none)."""
    out = np.full((values.shape[0], n_cells), np.inf)
    for s in range(values.shape[0]):
        np.minimum.at(out[s], cell, values[s])
    return out


def _neighbour(passable: npt.NDArray[np.bool_], dr: int, dc: int) -> npt.NDArray[np.bool_]:
    """Return mask[row, col]: the neighbour (row + dr, col + dc) is on the grid and passable."""
    rows, cols = passable.shape
    out = np.zeros_like(passable)
    r0, r1 = max(0, -dr), min(rows, rows - dr)
    c0, c1 = max(0, -dc), min(cols, cols - dc)
    out[r0:r1, c0:c1] = passable[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
    return out


def read_vehroutes(path: Path) -> list[tuple[int, float, float, list[str], list[float]]]:
    """Return each fare's driven route from SUMO's vehroute output: (fare index, depart,
    arrival, edges, exit times), seconds of the day. The route with exit times is the one
    driven (SUMO keeps the passed edges in it when a vehicle is re-routed); a fare whose exit
    times do not match its edges (one that never arrived) is left out."""
    out: list[tuple[int, float, float, list[str], list[float]]] = []
    vehicle: ET.Element | None = None
    for event, el in ET.iterparse(path, events=("start", "end")):
        if event == "start" and el.tag == "vehicle":
            vehicle = el
        elif event == "end" and el.tag == "route" and vehicle is not None and el.get("exitTimes"):
            edges = el.get("edges", "").split()
            exits = [float(x) for x in el.get("exitTimes", "").split()]
            v_id, arrival = vehicle.get("id", ""), vehicle.get("arrival")
            if v_id.startswith("f") and arrival is not None and len(exits) == len(edges) > 0:
                out.append((int(v_id[1:]), float(vehicle.get("depart", "nan")), float(arrival),
                            edges, exits))  # fmt: skip
        elif event == "end" and el.tag == "vehicle":
            vehicle = None
            el.clear()
    return out
