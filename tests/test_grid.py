from __future__ import annotations

import numpy as np
import pytest

from cabbie.grid import DIRECTION_OFFSETS, Grid, GridError, direction_of, parse_size


def test_preset_and_convention_north_is_row_zero() -> None:
    g = Grid.from_spec("beijing-4th-ring", "20x20")
    assert (g.min_lon, g.min_lat, g.max_lon, g.max_lat) == (116.27, 39.83, 116.49, 39.99)
    r, c = g.cell_of([116.2701, 116.4899, 116.4899], [39.9899, 39.9899, 39.8301])
    assert r.tolist() == [0, 0, 19] and c.tolist() == [0, 19, 19]


def test_max_edges_belong_to_last_cell() -> None:
    g = Grid(0.0, 0.0, 1.0, 1.0, rows=4, cols=4)
    r, c = g.cell_of([1.0, 0.0], [0.0, 1.0])
    assert (r.tolist(), c.tolist()) == ([3, 0], [3, 0])


def test_direction_order_and_lookup() -> None:
    assert DIRECTION_OFFSETS.tolist() == [
        [-1, 0],
        [-1, 1],
        [0, 1],
        [1, 1],
        [1, 0],
        [1, -1],
        [0, -1],
        [-1, -1],
    ]
    assert direction_of(DIRECTION_OFFSETS[:, 0], DIRECTION_OFFSETS[:, 1]).tolist() == list(range(8))
    assert int(direction_of(0, 0)) == -1


def test_valid_moves_masks_the_edges() -> None:
    g = Grid(0.0, 0.0, 1.0, 1.0, rows=3, cols=4)
    v = g.valid_moves()
    assert v.shape == (8, 3, 4)
    assert not v[0, 0].any() and v[0, 1:].all()  # N impossible from the top row
    assert not v[2, :, 3].any()  # E impossible from the last column
    assert v[:, 1, 1].all()


def test_bad_specs_name_the_value() -> None:
    with pytest.raises(GridError, match="nowhere"):
        Grid.from_spec("nowhere")
    with pytest.raises(GridError, match="20by20"):
        parse_size("20by20")
    with pytest.raises(GridError, match="latitudes"):
        Grid(0.0, 1.0, 1.0, 0.5)


def test_cell_center_round_trip() -> None:
    g = Grid.from_spec("beijing-4th-ring", "32x16")
    rows, cols = np.meshgrid(np.arange(32), np.arange(16), indexing="ij")
    lon, lat = g.cell_center(rows.ravel(), cols.ravel())
    r, c = g.cell_of(lon, lat)
    assert (r == rows.ravel()).all() and (c == cols.ravel()).all()
    h, w = g.cell_size_m
    assert 400 < h < 700 and 1000 < w < 1300
