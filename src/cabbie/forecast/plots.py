"""Figure like the paper's Fig. 6: predicted vs real traverse time over the test slots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from cabbie.forecast.metrics import scores
from cabbie.grid import DIRECTION_NAMES
from cabbie.maps import TrafficMaps
from cabbie.run import Split


def fig6(path: Path, maps: TrafficMaps, pred: np.ndarray, split: Split, name: str) -> None:
    """Draw three busy (dir, cell) entries over the test days' slots, and the error by slot."""
    test = list(split.test)
    busy = np.argsort((maps.count[test] > 0).sum(axis=(0, 1)).ravel())[::-1][:3]
    fig = Figure(figsize=(10, 10), layout="constrained")  # no pyplot: no global backend state
    axes = fig.subplots(4, 1)
    n_slots = maps.ttm.shape[1]
    x = np.arange(len(test) * n_slots)
    for ax, flat in zip(axes[:3], busy, strict=True):
        d, r, c = np.unravel_index(flat, maps.ttm.shape[2:])
        real = maps.ttm[test, :, d, r, c].ravel()
        ax.plot(x, pred[test, :, d, r, c].ravel(), label=f"{name} forecast")
        ax.plot(x, real, "o", ms=3, label="real (GPS-built)")
        ax.set_ylabel("traverse time (s)")
        ax.set_title(f"cell ({r}, {c}), direction {DIRECTION_NAMES[d]}")
        ax.legend(loc="upper right")
    axes[2].set_xlabel("test slot (days one after the other)")
    err = [scores(pred[test, s], maps.ttm[test, s])["rel_error"] for s in range(n_slots)]
    axes[3].bar(maps.slot_start / 3600, np.array(err) * 100, width=maps.slot_s / 3600 * 0.8)
    axes[3].set_xlabel("slot start (local hour)")
    axes[3].set_ylabel("relative error (%)")
    axes[3].set_title("relative error by slot, test days")
    fig.savefig(path, dpi=80)
