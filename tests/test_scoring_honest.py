"""Honest scoring (issue 12): blocked moves fail a route, the no-truth rule, the distribution of
regret, the drivers' true paths. Small hand-made maps; no run needed."""

from __future__ import annotations

from itertools import pairwise
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pytest

from cabbie.evaluation.cases import Cases, cut_path, simulated_trip
from cabbie.evaluation.harness import Harness, PerCase
from cabbie.evaluation.job import summarize
from cabbie.evaluation.scoring import (
    CAUSES,
    regret_causes,
    regret_stats,
    revisits,
    route_causes,
    route_times,
)
from cabbie.grid import Grid, direction_of
from cabbie.maps import TrafficMaps, never_seen
from cabbie.routing.routers import scoring_maps
from conftest import make_known

R = C = 3
EAST, SOUTH = int(direction_of(0, 1)), int(direction_of(1, 0))
THROUGH = np.array([3, 4, 5])  # (1,0) -> (1,1) -> (1,2): leaves the middle cell going east
AROUND = np.array([3, 6, 7, 8, 5])  # (1,0) -> (2,0) -> (2,1) -> (2,2) -> (1,2)


def _gps(days: int = 1) -> np.ndarray:
    """Filled GPS maps: every move takes 10 s."""
    return np.full((days, 1, 8, R, C), 10.0)


def _harness(truth: np.ndarray | None, ttm: np.ndarray, paths: list[np.ndarray]) -> Harness:
    """A harness of one-slot maps and one case per path (what ``Harness.times`` reads)."""
    n, days = len(paths), ttm.shape[0]
    grid = Grid(116.0, 39.0, 116.1, 39.1, rows=R, cols=C)
    maps = TrafficMaps(
        ttm=ttm.astype(np.float32),
        count=np.isfinite(ttm).astype(np.int32),
        day=np.arange(days).astype("datetime64[D]"),
        slot_start=np.array([0], dtype=np.int64),
        grid=grid,
        slot_s=3600,
        tz="UTC",
        stat="mean",
    )
    zeros = np.zeros(n, dtype=np.int64)
    cases = Cases(
        trip_id=np.arange(n),
        vehicle=np.array(["1"] * n),
        start=zeros,
        day=zeros,
        slot=zeros,
        t0=np.zeros(n),
        origin=np.array([p[0] for p in paths]),
        dest=np.array([p[-1] for p in paths]),
        real_s=np.full(n, 100.0),
        driver=paths,
        peak=np.zeros(n, dtype=bool),
    )
    gps = _gps(days)
    score, blocked = scoring_maps(gps, ttm, truth)
    return Harness(
        maps=maps,
        cases=cases,
        demos=None,  # type: ignore[arg-type]  # times() never reads them
        test_demos=np.zeros(0, dtype=np.int64),
        gps=gps,
        known=make_known(gps),
        score=score,
        truth=truth,
        blocked=blocked,
    )


def test_a_route_through_a_blocked_cell_fails_and_is_flagged() -> None:
    truth = _gps()
    truth[:, :, EAST, 1, 1] = np.nan  # the truth has no move east out of the middle cell
    h = _harness(truth, _gps(), [THROUGH, AROUND])
    t = h.times(h.cases.driver, np.ones(2, dtype=bool), departure_map=False)
    assert t.blocked.tolist() == [True, False]
    assert np.isnan(t.seconds[0]) and t.seconds[1] == 40.0
    # Not timed on the GPS fallback: nothing fell back, the blocked move is no timed move.
    assert t.fallback_moves == 0 and t.moves == 1 + 4
    # The oracle's map has inf there, so it can never take the move.
    assert np.isinf(h.score[0, 0, EAST, 1, 1]) and np.isfinite(h.score[0, 0, SOUTH, 1, 1])
    # The eq. (14) departure-map metric is the paper's: it times the same route on GPS.
    t14 = h.times(h.cases.driver, np.ones(2, dtype=bool), departure_map=True)
    assert t14.seconds.tolist() == [20.0, 40.0] and not t14.blocked.any()


def test_a_day_the_truth_lacks_falls_back_to_gps_and_is_counted() -> None:
    truth = np.concatenate([_gps(), np.full((1, 1, 8, R, C), np.nan)])  # day 1: no truth
    t = route_times(
        truth,
        [THROUGH, THROUGH],
        np.array([0, 1]),
        np.zeros(2),
        slot_start=0.0,
        slot_s=3600.0,
        ok=np.ones(2, dtype=bool),
        backup=_gps(2),
        blocked=scoring_maps(_gps(2), _gps(2), truth)[1],
    )
    assert t.seconds.tolist() == [20.0, 20.0] and not t.blocked.any()
    assert t.fallback_moves == 2 and t.moves == 4


def test_without_truth_a_move_never_seen_in_gps_is_blocked() -> None:
    ttm = np.full((2, 1, 8, R, C), np.nan)
    for p in (THROUGH, AROUND):  # the moves some trace made, on one day or the other
        for a, b in pairwise(p.tolist()):
            (ra, ca), (rb, cb) = divmod(int(a), C), divmod(int(b), C)
            ttm[int(a) % 2, 0, direction_of(rb - ra, cb - ca), ra, ca] = 12.0
    unseen = np.array([3, 4, 7, 8, 5])  # (1,1) -> (2,1): south out of the middle, never seen
    assert never_seen(ttm)[SOUTH, 1, 1] and not never_seen(ttm)[EAST, 1, 1]
    h = _harness(None, ttm, [THROUGH, AROUND, unseen])
    assert h.blocked.shape == h.gps.shape and np.isinf(h.score[1, 0, SOUTH, 1, 1])
    t = h.times(h.cases.driver, np.ones(3, dtype=bool), departure_map=False)
    assert t.blocked.tolist() == [False, False, True]
    assert t.seconds[:2].tolist() == [20.0, 40.0] and np.isnan(t.seconds[2])
    assert t.fallback_moves == 0


def test_a_failed_route_is_never_flagged_blocked() -> None:
    truth = _gps()
    truth[:, :, EAST, 1, 1] = np.nan
    h = _harness(truth, _gps(), [THROUGH])
    t = h.times(h.cases.driver, np.zeros(1, dtype=bool), departure_map=False)
    assert not t.blocked[0] and np.isnan(t.seconds[0])


def test_regret_distribution_on_a_hand_made_array() -> None:
    regret = np.array([0.0] * 5 + [0.1] * 3 + [0.3, 1.0, np.nan])
    s = regret_stats(regret)
    assert s["regret"] == pytest.approx(0.16)  # (0.3 + 0.3 + 1.0) / 10 finite values
    assert s["regret_median"] == pytest.approx(0.05)
    assert s["regret_p90"] == pytest.approx(0.37)  # between 0.3 and 1.0 at rank 8.1
    assert s["regret_p99"] == pytest.approx(0.937)
    assert s["regret_over_25"] == pytest.approx(0.2)
    assert all(np.isnan(v) for v in regret_stats(np.array([np.nan])).values())
    assert revisits([np.array([0, 1, 2]), np.array([0, 1, 0, 3]), np.array([5])]).tolist() == [
        False,
        True,
        False,
    ]


def test_summarize_counts_blocked_routes_as_failures() -> None:
    n = 6
    peak = np.array([True, True, True, False, False, False])
    h = SimpleNamespace(
        cases=SimpleNamespace(peak=peak),
        maps=SimpleNamespace(peak_slots=lambda: np.array([True])),
        demos=SimpleNamespace(slot=np.zeros(0, dtype=np.int64)),
        test_demos=np.zeros(0, dtype=np.int64),
    )
    nan = np.nan
    r = PerCase(
        model="m",
        routes=[np.array([0, 1])] * n,
        ok=np.array([True, True, False, True, True, True]),
        blocked=np.array([True, False, False, False, False, False]),
        revisit=np.array([False, False, True, False, False, False]),
        saved=np.full(n, 0.1),
        td_saved=np.full(n, 0.0),
        regret=np.array([nan, 0.5, nan, 0.0, 0.1, 0.2]),
        td_seconds=np.array([nan, 60.0, nan, 40.0, 44.0, 48.0]),
        fallback_moves=0,
        moves=10,
    )
    s = summarize(h, r)  # type: ignore[arg-type]
    assert s["all"]["success"] == pytest.approx(4 / 6) and s["all"]["reached"] == pytest.approx(
        5 / 6
    )
    assert s["all"]["blocked"] == pytest.approx(1 / 6) and s["all"]["revisit"] == pytest.approx(
        1 / 6
    )
    assert s["peak"]["success"] == pytest.approx(1 / 3) and s["peak"]["regret"] == 0.5
    assert s["peak"]["regret_over_25"] == 1.0 and s["offpeak"]["regret_over_25"] == 0.0
    assert s["offpeak"]["regret_median"] == pytest.approx(0.1)
    assert s["all"]["regret"] == pytest.approx(0.2) and np.isnan(s["all"]["top1"])


def _cases(vehicle: list[str], start: list[int], origin: list[int], dest: list[int]) -> Cases:
    n = len(vehicle)
    z = np.zeros(n, dtype=np.int64)
    return Cases(
        trip_id=np.arange(n),
        vehicle=np.array(vehicle),
        start=np.array(start, dtype=np.int64),
        day=z,
        slot=z,
        t0=np.zeros(n),
        origin=np.array(origin),
        dest=np.array(dest),
        real_s=np.ones(n),
        driver=[np.zeros(0, dtype=np.int64)] * n,
        peak=np.zeros(n, dtype=bool),
    )


def test_a_gps_trip_finds_its_simulated_trip_and_true_path() -> None:
    ms = pa.timestamp("ms", tz="UTC")
    sim = pa.table(
        {
            "vehicle_id": pa.array([1, 2, 1], pa.int64()),
            "depart": pa.array([1000, 1500, 5000], ms),
            "arrive": pa.array([4000, 3000, 9000], ms),
        }
    )
    cases = _cases(["1", "1", "2", "1", "3"], [1000, 6000, 1600, 4500, 2000], [0] * 5, [0] * 5)
    # trip 0 departs with sim row 0; trip 1 starts inside row 2 (a split trip); trip 3 starts
    # after row 0 arrived and before row 2 departed; vehicle 3 was never simulated.
    assert simulated_trip(cases, sim).tolist() == [0, 2, 1, -1, -1]
    path = np.array([3, 4, 5, 8, 7, 4, 1])
    assert cut_path(path, 4, 7).tolist() == [4, 5, 8, 7]  # first visit of 4, next visit of 7
    assert cut_path(path, 3, 1).tolist() == path.tolist()
    assert cut_path(path, 0, 1).tolist() == [] and cut_path(path, 7, 3).tolist() == []


def test_regret_is_put_down_to_wandering_a_wrong_corridor_or_neither() -> None:
    cols = 10
    node = lambda r, c: r * cols + c  # noqa: E731
    oracle = [node(0, c) for c in range(8)]  # straight along row 0
    near = [node(0, 0), node(1, 1), node(1, 2), *(node(0, c) for c in range(3, 8))]
    corridor = [
        node(0, 0),
        node(1, 1),
        node(2, 2),
        node(3, 3),
        node(2, 4),
        node(1, 5),
        node(0, 6),
        node(0, 7),
    ]  # same length class, but 3 rows off the oracle's
    wander = [
        *oracle[:4],
        node(1, 4),
        node(2, 4),
        node(2, 3),
        node(1, 3),
        node(0, 4),
        *oracle[5:],
    ]  # a loop: 13 cells against 8
    causes = route_causes(
        [np.array(p) for p in (near, corridor, wander, oracle, [])],
        [np.array(oracle)] * 4 + [np.array([])],
        cols,
    )
    assert causes.tolist() == ["near", "corridor", "wander", "near", ""]
    regret = np.array([0.02, 0.30, 0.50, 0.0, np.nan])
    parts = regret_causes(regret, causes)
    assert parts["wander"] == pytest.approx(0.25) and parts["corridor"] == pytest.approx(0.25)
    assert parts["regret_wander"] == pytest.approx(0.50 / 4)
    assert parts["regret_corridor"] == pytest.approx(0.30 / 4)
    total = sum(parts[f"regret_{c}"] for c in CAUSES)
    assert total == pytest.approx(np.nanmean(regret))
