"""The drivable edges of a SUMO net and their geometry in lon/lat: what the truth, the demand
and the taxis need to know of the roads (pure data; :mod:`network` reads it through libsumo)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Network:
    """The drivable edges of a net and their geometry in lon/lat (pieces of <= 50 m,
    ``network.PIECE_M``)."""

    edges: tuple[str, ...]
    length: FloatArray  # m
    speed: FloatArray  # m/s, the edge's limit
    lanes: IntArray
    radius: FloatArray  # distance of the edge's midpoint from the net's centre, m
    end_lon: FloatArray  # where the edge ends (a fare dropped off there)
    end_lat: FloatArray
    piece_edge: IntArray  # edge index of each piece
    piece_lon: FloatArray  # midpoint of each piece
    piece_lat: FloatArray
    piece_east: FloatArray  # unit heading of each piece (east, north)
    piece_north: FloatArray
    piece_len: FloatArray  # m

    @property
    def free_time(self) -> FloatArray:
        """Return each edge's free-flow travel time (length / speed limit), s."""
        return self.length / self.speed
