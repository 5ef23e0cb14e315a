"""bench/ingest.py's whole-process baseline: a vectorised pandas script doing less than
``cabbie ingest`` (no cleaning, no trips, no rejects, no demonstrations, no accounting).

Usage: python bench/baselines/pandas_ttm.py FIXES.parquet OUT.npz MINLON MINLAT MAXLON MAXLAT
ROWS COLS

It reads the fixes, keeps those in the box, sorts them by (vehicle, time), puts each on the grid,
and where a vehicle's next fix is in a neighbouring cell takes the time since it entered its
cell as a traverse time; the maps are the mean per (day, 20-min slot, direction, row, col) of
Beijing local time, written as ttm.npz. What a user would write in an afternoon, and the
number to beat by ``cabbie ingest`` (issue 24: at least 2x as fast, start-up included).
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd

#: [(d_row + 1) * 3 + d_col + 1] -> direction index, N NE E SE S SW W NW (the maps' order).
DIRS = np.array([7, 0, 1, 6, -1, 2, 5, 4, 3])


def main() -> None:
    src, out = sys.argv[1], sys.argv[2]
    x0, y0, x1, y1 = (float(v) for v in sys.argv[3:7])
    rows, cols = int(sys.argv[7]), int(sys.argv[8])
    df = pd.read_parquet(src, columns=["vehicle_id", "ts", "lon", "lat"])
    df = df[(df.lon >= x0) & (df.lon < x1) & (df.lat >= y0) & (df.lat < y1)]
    df = df.sort_values(["vehicle_id", "ts"], kind="stable")
    r = ((y1 - df.lat.to_numpy()) / (y1 - y0) * rows).astype(np.int64).clip(0, rows - 1)
    c = ((df.lon.to_numpy() - x0) / (x1 - x0) * cols).astype(np.int64).clip(0, cols - 1)
    v = df.vehicle_id.to_numpy()
    t = df.ts.dt.tz_convert("Asia/Shanghai").dt.tz_localize(None).to_numpy().astype("int64") / 1e9
    cell = r * cols + c
    change = np.r_[True, (cell[1:] != cell[:-1]) | (v[1:] != v[:-1])]
    start = np.flatnonzero(change)  # the fix where a vehicle enters a cell
    nxt = np.r_[start[1:], len(cell)]
    same_vehicle = np.r_[v[start[1:]] == v[start[:-1]], False]
    step = start[1:]
    dr = np.r_[r[step] - r[start[:-1]], 0]
    dc = np.r_[c[step] - c[start[:-1]], 0]
    ok = same_vehicle & (np.abs(dr) <= 1) & (np.abs(dc) <= 1) & (nxt < len(cell))
    enter = t[start[ok]]
    leave = t[nxt[ok]]
    direction = DIRS[(dr[ok] + 1) * 3 + dc[ok] + 1]
    day = (enter // 86400).astype(np.int64)
    slot = ((enter % 86400) // 1200).astype(np.int64)
    moves = pd.DataFrame(
        {
            "day": day - day.min(),
            "slot": slot,
            "dir": direction,
            "row": r[start[ok]],
            "col": c[start[ok]],
            "s": leave - enter,
        }
    )
    mean = moves.groupby(["day", "slot", "dir", "row", "col"]).s.mean()
    ttm = np.full((int(moves.day.max()) + 1, 72, 8, rows, cols), np.nan)
    ttm[tuple(np.array(mean.index.to_list()).T)] = mean.to_numpy()
    np.savez_compressed(out, ttm=ttm)


if __name__ == "__main__":
    main()
