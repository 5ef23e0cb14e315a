"""The harness: the test cases, maps and demonstrations every router is scored on, and the
per-case results of one router. Built once per evaluation (:func:`build_harness`); the job, the
report and the figures read it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cabbie.evaluation.cases import Cases, load_cases
from cabbie.evaluation.scoring import Timed, route_times
from cabbie.maps import TrafficMaps
from cabbie.routing.fill import fill_blanks
from cabbie.routing.routers import Setting, States
from cabbie.run import Run, RunError
from cabbie.vin.demos import Demonstrations, load_vin_data
from cabbie.vin.train import trained_split

LABELS = {
    "lstm-vin": "LSTM-VIN",
    "simple-vin": "Simple-VIN",
    "dijkstra": "Dijkstra",
    "gp-vin": "GS-VIN",
    "ha-vin": "HA-VIN",
    "convlstm-vin": "ConvLSTM-VIN",
    "dijkstra-predicted": "Dijkstra (LSTM forecast)",
    "td-oracle": "TD oracle",
    "dijkstra-true-map": "Dijkstra (true departure map)",
    "driver": "Driver (recorded)",
}


def label(method: str) -> str:
    """Return the report's name of a method (the paper's where it has one)."""
    return LABELS.get(method, method)


@dataclass
class PerCase:
    """One router instance's per-case and per-demonstration results (NaN where not scored)."""

    ok: np.ndarray
    saved: np.ndarray
    td_saved: np.ndarray
    regret: np.ndarray
    td_seconds: np.ndarray
    fallback_moves: int
    moves: int
    hit1: np.ndarray | None = None
    hit2: np.ndarray | None = None


@dataclass
class Harness:
    """The shared test cases and maps every router is scored on."""

    maps: TrafficMaps
    cases: Cases
    demos: Demonstrations  # every demonstration of the run; ``test_demos`` are scored
    test_demos: np.ndarray
    gps: np.ndarray  # filled GPS maps of each slot: the eq. (14) map
    known: np.ndarray  # filled current maps (known at the start of a slot)
    score: np.ndarray  # the maps the oracle plans on: the truth (inf: blocked), else gps
    truth: np.ndarray | None  # the true maps (NaN: no true entry), where the run has them
    allowed: np.ndarray  # [8, R, C] the usable moves
    fit_days: np.ndarray
    split: str

    @property
    def cap(self) -> int:
        """Return the most moves a successful route may take (``Grid.step_cap``)."""
        return self.maps.grid.step_cap

    @property
    def has_truth(self) -> bool:
        return self.truth is not None

    def times(self, paths: list[np.ndarray], ok: np.ndarray, *, departure_map: bool) -> Timed:
        """Time the routes: on the departure slot's GPS map (eq. 14), or time-dependently on
        the maps of the slots they pass through (the truth, falling back to the GPS maps)."""
        c = self.cases
        on_truth = not departure_map and self.truth is not None
        return route_times(
            self.truth if on_truth and self.truth is not None else self.gps,
            paths,
            c.day,
            c.t0,
            slot_start=float(self.maps.slot_start[0]),
            slot_s=float(self.maps.slot_s),
            ok=ok,
            fixed_slot=c.slot if departure_map else None,
            backup=self.gps if on_truth else None,
        )

    def states(self) -> States:
        """Return the test demonstrations' states (what routers rank actions at)."""
        return States(*self.demos.states(self.test_demos))

    def setting(self, run: Run) -> Setting:
        """Return what the routers of RUN may know."""
        return Setting(
            run=run,
            grid=self.maps.grid,
            split=self.split,
            known=self.known,
            score=self.score,
            has_truth=self.has_truth,
            allowed=self.allowed,
            fit_days=self.fit_days,
            slot_start=float(self.maps.slot_start[0]),
            slot_s=float(self.maps.slot_s),
            recorded=self.cases.driver,
        )


def build_harness(run: Run, max_cases: int | None = None) -> Harness:
    """Return the harness of RUN: its test trips (at most ``max_cases``) under the split its
    trained VINs share, and the maps to plan and score them on."""
    split = trained_split(run)
    maps = TrafficMaps.load(run.ttm)
    rewards, demos, roles = load_vin_data(run, None, split=split)
    allowed = rewards.allowed.numpy()
    gps = fill_blanks(maps.ttm, rewards.fit_days, allowed)
    known = fill_blanks(rewards.known_s, rewards.fit_days, allowed)
    score, truth = gps, None
    if run.has_truth:
        truth = TrafficMaps.load(run.truth_ttm).on_days(maps.day).astype(np.float64)
        # The oracle plans on the truth alone: a cell the truth blocks is no shortcut for it
        # (GPS lines cut across blocked cells; their filled entries are optimistic).
        score = np.where(np.isfinite(truth), truth, np.inf)
    cases = load_cases(run, maps, roles.trip, max_cases=max_cases)
    if not len(cases):
        raise RunError(f"{run.root}: no test trips to evaluate on")
    return Harness(
        maps=maps,
        cases=cases,
        demos=demos,
        test_demos=demos.of_role("test"),
        gps=gps,
        known=known,
        score=score,
        truth=truth,
        allowed=allowed,
        fit_days=rewards.fit_days,
        split=split,
    )
