"""cabbie's routers in the closed loop: the run's trained routers fed the loop's own current map.

The routers are the evaluation's (``routing.routers.ROUTERS``: the same classes, factories and
trained models); only their *current map* changes. In the run it is the GPS map of the last
complete slot; in the loop it is what the loop's own simulation showed in the last slot:
:func:`loop_map`, the loop's measured edge travel times (:mod:`loop`) aggregated to the grid by
``truth.move_times`` (the one place that turns edge times into grid moves), times the run's
``gps_scale``. Why the scale: the routers learnt on GPS-matched traverse times, which are
shorter than the truth rule's (a taxi that clips a cell's corner spends little time in it); the
median ratio GPS / truth over the fitting days' moves puts the loop's map on their scale. The
loop's map is complete where the truth rule has a move, while the GPS maps the routers learnt
on are mostly blank (filled by ``maps.fill_blanks``): a shift we do not correct. The forecast
maps (a DoubleVIN's second input, made from previous days) stay as they are. The loop's map of
slot s also stands for the later slots of the day (the routers' clocks never look at the
scenario's future).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.known import Known, build_known
from cabbie.maps import TrafficMaps
from cabbie.routing.routers import ROUTERS, Queries, Router, Setting, scoring_maps
from cabbie.run import Run
from cabbie.simulate.sumo.loop import FloatArray, GridPlanner
from cabbie.simulate.sumo.roads import Network
from cabbie.simulate.sumo.truth import move_times
from cabbie.vin.train import discover_vins, trained_split

#: The factories the loop never drives: the recorded driver has no route for a new trip.
NOT_DRIVEN = ("driver",)


@dataclass(frozen=True)
class LoopContext:
    """What the routers of a run know, the run's maps (the routers' days and slots) and the
    factories' inputs."""

    setting: Setting
    maps: TrafficMaps
    gps_scale: float  # median GPS / truth of the fitting days' moves

    @property
    def known(self) -> Known:
        return self.setting.known


def loop_context(run: Run) -> LoopContext:
    """Return what RUN's routers know (ArtifactError if RUN has no maps or no truth)."""
    split = trained_split(run) if discover_vins(run) else "days"
    if split != "days":
        raise CabbieError(f"{run.root}: the loop needs models trained on the split of days")
    maps = TrafficMaps.load(run.ttm)
    known = build_known(run, split, maps=maps)
    truth = TrafficMaps.load(run.truth_ttm).on_days(maps.day)
    # The truth is handed over so that the routers that read it are built, and refused for
    # what they declare (``loop_routers``), not for their names.
    score, _ = scoring_maps(known.filled(maps.ttm), maps.ttm, truth.astype(np.float64))
    setting = Setting(run=run, known=known, score=score, has_truth=True, recorded=[])
    gps, tru = maps.ttm[known.fit_days], truth[known.fit_days]
    both = np.isfinite(gps) & np.isfinite(tru) & (tru > 0)
    scale = float(np.median(gps[both] / tru[both])) if both.any() else 1.0
    return LoopContext(setting, maps, scale)


def loop_routers(setting: Setting, names: list[str]) -> dict[str, Router]:
    """Return the run's routers of ``names`` by method (a factory's first router per method:
    one seed drives). A name is a factory of ``ROUTERS`` (all its methods) or one router's
    method or name (a trained model, ``ha-vin-td``, ``maxent-irl-s1``). CabbieError for a name
    the loop cannot drive, a router that reads the truth (``Router.uses_truth``: no driver has
    it) or one the run has not trained."""
    out: dict[str, Router] = {}
    drivable = [n for n in ROUTERS if n not in NOT_DRIVEN]
    models: dict[str, Router] = {}  # every router by name and method, made when asked for
    for name in names:
        if name in drivable:
            found = ROUTERS[name](setting)
        else:
            if not models:
                for r in (r for n in drivable for r in ROUTERS[n](setting)):
                    models.setdefault(r.name, r)
                    models.setdefault(r.method, r)
            if name not in models:
                known = ", ".join([*drivable, *sorted(set(models) - set(drivable))])
                raise CabbieError(f"--router {name}: the loop drives one of {known}")
            found = [models[name]]
        honest = [r for r in found if not r.uses_truth]
        if not honest:
            why = "reads the truth (hindsight)" if found else "has none trained"
            raise CabbieError(f"--router {name}: {setting.run.root} {why}")
        for r in honest:
            out.setdefault(r.method, r)
    return out


def loop_map(grid: Grid, net: Network, tt: FloatArray, scale: float) -> np.ndarray:
    """Return the loop's current map [8, R, C] (s, NaN: no move) of edge times tt[edge]."""
    return move_times(grid, net, tt[None])[0] * scale


def grid_planner(ctx: LoopContext, router: Router, day: int, net: Network) -> GridPlanner:
    """Return the loop's planner of ``router`` on day ``day`` (a position on the run's maps):
    each call hands the router what it knows with the loop map of the last slot's edge times
    as day ``day``'s current map from that slot on (``Known.with_current``)."""
    n_slots = ctx.known.current.shape[1]

    def plan(
        slot: int, tt: FloatArray, origin: np.ndarray, dest: np.ndarray, t0: np.ndarray
    ) -> list[np.ndarray]:
        current = loop_map(ctx.maps.grid, net, tt, ctx.gps_scale)
        slot = min(slot, n_slots - 1)  # the drain may run past the last slot
        known = ctx.known.with_current(day, slot, current)
        n = len(origin)
        q = Queries(
            origin=origin.astype(np.int64),
            dest=dest.astype(np.int64),
            day=np.full(n, day, dtype=np.int64),
            slot=np.full(n, slot, dtype=np.int64),
            t0=t0,
        )
        return router.plan(q, known)

    return plan
