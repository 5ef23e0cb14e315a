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

    ``pred``, ``real``: [day, slot, *entry] over the scored days (any map shape).
    """
    peak = peak_mask(slot_start)
    return {
        "all": scores(pred, real),
        "peak": scores(pred[:, peak], real[:, peak]),
        "offpeak": scores(pred[:, ~peak], real[:, ~peak]),
        "by_slot": [scores(pred[:, s], real[:, s]) for s in range(pred.shape[1])],
    }


def paired(
    pred: np.ndarray,
    base: np.ndarray,
    real: np.ndarray,
    slot_start: np.ndarray,
    *,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """Return the model against a baseline on the same entries, for all / peak / off-peak.

    ``pred``, ``base``, ``real``: [day, slot, *entry] over the scored days (any map shape).
    Scored where all three are finite and the real time is positive. Per period: ``mse_ratio``,
    the model's MSE over the baseline's; ``lo`` / ``hi``, its 95% bootstrap interval,
    resampling the (day, slot) maps (entries of one map are not independent); ``wins``, the
    share of maps where the model's MSE is the lower; ``maps`` scored.
    """
    ok = np.isfinite(pred) & np.isfinite(base) & np.isfinite(real) & (real > 0)
    r = np.where(ok, real, 0.0).astype(np.float64)
    entry = tuple(range(2, ok.ndim))  # a map's axes: (dir, row, col) or (edge,)

    def sse(x: np.ndarray) -> np.ndarray:
        return np.where(ok, (np.where(ok, x, 0.0) - r) ** 2, 0.0).sum(axis=entry)

    sm, sb, n = sse(pred), sse(base), ok.sum(axis=entry)
    peak = peak_mask(slot_start)
    rng = np.random.default_rng(seed)
    out = {}
    for period, cols in (("all", np.ones_like(peak)), ("peak", peak), ("offpeak", ~peak)):
        m, b, k = sm[:, cols].ravel(), sb[:, cols].ravel(), n[:, cols].ravel()
        m, b, k = m[k > 0], b[k > 0], k[k > 0]
        if not len(k) or not b.sum():
            out[period] = {
                "mse_ratio": float("nan"),
                "lo": float("nan"),
                "hi": float("nan"),
                "wins": float("nan"),
                "maps": 0,
            }
            continue
        idx = rng.integers(0, len(k), size=(n_boot, len(k)))
        boot = m[idx].sum(axis=1) / np.maximum(b[idx].sum(axis=1), 1e-12)
        out[period] = {
            "mse_ratio": float(m.sum() / b.sum()),
            "lo": float(np.quantile(boot, 0.025)),
            "hi": float(np.quantile(boot, 0.975)),
            "wins": float(np.mean(m < b)),
            "maps": len(k),
        }
    return out
