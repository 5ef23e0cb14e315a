"""Figures: like the paper's Fig. 6, predicted vs real traverse time over the test slots; the
road network coloured by (predicted) traffic."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from cabbie.forecast.data import SlotMaps
from cabbie.forecast.metrics import scores
from cabbie.roads.network import RoadNetwork
from cabbie.run import Split

#: The road map's colours: green at the speed limit to red at this many times its time.
CONGESTION_TOP = 3.0
CONGESTION_CMAP = "RdYlGn_r"


def fig6(path: Path, maps: SlotMaps, pred: np.ndarray, split: Split, name: str) -> None:
    """Draw three busy entries (a cell's direction, or a road segment) over the test days'
    slots, and the error by slot."""
    test = list(split.test)
    n_days, n_slots = len(test), maps.values.shape[1]
    busy = np.argsort((maps.count[test] > 0).sum(axis=(0, 1)).ravel())[::-1][:3]
    real_all = maps.values[test].reshape(n_days, n_slots, -1)
    pred_all = pred[test].reshape(n_days, n_slots, -1)
    fig = Figure(figsize=(10, 10), layout="constrained")  # no pyplot: no global backend state
    axes = fig.subplots(4, 1)
    x = np.arange(n_days * n_slots)
    for ax, flat in zip(axes[:3], busy, strict=False):
        ax.plot(x, pred_all[:, :, flat].ravel(), label=f"{name} forecast")
        ax.plot(x, real_all[:, :, flat].ravel(), "o", ms=3, label="real (GPS-built)")
        ax.set_ylabel("traverse time (s)")
        ax.set_title(maps.entry_name(int(flat)))
        ax.legend(loc="upper right")
    axes[2].set_xlabel("test slot (days one after the other)")
    err = [scores(pred[test, s], maps.values[test, s])["rel_error"] for s in range(n_slots)]
    axes[3].bar(maps.slot_start / 3600, np.array(err) * 100, width=maps.slot_s / 3600 * 0.8)
    axes[3].set_xlabel("slot start (local hour)")
    axes[3].set_ylabel("relative error (%)")
    axes[3].set_title("relative error by slot, test days")
    fig.savefig(path, dpi=80)


def road_map(
    path: Path,
    net: RoadNetwork,
    panels: list[tuple[str, np.ndarray]],
    title: str,
) -> None:
    """Draw the road network on lon/lat axes once per panel (its label, edge seconds [edge]),
    each segment coloured by its time over its free-flow time (1: the speed limit; NaN grey)."""
    free = net.free_time
    segments = [
        np.column_stack([net.shape_lon[a:b], net.shape_lat[a:b]])
        for a, b in itertools.pairwise(net.offset)
    ]
    fig = Figure(figsize=(6.5 * len(panels), 6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels), sharex=True, sharey=True))
    norm = Normalize(vmin=1.0, vmax=CONGESTION_TOP)
    cmap = colormaps[CONGESTION_CMAP].with_extremes(bad="lightgrey")  # no data: grey
    lines = None
    for ax, (label, seconds) in zip(axes, panels, strict=True):
        ratio = np.asarray(seconds, dtype=np.float64) / free
        lines = LineCollection(segments, cmap=cmap, norm=norm, linewidths=1.6)
        lines.set_array(np.ma.masked_invalid(ratio))
        ax.add_collection(lines)
        ax.autoscale_view()
        ax.set_aspect(1 / np.cos(np.radians(float(np.mean(net.node_lat)))))
        ax.xaxis.set_major_locator(MaxNLocator(4))  # long lon labels would run together
        ax.ticklabel_format(useOffset=False)  # degrees as they are, not offsets from -122.4
        ax.set_xlabel("longitude")
        ax.set_ylabel("latitude")
        ax.set_title(label)
    assert lines is not None
    fig.colorbar(lines, ax=list(axes), label="traverse time / free-flow time", shrink=0.8)
    fig.suptitle(title)
    fig.savefig(path, dpi=90)
