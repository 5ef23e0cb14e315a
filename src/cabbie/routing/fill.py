"""Maps every router and every score sees: blank entries filled one way.

Blank entries (no GPS move observed in that slot) get, in order: the median of the same
(slot, direction, cell) over the fitting days; the median of that direction over all fitting
data (``VINConfig.typical_s`` where a direction has none at all). Moves out of or into a cell
no driver ever visited stay unusable (inf).
"""

from __future__ import annotations

import warnings

import numpy as np
import numpy.typing as npt

from cabbie.maps import direction_medians
from cabbie.vin.model import VINConfig


def fill_blanks(
    ttm: npt.NDArray[np.floating],
    fit_days: np.ndarray,
    allowed: np.ndarray,
    *,
    typical_s: float = VINConfig.typical_s,
) -> npt.NDArray[np.float64]:
    """Return ``ttm`` [day, slot, 8, R, C] with blank entries filled (see the module doc).

    ``allowed[8, R, C]``: the usable moves; all others become inf.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # entries never observed stay NaN
        hist = np.nanmedian(ttm[fit_days], axis=0)  # [slot, 8, R, C]
    typical = direction_medians(ttm[fit_days])  # [8]
    typical = np.nan_to_num(
        typical, nan=float(np.nanmedian(typical)) if np.isfinite(typical).any() else typical_s
    )
    out = np.where(np.isfinite(ttm), ttm, hist[None]).astype(np.float64)
    out = np.where(np.isfinite(out), out, typical[None, None, :, None, None])
    return np.where(allowed[None, None], out, np.inf)
