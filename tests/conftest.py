"""Shared fixtures: where ../shared/data is, small helpers to build inputs."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    import numpy as np

    from cabbie.known import Known

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CABBIE_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture
def shared_data() -> Path:
    """The real data folder, or skip when this checkout has none (a user's fresh clone)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA} (set CABBIE_SHARED_DATA)")
    return SHARED_DATA


def make_known(
    current: np.ndarray,
    *,
    allowed: np.ndarray | None = None,
    slot_start: float = 0.0,
    slot_s: float = 100.0,
    split: str = "days",
) -> Known:
    """Return a ``Known`` whose current maps are ``current[day, slot, 8, R, C]`` (already
    filled: raw and filled alike), for router tests on hand-made maps."""
    import numpy as np

    from cabbie.graph import grid_graph
    from cabbie.grid import Grid
    from cabbie.known import Known

    days, slots, _, rows, cols = current.shape
    return Known(
        grid=Grid(116.0, 39.0, 117.0, 40.0, rows, cols),
        graph=grid_graph(rows, cols),
        split=split,
        day=np.arange(days).astype("datetime64[D]"),
        slot_start=slot_start + slot_s * np.arange(slots),
        slot_s=slot_s,
        tz="UTC",
        current_raw=current,
        current=current,
        allowed=np.ones(current.shape[2:], dtype=bool) if allowed is None else allowed,
        fit_days=np.arange(days),
    )
