"""A stand-in edge forecast until the edge forecasters land: the historical average of the same
slot over the previous 4 days' GPS edge maps (out of sample by construction), written with the
grid forecast's arrays (pred, role, fold) to RUN/roads/forecast/ha/forecast.npz.

Usage: python bench/baselines/edge_ha.py RUN
"""

from __future__ import annotations

import sys
import warnings

import numpy as np

from cabbie.roads.edgemaps import EdgeMaps
from cabbie.run import Run, write_npz

DAYS = 4


def main(run_dir: str) -> None:
    run = Run(run_dir)
    etm = EdgeMaps.load(run.etm).etm.astype(np.float64)
    n = etm.shape[0]
    role = np.array(run.split(n).roles(n))
    pred = np.full(etm.shape, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # entries no earlier day observed
        for d in range(1, n):
            pred[d] = np.nanmean(etm[max(0, d - DAYS) : d], axis=0)
    path = run.road_forecast_npz("ha")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_npz(path, pred=pred, role=role, fold=np.where(role == "history", -1, 0))
    print(f"{path}: {np.isfinite(pred).mean():.1%} of the entries forecast")


if __name__ == "__main__":
    main(sys.argv[1])
