"""Figure like the paper's Fig. 5: reward map and learned value map, with a planned route."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch
from torch import nn

from cabbie.maps import TrafficMaps
from cabbie.vin.rewards import RewardMaps, model_inputs
from cabbie.vin.route import plan_routes

#: The figure's file name inside RUN/vin/<name>/ (the evaluation report copies it).
FIG5 = "fig5.png"


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig5(
    path: Path,
    model: nn.Module,
    rewards: RewardMaps,
    ttm: np.ndarray,
    *,
    day: int,
    slot: int,
    origin: int,
    dest: int,
    t0: float,
    slot_s: float,
    first_slot_s: float,
    typical: np.ndarray,
) -> None:
    """Draw the current reward map, the learned value map for ``dest`` and the planned route."""
    plt = _plt()
    cur, pred = model_inputs(rewards, np.array([day]), np.array([slot]), np.array([dest]))
    model.eval()
    with torch.no_grad():
        q = model(cur, pred, rewards.allowed)[0].numpy()
    value = np.where(np.isfinite(q), q, np.nan)
    with np.errstate(all="ignore"):
        v = np.nanmax(np.where(np.isfinite(value), value, -np.inf), axis=0)
    v = np.where(np.isfinite(v), v, np.nan)
    reward = rewards.current[day, slot].numpy().mean(axis=0)
    route = plan_routes(
        model,
        rewards,
        ttm,
        np.array([day]),
        np.array([t0]),
        np.array([origin]),
        np.array([dest]),
        slot_s=slot_s,
        first_slot_s=first_slot_s,
        typical=typical,
    )
    rr, cc = rewards.grid.cell(route.nodes[0])
    dr, dc = rewards.grid.cell(dest)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), constrained_layout=True)
    for ax, img, title in (
        (axes[0], reward, "current reward map (mean of 8 moves, last slot)"),
        (axes[1], v, "learned value map (max over actions of Q)"),
    ):
        im = ax.imshow(img, cmap="viridis")
        ax.plot(cc, rr, "w-", lw=2)
        ax.plot(cc[0], rr[0], "wo", ms=8)
        ax.plot(dc, dr, "r*", ms=14)
        ax.set_title(title)
        fig.colorbar(im, ax=ax, shrink=0.8)
    ok = "reached" if route.success[0] else "not reached"
    fig.suptitle(f"planned route ({ok}, {len(route.nodes[0]) - 1} moves), destination *")
    fig.savefig(path, dpi=80)
    plt.close(fig)


def fig5_longest_trip(
    path: Path,
    model: nn.Module,
    rewards: RewardMaps,
    maps: TrafficMaps,
    trips: pa.Table,
    trip_role: np.ndarray,
    *,
    typical_s: float,
) -> bool:
    """Draw Fig. 5 for the test trip that visits the most cells; return False if there is none."""
    day = maps.day_positions(trips["day"])
    test = np.flatnonzero((day >= 0) & (trip_role == "test"))
    if not len(test):
        return False
    i = int(test[np.argmax(trips["n_cells"].to_numpy()[test])])
    slot = int(trips["slot"][i].as_py())

    def node(kind: str) -> int:
        r, c = trips[f"{kind}_row"][i].as_py(), trips[f"{kind}_col"][i].as_py()
        return int(maps.grid.node(r, c))

    fig5(
        path,
        model,
        rewards,
        maps.ttm,
        day=int(day[i]),
        slot=slot,
        origin=node("origin"),
        dest=node("dest"),
        t0=float(maps.slot_start[slot]),
        slot_s=maps.slot_s,
        first_slot_s=float(maps.slot_start[0]),
        typical=np.full(8, typical_s),
    )
    return True
