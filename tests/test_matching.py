from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cabbie.ingest.matching import cell_visits, moves_from_visits


def _visits(points: list[tuple[float, float, float]], trip: list[int] | None = None):  # type: ignore[no-untyped-def]
    t, y, x = (np.array(v, dtype=float) for v in zip(*points, strict=True))
    tr = np.array(trip if trip is not None else [0] * len(points), dtype=np.int64)
    return cell_visits(tr, t, y, x)


def test_straight_east_crossing_times_by_distance() -> None:
    # From the middle of cell (0, 0) to the middle of (0, 3) in 30 s: crossings at x = 1, 2, 3.
    v = _visits([(0.0, 0.5, 0.5), (30.0, 0.5, 3.5)])
    assert v.row.tolist() == [0, 0, 0, 0]
    assert v.col.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(v.t_enter, [0.0, 5.0, 15.0, 25.0])
    m = moves_from_visits(v)
    assert m.direction.tolist() == [2, 2, 2]  # E
    assert np.isnan(m.traverse_s[0])  # origin cell: entered before the trip began
    np.testing.assert_allclose(m.traverse_s[1:], [10.0, 10.0])
    assert m.step.tolist() == [0, 1, 2]


def test_diagonal_skip_is_rasterised_8_connected() -> None:
    # (0.5, 0.5) -> (3.5, 3.5): a pure diagonal, 3 SE moves.
    v = _visits([(0.0, 0.5, 0.5), (60.0, 3.5, 3.5)])
    assert list(zip(v.row.tolist(), v.col.tolist(), strict=True)) == [
        (0, 0),
        (1, 1),
        (2, 2),
        (3, 3),
    ]
    assert moves_from_visits(v).direction.tolist() == [3, 3, 3]


def test_north_moves_and_minor_axis() -> None:
    # Row decreases (north) by 4 while col increases by 2.
    v = _visits([(0.0, 4.5, 0.5), (40.0, 0.5, 2.5)])
    assert v.row.tolist() == [4, 3, 2, 1, 0]
    assert v.col.tolist()[0] == 0 and v.col.tolist()[-1] == 2
    np.testing.assert_allclose(v.t_enter[1:], [5.0, 15.0, 25.0, 35.0])


def test_fixes_inside_one_cell_make_no_move_and_trips_stay_apart() -> None:
    v = _visits(
        [(0, 0.2, 0.2), (10, 0.8, 0.8), (20, 0.5, 1.5), (0, 5.5, 5.5), (9, 5.5, 6.5)],
        trip=[0, 0, 0, 1, 1],
    )
    assert v.trip.tolist() == [0, 0, 1, 1]
    m = moves_from_visits(v)
    assert m.trip.tolist() == [0, 1]  # no move across the two trips
    assert m.step.tolist() == [0, 0]


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0, 19.999), st.floats(0, 19.999)), min_size=2, max_size=30),
    st.lists(st.floats(0.5, 300), min_size=30, max_size=30),
)
def test_visits_are_neighbours_in_time_order(
    pts: list[tuple[float, float]], dts: list[float]
) -> None:
    t = np.cumsum(dts[: len(pts)])
    y = np.array([p[0] for p in pts])
    x = np.array([p[1] for p in pts])
    v = cell_visits(np.zeros(len(pts), dtype=np.int64), t, y, x)
    dr, dc = np.diff(v.row), np.diff(v.col)
    assert (np.maximum(np.abs(dr), np.abs(dc)) == 1).all()  # every step is to a neighbour
    assert (np.diff(v.t_enter) >= 0).all()
    # Every fix's cell is visited, in order, and the path ends in the last fix's cell.
    assert (v.row[-1], v.col[-1]) == (int(y[-1]), int(x[-1]))
    m = moves_from_visits(v)
    assert len(m) == len(v) - 1 and (m.direction >= 0).all()
    assert (m.traverse_s[1:] >= 0).all()
