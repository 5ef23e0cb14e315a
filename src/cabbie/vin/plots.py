"""Figure like the paper's Fig. 5: reward map and learned value map, with a planned route."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from cabbie.vin.route import plan_routes
from cabbie.vin.train import Triads, _inputs


def fig5(
    path: Path,
    model: nn.Module,
    t: Triads,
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = t.r_cur.shape[-1]
    cur, pred = _inputs(t, np.array([day]), np.array([slot]), np.array([dest]))
    model.eval()
    with torch.no_grad():
        q = model(cur, pred, t.allowed)[0].numpy()
    value = np.where(np.isfinite(q), q, np.nan)
    with np.errstate(all="ignore"):
        v = np.nanmax(np.where(np.isfinite(value), value, -np.inf), axis=0)
    v = np.where(np.isfinite(v), v, np.nan)
    reward = t.r_cur[day, slot].numpy().mean(axis=0)
    route = plan_routes(
        model,
        t,
        ttm,
        np.array([day]),
        np.array([t0]),
        np.array([origin]),
        np.array([dest]),
        slot_s=slot_s,
        first_slot_s=first_slot_s,
        typical=typical,
    )
    rr, cc = np.divmod(np.array(route.nodes[0]), cols)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), constrained_layout=True)
    for ax, img, title in (
        (axes[0], reward, "current reward map (mean of 8 moves, last slot)"),
        (axes[1], v, "learned value map (max over actions of Q)"),
    ):
        im = ax.imshow(img, cmap="viridis")
        ax.plot(cc, rr, "w-", lw=2)
        ax.plot(cc[0], rr[0], "wo", ms=8)
        ax.plot(dest % cols, dest // cols, "r*", ms=14)
        ax.set_title(title)
        fig.colorbar(im, ax=ax, shrink=0.8)
    ok = "reached" if route.success[0] else "not reached"
    fig.suptitle(f"planned route ({ok}, {len(route.nodes[0]) - 1} moves), destination *")
    fig.savefig(path, dpi=80)
    plt.close(fig)
