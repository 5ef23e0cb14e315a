from __future__ import annotations

from datetime import date, datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cabbie.db import connect
from cabbie.grid import Grid
from cabbie.ingest.config import IngestConfig
from cabbie.ingest.ttm import build_ttm, calendar_days
from cabbie.maps import TrafficMaps, slot_of
from cabbie.vin.rewards import RewardTransform

GRID = Grid(0.0, 0.0, 1.0, 1.0, rows=3, cols=3)
CFG = IngestConfig(hours=(8, 9))  # 3 slots of 20 min


def _moves(path: Path, rows: list[tuple[date, int, int, int, int, float | None]]) -> Path:
    day, slot, d, r, c, ts = zip(*rows, strict=True)
    pq.write_table(
        pa.table(
            {
                "trip_id": pa.array(range(len(rows)), pa.int64()),
                "t_enter": pa.array(
                    [datetime(2024, 1, 1)] * len(rows), pa.timestamp("ms", tz="UTC")
                ),
                "day": pa.array(day, pa.date32()),
                "slot": pa.array(slot, pa.int16()),
                "direction": pa.array(d, pa.int8()),
                "row": pa.array(r, pa.int16()),
                "col": pa.array(c, pa.int16()),
                "traverse_s": pa.array(ts, pa.float64()),
            }
        ),
        path,
    )
    return path


MON, TUE, SAT, MON2 = date(2024, 3, 4), date(2024, 3, 5), date(2024, 3, 9), date(2024, 3, 11)


@pytest.fixture
def moves(tmp_path: Path) -> Path:
    return _moves(
        tmp_path / "moves.parquet",
        [
            (MON, 0, 2, 1, 1, 10.0),
            (MON, 0, 2, 1, 1, 20.0),
            (MON, 0, 2, 1, 1, 30.0),
            (MON, 0, 2, 1, 1, 1000.0),
            (MON, 0, 2, 1, 1, None),  # an outlier; an unknown traverse
            (TUE, 2, 4, 0, 0, 50.0),
            (MON2, 1, 0, 2, 2, 7.0),
        ],
    )


def test_mean_median_trimmed_counts_and_days(moves: Path) -> None:
    con = connect()
    mean = build_ttm(con, moves, GRID, CFG)
    # Weekdays from the first to the last day with data; the weekend is not an axis entry.
    assert mean.day.tolist() == [
        MON,
        TUE,
        date(2024, 3, 6),
        date(2024, 3, 7),
        date(2024, 3, 8),
        MON2,
    ]
    assert mean.ttm.shape == (6, 3, 8, 3, 3)
    assert mean.count[0, 0, 2, 1, 1] == 4
    assert mean.ttm[0, 0, 2, 1, 1] == pytest.approx(265.0)
    assert mean.ttm[1, 2, 4, 0, 0] == 50.0 and mean.ttm[5, 1, 0, 2, 2] == 7.0
    assert np.isnan(mean.ttm[2]).all() and mean.count.sum() == 6
    median = build_ttm(con, moves, GRID, IngestConfig(hours=(8, 9), ttm_stat="median"))
    assert median.ttm[0, 0, 2, 1, 1] == pytest.approx(25.0)
    trimmed = build_ttm(con, moves, GRID, IngestConfig(hours=(8, 9), ttm_stat="trimmed", trim=0.25))
    assert trimmed.ttm[0, 0, 2, 1, 1] == pytest.approx(25.0)  # 20 and 30 survive the trim
    assert trimmed.count[0, 0, 2, 1, 1] == 4


def test_save_load_round_trip(moves: Path, tmp_path: Path) -> None:
    maps = build_ttm(connect(), moves, GRID, CFG)
    maps.save(tmp_path / "ttm.npz")
    back = TrafficMaps.load(tmp_path / "ttm.npz")
    np.testing.assert_array_equal(back.ttm, maps.ttm)
    assert back.grid == GRID and back.slot_s == 1200 and back.day.tolist() == maps.day.tolist()
    assert back.slot_start.tolist() == [28800, 30000, 31200]


def test_calendar_days_weekdays_only() -> None:
    fri = (np.datetime64("2024-03-08") - np.datetime64("1970-01-01")).astype(int)
    days = calendar_days(int(fri), int(fri) + 3, IngestConfig())
    assert days.tolist() == [date(2024, 3, 8), date(2024, 3, 11)]
    assert len(calendar_days(int(fri), int(fri) + 3, IngestConfig(weekdays_only=False))) == 4
    holiday = IngestConfig(holidays=("2024-03-11",))
    assert calendar_days(int(fri), int(fri) + 3, holiday).tolist() == [date(2024, 3, 8)]


def test_reward_transform_range_blanks_and_training_days_only() -> None:
    ttm = np.full((4, 1, 8, 3, 3), np.nan)
    ttm[0, 0, 2, 1, 1] = 10.0
    ttm[1, 0, 2, 1, 1] = 110.0
    ttm[3, 0, 2, 1, 1] = 9999.0  # a test day: must not move the fitted statistics
    rt = RewardTransform(blank=-5.0).fit(ttm, [True, True, False, False])
    assert (rt.min_, rt.max_) == (10.0, 110.0)
    r = rt.transform(ttm, GRID)
    assert r[0, 0, 2, 1, 1] == pytest.approx(0.0)  # the fastest move: the best reward
    assert r[1, 0, 2, 1, 1] == pytest.approx(-1.0)
    assert r[3, 0, 2, 1, 1] == pytest.approx(-1.0)  # slower than the training max: clipped
    assert r[0, 0, 0, 1, 1] == -5.0  # blank
    assert (r[:, :, 0, 0, :] == -5.0).all()  # off the map (north of the top row)
    ttm2 = ttm.copy()
    ttm2[3] = 1.0
    rt2 = RewardTransform().fit(ttm2, [True, True, False, False])
    assert (rt2.min_, rt2.max_) == (rt.min_, rt.max_)
    with pytest.raises(ValueError, match="no observed"):
        RewardTransform().fit(ttm, [False, False, True, False])


def test_day_positions(moves: Path) -> None:
    maps = build_ttm(connect(), moves, GRID, CFG)
    dates = pa.array([MON2, SAT, MON, date(2030, 1, 1)], pa.date32())
    assert maps.day_positions(dates).tolist() == [5, -1, 0, -1]


def test_slot_of_clips_and_reads_slot_0_for_a_time_that_is_not_finite() -> None:
    got = slot_of(
        np.array([0.0, 1199.0, 1200.0, -5.0, 1e9, np.nan, np.inf, -np.inf]),
        first_s=0.0,
        slot_s=1200,
        n_slots=3,
    )
    assert got.tolist() == [0, 0, 1, 0, 2, 0, 0, 0]


def test_edge_maps_are_filled_by_the_slot_then_the_edge_then_its_free_flow_time() -> None:
    from cabbie.maps import fill_edge_blanks

    nan = np.nan
    etm = np.array(
        [
            [[10.0, nan, nan], [12.0, 30.0, nan]],  # day 0: slots 0, 1 over 3 edges
            [[14.0, 20.0, nan], [nan, nan, nan]],  # day 1
        ]
    )
    free = np.array([5.0, 6.0, 7.0])
    out = fill_edge_blanks(etm, np.array([0, 1]), free)
    assert out[1, 1, 0] == 12.0  # the same slot's median over the fitting days
    assert out[0, 0, 1] == 20.0 and out[1, 1, 1] == 30.0
    assert (out[:, :, 2] == 7.0).all()  # never seen: its free-flow time (every edge drivable)
    assert out[0, 0, 0] == 10.0  # what was seen stays
    # only day 0 fits: day 1's entries are not history, but are kept where seen
    one = fill_edge_blanks(etm, np.array([0]), free)
    assert one[0, 0, 1] == 30.0 and one[1, 0, 1] == 20.0  # edge 1: its day-0 median
