"""The harness: the test cases, maps and demonstrations every router is scored on, and the
per-case results of one router. Built once per evaluation (:func:`build_harness`); the job, the
report and the figures read it.

Which moves the time-dependent scoring blocks (``Harness.blocked``, the rule of
``evaluation.scoring``): with truth, a move whose true entry is not finite on a day the truth
covers (``score`` is inf there); without truth, a move never seen in the run's GPS maps on any
day or slot (``score`` is inf there too, so the oracle never takes one). With truth the primary
TD maps are the true ones and a move falls back to the filled GPS map only on a day the truth
does not cover; without truth the filled GPS maps are primary and nothing falls back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cabbie.evaluation.cases import Cases, load_cases, true_routes
from cabbie.evaluation.scoring import Timed, route_times
from cabbie.known import DEMO_COLUMNS, Known, Roles, build_known, run_roles
from cabbie.maps import TrafficMaps
from cabbie.routing.routers import (
    RecordedDriver,
    Router,
    Setting,
    States,
    scoring_maps,
    truth_maps,
)
from cabbie.run import Run, RunError, read_parquet
from cabbie.vin.demos import Demonstrations, demonstrations, load_demonstrations
from cabbie.vin.train import trained_split

#: The driver's true driven path (RUN/truth/paths.parquet), scored beside the recorded one.
DRIVER_TRUE = "driver-true"


@dataclass
class PerCase:
    """One router instance's per-case and per-demonstration results (NaN where not scored)."""

    model: str  # the router's name (a trained model's directory; else the method)
    routes: list[np.ndarray]  # its route of every case (node sequences)
    ok: np.ndarray  # the route reaches the destination within the step cap
    blocked: np.ndarray  # it reaches, but takes a move the scoring blocks
    revisit: np.ndarray  # it enters some cell twice
    saved: np.ndarray
    td_saved: np.ndarray
    regret: np.ndarray
    td_seconds: np.ndarray  # NaN where the route failed or was blocked
    fallback_moves: int
    moves: int
    hit1: np.ndarray | None = None
    hit2: np.ndarray | None = None
    #: Per case, why its regret arose ("wander", "corridor", "near": ``scoring.route_causes``).
    cause: np.ndarray | None = None
    uses_truth: bool = False  # the router reads the truth or the trips it is scored on

    @property
    def success(self) -> np.ndarray:
        """Return per case whether the route reaches the destination and takes no blocked move."""
        return self.ok & ~self.blocked


@dataclass
class Harness:
    """The shared test cases and maps every router is scored on."""

    maps: TrafficMaps
    cases: Cases
    demos: Demonstrations  # every demonstration of the run; ``test_demos`` are scored
    test_demos: np.ndarray
    gps: np.ndarray  # filled GPS maps of each slot: the eq. (14) map
    known: Known  # what the test trips may know at departure (handed to every router)
    score: np.ndarray  # the maps the oracle plans on: the truth, else gps (inf: blocked)
    truth: np.ndarray | None  # the true maps (NaN: no true entry), where the run has them
    blocked: np.ndarray  # [day, slot, 8, R, C] bool: the moves TD scoring blocks
    true_paths: list[np.ndarray] | None = None  # the drivers' true paths (empty: not mapped)

    @property
    def cap(self) -> int:
        """Return the most moves a successful route may take (``Grid.step_cap``)."""
        return self.maps.grid.step_cap

    @property
    def split(self) -> str:
        return self.known.split

    @property
    def has_truth(self) -> bool:
        return self.truth is not None

    @property
    def blocked_rule(self) -> str:
        """Return which moves TD scoring blocks: "truth" (no true entry) or "never-seen"."""
        return "truth" if self.has_truth else "never-seen"

    @property
    def true_unmapped(self) -> int | None:
        """Return how many test cases have no true path (None: the run has no true paths)."""
        if self.true_paths is None:
            return None
        return sum(len(p) == 0 for p in self.true_paths)

    def times(self, paths: list[np.ndarray], ok: np.ndarray, *, departure_map: bool) -> Timed:
        """Time the routes: on the departure slot's GPS map (eq. 14, nothing blocked), or
        time-dependently on the maps of the slots they pass through (the truth, else the GPS
        maps), a blocked move failing its route. Returns the ``Timed`` routes."""
        c = self.cases
        start, slot_s = float(self.maps.slot_start[0]), float(self.maps.slot_s)
        if departure_map:
            return route_times(
                self.gps,
                paths,
                c.day,
                c.t0,
                slot_start=start,
                slot_s=slot_s,
                ok=ok,
                fixed_slot=c.slot,
            )
        primary, backup = (self.gps, None) if self.truth is None else (self.truth, self.gps)
        return route_times(
            primary,
            paths,
            c.day,
            c.t0,
            slot_start=start,
            slot_s=slot_s,
            ok=ok,
            backup=backup,
            blocked=self.blocked,
        )

    def extra_routers(self) -> list[Router]:
        """Return the routers the harness itself knows: the drivers' true paths, if any."""
        if self.true_paths is None:
            return []
        return [RecordedDriver(self.true_paths, method=DRIVER_TRUE)]

    def states(self) -> States:
        """Return the test demonstrations' states (what routers rank actions at)."""
        return States(*self.demos.states(self.test_demos))

    def setting(self, run: Run) -> Setting:
        """Return what the routers of RUN are built from."""
        return Setting(
            run=run,
            known=self.known,
            score=self.score,
            has_truth=self.has_truth,
            recorded=self.cases.driver,
        )


def build_harness(
    run: Run, max_cases: int | None = None, *, cases_from: Run | None = None
) -> Harness:
    """Return the harness of RUN: its test trips (at most ``max_cases``) under the split its
    trained VINs share, and the maps to plan and score them on.

    ``cases_from``: take the test trips and demonstrations from this other run instead (fixes
    of other vehicles ingested with RUN's settings, see ``evaluation.external``).
    """
    split = trained_split(run)
    maps = TrafficMaps.load(run.ttm)
    known = build_known(run, split, maps=maps)
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    trip_role = run_roles(run, maps, trips, split).trip
    if cases_from is not None:
        demos, trip_role = external_demos(run, cases_from, split, maps)
    else:
        demos = load_demonstrations(run, maps, Roles(split, trip_role, known.fit_days))
    gps = known.filled(maps.ttm)
    truth = truth_maps(run, maps)
    score, blocked = scoring_maps(gps, maps.ttm, truth)
    cases = load_cases(cases_from or run, maps, trip_role, max_cases=max_cases)
    if not len(cases):
        raise RunError(f"{(cases_from or run).root}: no test trips to evaluate on")
    return Harness(
        maps=maps,
        cases=cases,
        demos=demos,
        test_demos=demos.of_role("test"),
        gps=gps,
        known=known,
        score=score,
        truth=truth,
        blocked=blocked,
        true_paths=true_routes(run, cases, maps.grid) if truth is not None else None,
    )


def external_demos(
    run: Run, ext: Run, split: str, maps: TrafficMaps
) -> tuple[Demonstrations, np.ndarray]:
    """Return (demonstrations, role per trip) of ``ext``'s trips under RUN's split.

    A trip is "test" when it is on one of RUN's test days (``split == "days"``), or on any day
    of RUN's maps (``split == "vehicles"``: every external vehicle is unseen); "none" otherwise.
    """
    trips = read_parquet(ext.trips, ["trip_id", "vehicle_id", "day"])
    if split == "vehicles":
        trip_role = np.where(maps.day_positions(trips["day"]) >= 0, "test", "none")
    else:
        trip_role = run_roles(run, maps, trips, "days").trip
    roles = Roles(split, trip_role, np.array([], dtype=np.int64))
    return demonstrations(read_parquet(ext.demos, DEMO_COLUMNS), trips, maps, roles), trip_role
