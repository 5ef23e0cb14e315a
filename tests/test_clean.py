from __future__ import annotations

from datetime import datetime, timedelta

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cabbie.grid import haversine_m, local_metres
from cabbie.ingest.batch import hourly_window_codes, window_codes
from cabbie.ingest.clean import (
    duplicate_masks,
    fast_after_removal,
    fast_segments,
    speed_spikes,
    spike_rounds,
    window_masks,
)
from cabbie.ingest.config import ConfigError, IngestConfig, parse_duration, parse_hours
from cabbie.ingest.readers import Source
from cabbie.ingest.trips import segment_trips
from cabbie.timezone import local_to_utc, utc_offsets

DEG_PER_KM = 1 / 111.32  # latitude degrees per km


def _track(lat_km: list[float], dt: float = 30.0, vid: list[int] | None = None):  # type: ignore[no-untyped-def]
    n = len(lat_km)
    t = np.arange(n) * dt
    lat = 39.9 + np.array(lat_km) * DEG_PER_KM
    lon = np.full(n, 116.4)
    v = np.array(vid if vid is not None else [0] * n, dtype=np.int64)
    x, y = local_metres(lon, lat, lat0=39.9)
    return v, t.astype(float), x, y


def test_single_spike_is_rejected_not_its_neighbours() -> None:
    v, t, lon, lat = _track([0, 0.2, 5.0, 0.6, 0.8])  # 5 km away and back in 30 s
    assert speed_spikes(v, t, lon, lat, 150).tolist() == [False, False, True, False, False]


def test_two_garbage_fixes_in_a_row_are_both_rejected() -> None:
    v, t, lon, lat = _track([0, 0.2, 5.0, 5.1, 0.8, 1.0])
    assert speed_spikes(v, t, lon, lat, 150).tolist() == [False, False, True, True, False, False]


def test_garbage_first_fix_is_rejected() -> None:
    v, t, lon, lat = _track([9.0, 0.2, 0.4, 0.6])
    assert speed_spikes(v, t, lon, lat, 150).tolist() == [True, False, False, False]


def test_jump_between_two_plausible_runs_is_not_a_spike_but_splits_the_trip() -> None:
    v, t, lon, lat = _track([0, 0.2, 0.4, 9.0, 9.2, 9.4])
    assert not speed_spikes(v, t, lon, lat, 150).any()
    trips = segment_trips(v, t, lon, lat, IngestConfig())
    assert trips.tolist() == [0, 0, 0, 1, 1, 1]


def test_speed_is_never_compared_across_vehicles() -> None:
    v, t, lon, lat = _track([0, 0.2, 9.0, 9.2], vid=[0, 0, 1, 1])
    t = np.array([0, 30, 30.5, 60], dtype=float)
    assert not speed_spikes(v, t, lon, lat, 150).any()


def test_duplicates_and_time_conflicts() -> None:
    v = np.array([0, 0, 0, 0, 1], dtype=np.int64)
    t = np.array([0, 0, 0, 10, 10], dtype=float)
    lon = np.array([1.0, 1.0, 2.0, 1.0, 1.0])
    lat = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    dup, conflict = duplicate_masks(v, t, lon, lat)
    assert dup.tolist() == [False, True, False, False, False]
    assert conflict.tolist() == [False, False, True, False, False]


def _window_by_calendar(local: np.ndarray, cfg: IngestConfig) -> list[str]:
    """The window from Python's calendar, row by row: the definition window_masks must match."""
    out = []
    lo, hi = cfg.hours
    holidays = set(cfg.holidays)
    for s in local.tolist():
        when = datetime(1970, 1, 1) + timedelta(seconds=s)
        if cfg.weekdays_only and when.weekday() >= 5:
            out.append("not_weekday")
        elif cfg.weekdays_only and when.date().isoformat() in holidays:
            out.append("holiday")
        elif not lo * 3600 <= when.hour * 3600 + when.minute * 60 + when.second < hi * 3600:
            out.append("outside_hours")
        else:
            out.append("inside")
    return out


@settings(max_examples=60, deadline=None)
@given(
    seconds=st.lists(
        st.integers(-5 * 86400 * 365, 60 * 86400 * 365).map(float),
        min_size=1,
        max_size=40,
    ),
    hours=st.tuples(st.integers(0, 23), st.integers(1, 24)).filter(lambda h: h[0] < h[1]),
    weekdays_only=st.booleans(),
    holiday_offsets=st.lists(st.integers(0, 30), max_size=3),
)
def test_window_masks_match_the_calendar(
    seconds: list[float],
    hours: tuple[int, int],
    weekdays_only: bool,
    holiday_offsets: list[int],
) -> None:
    base = (datetime(1970, 1, 1) + timedelta(seconds=seconds[0])).date()
    holidays = tuple(sorted({(base + timedelta(days=k)).isoformat() for k in holiday_offsets}))
    holidays = holidays if weekdays_only else ()  # --all-days takes no holidays
    cfg = IngestConfig(hours=hours, weekdays_only=weekdays_only, holidays=holidays)
    local = np.array(seconds)
    masks = window_masks(local, cfg)
    got = [
        next(
            (
                n
                for n, m in zip(("not_weekday", "holiday", "outside_hours"), masks, strict=True)
                if m[i]
            ),
            "inside",
        )
        for i in range(len(local))
    ]
    assert got == _window_by_calendar(local, cfg)


@settings(deadline=None, max_examples=60)
@given(
    seconds=st.lists(
        st.floats(1.1e9, 1.3e9, allow_nan=False),  # 2004-2011: DST changes every year
        min_size=1,
        max_size=60,
    ),
    tz=st.sampled_from(["America/Los_Angeles", "Asia/Shanghai", "UTC", "Europe/Berlin"]),
    hours=st.tuples(st.integers(0, 23), st.integers(1, 24)).filter(lambda h: h[0] < h[1]),
    weekdays_only=st.booleans(),
    time_is_local=st.booleans(),
)
def test_the_hourly_window_table_gives_every_row_its_own_code(
    seconds: list[float], tz: str, hours: tuple[int, int], weekdays_only: bool, time_is_local: bool
) -> None:
    """The per-hour table (the fast path) equals the window of each row's own local time."""
    cfg = IngestConfig(hours=hours, weekdays_only=weekdays_only, tz=tz)
    t = np.array(seconds)
    src = Source("csv", [], time_is_local=time_is_local)
    local = t if time_is_local else t + utc_offsets(t, tz)
    got = hourly_window_codes(t, src, cfg)
    assert got is not None
    np.testing.assert_array_equal(got, window_codes(local, cfg))


def test_the_hourly_window_table_declines_what_it_cannot_do_exactly() -> None:
    t = np.array([1.2e9, 1.2e9 + 5000])
    src = Source("csv", [])
    assert hourly_window_codes(t, src, IngestConfig(tz="Asia/Kolkata")) is None  # +5:30
    assert hourly_window_codes(t, src, IngestConfig(hours=(8.5, 20.0), slot_s=1800)) is None
    assert hourly_window_codes(np.array([0.0, 4e8]), src, IngestConfig()) is None  # 12 years


def test_window_weekday_and_hours_in_local_time() -> None:
    cfg = IngestConfig(tz="Asia/Shanghai", hours=(8, 20))
    # 2008-02-01 was a Friday, 2008-02-02 a Saturday (local).
    local = (
        np.array(
            [
                np.datetime64("2008-02-01T08:00:00"),
                np.datetime64("2008-02-01T07:59:59"),
                np.datetime64("2008-02-01T20:00:00"),
                np.datetime64("2008-02-02T12:00:00"),
            ]
        )
        .astype("datetime64[s]")
        .astype(np.int64)
        .astype(float)
    )
    not_weekday, holiday, outside = window_masks(local, cfg)
    assert not_weekday.tolist() == [False, False, False, True]
    assert not holiday.any()
    assert outside.tolist() == [False, True, True, False]
    _, _, outside_all = window_masks(local, IngestConfig(weekdays_only=False, hours=(0, 24)))
    assert not outside_all.any()
    # A holiday drops the whole Friday, before the hours apply; the weekend stays "not_weekday".
    on_holiday = IngestConfig(tz="Asia/Shanghai", hours=(8, 20), holidays=("2008-02-01",))
    not_weekday, holiday, outside = window_masks(local, on_holiday)
    assert holiday.tolist() == [True, True, True, False]
    assert not_weekday.tolist() == [False, False, False, True]
    assert not outside.any()


@pytest.mark.parametrize(
    ("holidays", "all_days", "message"),
    [
        (("2008-13-01",), False, "not a calendar date"),
        (("26/05/2008",), False, "expected a date"),
        (("2008-05-26",), True, "only weekday runs"),
    ],
)
def test_bad_holidays_are_refused_by_name(
    holidays: tuple[str, ...], all_days: bool, message: str
) -> None:
    with pytest.raises(ConfigError, match=f"--holidays.*{message}"):
        IngestConfig(holidays=holidays, weekdays_only=not all_days)


def test_time_zone_round_trip_with_dst() -> None:
    t = np.array([1_372_636_858.0, 1_356_998_400.0])  # Porto July (UTC+1) and January (UTC+0)
    assert utc_offsets(t, "Europe/Lisbon").tolist() == [3600, 0]
    local = t + utc_offsets(t, "Europe/Lisbon")
    np.testing.assert_allclose(local_to_utc(local, "Europe/Lisbon"), t)
    assert utc_offsets(t, "Asia/Shanghai").tolist() == [8 * 3600] * 2


def test_occupancy_defines_trips() -> None:
    v, t, lon, lat = _track([0, 0.3, 0.6, 0.9, 1.2, 1.5, 1.8])
    occ = np.array([False, True, True, False, True, True, True])
    trips = segment_trips(v, t, lon, lat, IngestConfig(), occupied=occ)
    assert trips.tolist() == [-1, 0, 0, -1, 1, 1, 1]
    both = segment_trips(v, t, lon, lat, IngestConfig(occupied_only=False), occupied=occ)
    assert both.tolist() == [0, 1, 1, 2, 3, 3, 3]


def test_gap_splits_and_trip_key_splits() -> None:
    v, t, lon, lat = _track([0, 0.3, 0.6, 0.9])
    t = np.array([0, 30, 400, 430], dtype=float)
    assert segment_trips(v, t, lon, lat, IngestConfig(gap_s=300)).tolist() == [0, 0, 1, 1]
    key = np.array([7, 7, 7, 8])
    t2 = np.arange(4) * 15.0
    assert segment_trips(v, t2, lon, lat, IngestConfig(), trip_key=key).tolist() == [0, 0, 0, 1]


def test_long_stay_splits_a_trip_and_its_fixes_leave_it() -> None:
    # Drive, then stand still for 10 minutes (fixes every 60 s), then drive on.
    km = [0, 0.5, 1.0] + [1.0] * 10 + [1.5, 2.0]
    v, t, lon, lat = _track(km, dt=60)
    trips = segment_trips(v, t, lon, lat, IngestConfig(stay_s=300, gap_s=300))
    assert trips[:3].tolist() == [0, 0, 0]
    assert (trips[3:12] == -1).all()
    assert trips[12:].tolist() == [1, 1, 1]
    # A short stop at a light does not split.
    short = [0, 0.5, 1.0, 1.0, 1.0, 1.5, 2.0]
    v, t, lon, lat = _track(short, dt=60)
    assert (segment_trips(v, t, lon, lat, IngestConfig(stay_s=300)) == 0).all()


def test_config_validation_names_values() -> None:
    with pytest.raises(ConfigError, match="21-20"):
        IngestConfig(hours=(21, 20))
    with pytest.raises(ConfigError, match="420s"):
        IngestConfig(slot_s=parse_duration("7min"))
    assert parse_hours("07:30-19:30") == (7.5, 19.5)
    assert parse_duration("1h") == 3600 and parse_duration("90s") == 90
    with pytest.raises(ConfigError, match="banana"):
        parse_hours("banana")


def test_local_metres_match_great_circle_distances() -> None:
    lon = np.array([116.30, 116.31, 116.45, 116.27, 116.49])
    lat = np.array([39.90, 39.91, 39.85, 39.83, 39.99])
    x, y = local_metres(lon, lat, lat0=39.91)
    for i, j in ((0, 1), (0, 2), (3, 4)):
        d = np.hypot(x[i] - x[j], y[i] - y[j])
        assert d == pytest.approx(float(haversine_m(lon[i], lat[i], lon[j], lat[j])), rel=5e-3)


def _reference_spikes(vid, t, x, y, vmax_kmh):  # type: ignore[no-untyped-def]
    """The rounds run on every row (no windows): what the windowed version must equal."""
    head = np.concatenate(([True], vid[1:] != vid[:-1]))
    tail = np.concatenate((vid[1:] != vid[:-1], [True]))
    return spike_rounds(vid, t, x, y, vmax_kmh / 3.6, head, tail)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 3), st.floats(0, 0.4), st.booleans(), st.floats(-20, 20)),
        min_size=2,
        max_size=120,
    )
)
def test_windowed_spikes_equal_the_full_rounds(rows: list[tuple[int, float, bool, float]]) -> None:
    vid = np.sort(np.array([r[0] for r in rows], dtype=np.int64))
    t = np.arange(len(rows)) * 30.0
    km = np.cumsum([r[1] for r in rows]) + np.array(
        [r[3] if r[2] and r[1] < 0.05 else 0 for r in rows]
    )
    _v, _, x, y = _track(list(km))
    got = speed_spikes(vid, t, x, y, 150)
    np.testing.assert_array_equal(got, _reference_spikes(vid, t, x, y, 150))


def test_fast_after_removal_equals_recomputing() -> None:
    rng = np.random.default_rng(0)
    n = 400
    vid = np.sort(rng.integers(0, 5, n))
    t = np.arange(n) * 20.0
    x, y = np.cumsum(rng.normal(0, 300, n)), np.cumsum(rng.normal(0, 300, n))
    fast = fast_segments(vid, t, x, y, 60)
    assert fast.any() and not fast.all()
    keep = np.sort(rng.choice(n, 250, replace=False))
    np.testing.assert_array_equal(
        fast_after_removal(fast, keep, vid, t, x, y, 60),
        fast_segments(vid[keep], t[keep], x[keep], y[keep], 60),
    )
