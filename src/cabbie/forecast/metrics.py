"""Forecast metrics over a whole test set, masked: blanks are never scored (nor treated as 0)."""

from __future__ import annotations

from typing import Any

import numpy as np

from cabbie.maps import peak_mask


def scores(pred: np.ndarray, real: np.ndarray) -> dict[str, float | int]:
    """Return the paper's relative error (eq. 13), its median, MSE, MAE, RMSE, entries scored.

    The mean relative error is the paper's metric; it is dominated by entries whose real time is
    tiny (a GPS trace clipping a cell's corner), so the median is reported beside it.

    Over every entry where both are finite and the real time is positive; pooled over the whole
    set, not averaged per batch or per slot.
    """
    ok = np.isfinite(pred) & np.isfinite(real) & (real > 0)
    n = int(ok.sum())
    if not n:
        return {
            "rel_error": float("nan"),
            "rel_error_median": float("nan"),
            "mse": float("nan"),
            "mae": float("nan"),
            "rmse": float("nan"),
            "n": 0,
        }
    p, r = pred[ok].astype(np.float64), real[ok].astype(np.float64)
    err = p - r
    rel = np.abs(err) / r
    return {
        "rel_error": float(np.mean(rel)),
        "rel_error_median": float(np.median(rel)),
        "mse": float(np.mean(err**2)),
        "mae": float(np.mean(np.abs(err))),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "n": n,
    }


def report(pred: np.ndarray, real: np.ndarray, slot_start: np.ndarray) -> dict[str, Any]:
    """Return scores overall, for peak and off-peak slots, and per slot of day.

    ``pred``, ``real``: [day, slot, dir, row, col] over the scored days.
    """
    peak = peak_mask(slot_start)
    return {
        "all": scores(pred, real),
        "peak": scores(pred[:, peak], real[:, peak]),
        "offpeak": scores(pred[:, ~peak], real[:, ~peak]),
        "by_slot": [scores(pred[:, s], real[:, s]) for s in range(pred.shape[1])],
    }
