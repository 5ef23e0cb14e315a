"""The grid over the city: bbox, rows x cols, lon/lat <-> cell, the 8 move directions.

Convention (docs/architecture.md): row 0 is the northern edge, rows grow southward, columns grow
eastward. Directions are, in this order, N, NE, E, SE, S, SW, W, NW.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cabbie.errors import CabbieError

DIRECTION_NAMES: tuple[str, ...] = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
#: (d_row, d_col) of each direction, in DIRECTION_NAMES order.
DIRECTION_OFFSETS: npt.NDArray[np.int8] = np.array(
    [(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)], dtype=np.int8
)
#: The same offsets as Python ints (no int8 overflow in index arithmetic).
DIRECTION_STEPS: tuple[tuple[int, int], ...] = tuple((int(r), int(c)) for r, c in DIRECTION_OFFSETS)
# Lookup from (d_row + 1, d_col + 1) to the direction index; -1 where the offset is no move.
_DIRECTION_OF = np.full((3, 3), -1, dtype=np.int8)
for _d, (_dr, _dc) in enumerate(DIRECTION_OFFSETS):
    _DIRECTION_OF[_dr + 1, _dc + 1] = _d

#: Named bounding boxes (min_lon, min_lat, max_lon, max_lat).
PRESETS: dict[str, tuple[float, float, float, float]] = {
    "beijing-4th-ring": (116.27, 39.83, 116.49, 39.99),
    "beijing-5th-ring": (116.20, 39.75, 116.55, 40.03),
    "porto": (-8.70, 41.10, -8.55, 41.20),
    # San Francisco, Ocean Beach to the Embarcadero and the county line to the Marina, chosen
    # from Cabspotting (docs/results.md): 88.5% of its fixes; SFO and the Peninsula lie south.
    "sf": (-122.52, 37.70, -122.38, 37.81),
}

_EARTH_RADIUS_M = 6_371_008.8


class GridError(CabbieError):
    """A grid specification that cannot be used (the message names the bad value)."""


@dataclass(frozen=True)
class Grid:
    """A regular lon/lat grid of ``rows`` x ``cols`` cells over a bounding box."""

    min_lon: float
    min_lat: float
    max_lon: float
    max_lat: float
    rows: int = 20
    cols: int = 20

    def __post_init__(self) -> None:
        if not (-180 <= self.min_lon < self.max_lon <= 180):
            raise GridError(
                f"bbox longitudes must satisfy -180 <= min < max <= 180, got "
                f"{self.min_lon}, {self.max_lon}"
            )
        if not (-90 <= self.min_lat < self.max_lat <= 90):
            raise GridError(
                f"bbox latitudes must satisfy -90 <= min < max <= 90, got "
                f"{self.min_lat}, {self.max_lat}"
            )
        if self.rows < 2 or self.cols < 2:
            raise GridError(f"grid must have at least 2x2 cells, got {self.rows}x{self.cols}")

    @classmethod
    def from_spec(cls, bbox: str, size: str = "20x20") -> Grid:
        """Build a grid from a preset name or ``minlon,minlat,maxlon,maxlat`` and ``ROWSxCOLS``."""
        rows, cols = parse_size(size)
        if bbox in PRESETS:
            return cls.from_bbox(PRESETS[bbox], rows=rows, cols=cols)
        parts = bbox.split(",")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(values) != 4:
            raise GridError(
                f"--bbox {bbox!r} is neither a preset ({', '.join(PRESETS)}) nor "
                "'minlon,minlat,maxlon,maxlat'"
            )
        return cls.from_bbox(values, rows=rows, cols=cols)

    @classmethod
    def from_bbox(cls, bbox: list[float] | tuple[float, ...], *, rows: int, cols: int) -> Grid:
        """Build a grid from (min_lon, min_lat, max_lon, max_lat)."""
        min_lon, min_lat, max_lon, max_lat = (float(v) for v in bbox)
        return cls(min_lon, min_lat, max_lon, max_lat, rows=rows, cols=cols)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Grid:
        """Rebuild a grid from :meth:`to_dict` output."""
        return cls(
            **{k: d[k] for k in ("min_lon", "min_lat", "max_lon", "max_lat", "rows", "cols")}
        )

    def to_dict(self) -> dict[str, Any]:
        """Return the grid as a JSON-friendly dict."""
        return asdict(self)

    @property
    def cell_size_m(self) -> tuple[float, float]:
        """Return the (height, width) of a cell in metres, at the bbox's mid latitude."""
        mid = np.radians((self.min_lat + self.max_lat) / 2)
        h = np.radians(self.max_lat - self.min_lat) * _EARTH_RADIUS_M / self.rows
        w = np.radians(self.max_lon - self.min_lon) * _EARTH_RADIUS_M * np.cos(mid) / self.cols
        return float(h), float(w)

    def contains(self, lon: npt.ArrayLike, lat: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Return a mask of the points inside the bbox (max edges included)."""
        lon, lat = np.asarray(lon), np.asarray(lat)
        return (
            (lon >= self.min_lon)
            & (lon <= self.max_lon)
            & (lat >= self.min_lat)
            & (lat <= self.max_lat)
        )

    def to_continuous(
        self, lon: npt.ArrayLike, lat: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Return fractional (row, col) coordinates: cell (r, c) spans [r, r+1) x [c, c+1)."""
        lon, lat = np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)
        y = (self.max_lat - lat) * (self.rows / (self.max_lat - self.min_lat))
        x = (lon - self.min_lon) * (self.cols / (self.max_lon - self.min_lon))
        # The max edges belong to the last cell, not to a cell outside the grid.
        np.clip(y, 0.0, np.nextafter(self.rows, 0), out=y)
        np.clip(x, 0.0, np.nextafter(self.cols, 0), out=x)
        return y, x

    def cell_of(
        self, lon: npt.ArrayLike, lat: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int32]]:
        """Return the (row, col) cell of each point (points must be inside the bbox)."""
        y, x = self.to_continuous(lon, lat)
        return y.astype(np.int32), x.astype(np.int32)

    def cell_center(self, row: npt.ArrayLike, col: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Return (lon, lat) of the centres of the given cells."""
        row, col = np.asarray(row, dtype=np.float64), np.asarray(col, dtype=np.float64)
        lon = self.min_lon + (col + 0.5) * (self.max_lon - self.min_lon) / self.cols
        lat = self.max_lat - (row + 0.5) * (self.max_lat - self.min_lat) / self.rows
        return lon, lat

    @property
    def n_cells(self) -> int:
        """Return the number of cells (graph nodes), ``rows * cols``."""
        return self.rows * self.cols

    @property
    def step_cap(self) -> int:
        """Return the most moves a planned route may take: 4 x the grid diameter in moves."""
        return 4 * max(self.rows, self.cols)

    def node(self, row: npt.ArrayLike, col: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Return the graph node of each cell, ``row * cols + col``."""
        return np.asarray(row, dtype=np.int64) * self.cols + np.asarray(col, dtype=np.int64)

    def cell(self, node: npt.ArrayLike) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Return (row, col) of each graph node (the inverse of :meth:`node`)."""
        return np.divmod(np.asarray(node, dtype=np.int64), self.cols)

    def valid_moves(self) -> npt.NDArray[np.bool_]:
        """Return mask[dir, row, col]: True where the move stays on the map."""
        r = np.arange(self.rows)[None, :, None] + DIRECTION_OFFSETS[:, 0, None, None]
        c = np.arange(self.cols)[None, None, :] + DIRECTION_OFFSETS[:, 1, None, None]
        return (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)


#: The most cells a grid may have (256 x 256): a day of 36 slots of its maps is ~75 MB already.
MAX_CELLS = 65_536


def parse_size(size: str) -> tuple[int, int]:
    """Parse ``ROWSxCOLS`` (or a single number for a square grid) into (rows, cols)."""
    parts = size.lower().split("x")
    try:
        nums = [int(p) for p in parts]
    except ValueError:
        nums = []
    if len(nums) == 1:
        nums = nums * 2
    if len(nums) != 2 or min(nums) < 2:
        raise GridError(f"--grid {size!r} must look like 20x20 (rows x cols, each >= 2)")
    if nums[0] * nums[1] > MAX_CELLS:
        raise GridError(
            f"--grid {size}: {nums[0] * nums[1]:,} cells; at most {MAX_CELLS:,} (the maps hold "
            "8 traverse times per cell, slot and day)"
        )
    return nums[0], nums[1]


def direction_of(d_row: npt.ArrayLike, d_col: npt.ArrayLike) -> npt.NDArray[np.int8]:
    """Return the direction index of each (d_row, d_col) step in {-1,0,1}^2; -1 for no move."""
    return _DIRECTION_OF[np.asarray(d_row) + 1, np.asarray(d_col) + 1]


def local_metres(
    lon: npt.ArrayLike, lat: npt.ArrayLike, *, lat0: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Return (x, y) in metres of an equirectangular projection around latitude ``lat0``.

    Distances between fixes of one city from these coordinates match great-circle distances to
    well under 1%, for a fraction of the cost of :func:`haversine_m`.
    """
    lon, lat = np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)
    k = np.pi / 180 * _EARTH_RADIUS_M
    return lon * (k * np.cos(np.radians(lat0))), lat * k


def haversine_m(
    lon1: npt.ArrayLike, lat1: npt.ArrayLike, lon2: npt.ArrayLike, lat2: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """Return great-circle distances in metres between paired points."""
    lon1, lat1, lon2, lat2 = (
        np.radians(np.asarray(a, dtype=np.float64)) for a in (lon1, lat1, lon2, lat2)
    )
    a = (
        np.sin((lat2 - lat1) / 2) ** 2
        + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    )
    return 2 * _EARTH_RADIUS_M * np.arcsin(np.sqrt(np.minimum(a, 1.0)))
