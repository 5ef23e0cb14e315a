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

import warnings
from dataclasses import dataclass, replace

import numpy as np
import torch

from cabbie.errors import CabbieError
from cabbie.grid import Grid
from cabbie.maps import TrafficMaps, fill_blanks
from cabbie.maxent.train import discover_maxent, load_model
from cabbie.routing.routers import (
    ROUTERS,
    MaxEntRouter,
    Queries,
    Router,
    Setting,
    StaticDijkstra,
    VINRouter,
)
from cabbie.run import Run
from cabbie.simulate.sumo.loop import FloatArray, GridPlanner
from cabbie.simulate.sumo.roads import Network
from cabbie.simulate.sumo.truth import move_times
from cabbie.vin.demos import load_vin_data
from cabbie.vin.model import COST_PLANNERS, VINConfig
from cabbie.vin.rewards import RewardMaps, RewardTransform, cost_inputs
from cabbie.vin.train import discover_vins, load_vin, trained_split
from cabbie.vin.values import BIG

#: The router factories that plan on a current map (or a forecast) and may drive in the loop;
#: the oracle, the true-map Dijkstra and the recorded driver need what no driver has.
LOOP_ROUTERS = ("vin", "maxent-irl", "dijkstra", "dijkstra-predicted")


@dataclass(frozen=True)
class LoopContext:
    """What the routers of a run know, and the run's maps (the routers' days and slots)."""

    setting: Setting
    maps: TrafficMaps
    known_s: np.ndarray  # [day, slot, 8, R, C] the run's current maps (s, NaN: blank)
    gps_scale: float  # median GPS / truth of the fitting days' moves


def loop_context(run: Run) -> LoopContext:
    """Return what RUN's routers know (ArtifactError if RUN has no maps or no truth)."""
    split = trained_split(run) if discover_vins(run) else "days"
    if split != "days":
        raise CabbieError(f"{run.root}: the loop needs models trained on the split of days")
    maps = TrafficMaps.load(run.ttm)
    rewards, _, _ = load_vin_data(run, None, split=split)
    allowed = rewards.allowed.numpy()
    known = fill_blanks(rewards.known_s, rewards.fit_days, allowed)
    setting = Setting(
        run=run,
        grid=maps.grid,
        split=split,
        known=known,
        score=known,
        has_truth=False,
        allowed=allowed,
        fit_days=rewards.fit_days,
        slot_start=float(maps.slot_start[0]),
        slot_s=float(maps.slot_s),
        recorded=[],
    )
    truth = TrafficMaps.load(run.truth_ttm).on_days(maps.day)
    gps, tru = maps.ttm[rewards.fit_days], truth[rewards.fit_days]
    both = np.isfinite(gps) & np.isfinite(tru) & (tru > 0)
    scale = float(np.median(gps[both] / tru[both])) if both.any() else 1.0
    return LoopContext(setting, maps, rewards.known_s, scale)


def loop_routers(ctx: LoopContext, names: list[str]) -> dict[str, Router]:
    """Return the run's routers of the factories ``names`` by router name (a factory's first
    router per method: one seed drives); CabbieError for a name the loop cannot drive or a
    router the run has not trained."""
    out: dict[str, Router] = {}
    for name in names:
        if name not in LOOP_ROUTERS:
            raise CabbieError(
                f"--router {name}: the loop drives one of {', '.join(LOOP_ROUTERS)}"
                + ("" if name not in ROUTERS else " (the others need hindsight or records)")
            )
        found = ROUTERS[name](ctx.setting)
        if not found:
            raise CabbieError(f"--router {name}: {ctx.setting.run.root} has none trained")
        for r in found:
            out.setdefault(r.method, r)
    return out


def loop_map(grid: Grid, net: Network, tt: FloatArray, scale: float) -> np.ndarray:
    """Return the loop's current map [8, R, C] (s, NaN: no move) of edge times tt[edge]."""
    return move_times(grid, net, tt[None])[0] * scale


def grid_planner(ctx: LoopContext, router: Router, day: int, net: Network) -> GridPlanner:
    """Return the loop's planner of ``router`` on day ``day`` (a position on the run's maps):
    each call plans on the loop map of the last slot's edge times."""
    live = _Live(ctx, router)

    def plan(
        slot: int, tt: FloatArray, origin: np.ndarray, dest: np.ndarray, t0: np.ndarray
    ) -> list[np.ndarray]:
        current = loop_map(ctx.maps.grid, net, tt, ctx.gps_scale)
        slot = min(slot, ctx.known_s.shape[1] - 1)  # the drain may run past the last slot
        r = live.with_current(day, slot, current)
        n = len(origin)
        q = Queries(
            origin=origin.astype(np.int64),
            dest=dest.astype(np.int64),
            day=np.full(n, day, dtype=np.int64),
            slot=np.full(n, slot, dtype=np.int64),
            t0=t0,
        )
        return r.plan(q)

    return plan


class _Live:
    """One router and what it needs to be remade on another current map."""

    def __init__(self, ctx: LoopContext, router: Router) -> None:
        self.ctx, self.router = ctx, router
        self.vin_cfg: VINConfig | None = None
        self.transform: RewardTransform | None = None
        self.maxent: torch.nn.Module | None = None
        s = ctx.setting
        if isinstance(router, VINRouter):
            dirs = {d.name: d for ds in discover_vins(s.run).values() for d in ds}
            _, cfg = load_vin(dirs[router.name])
            self.vin_cfg = VINConfig(**cfg["vin"])
            if self.vin_cfg.planner not in COST_PLANNERS:
                self.transform = RewardTransform(blank=self.vin_cfg.blank, upper_quantile=0.99)
                self.transform.fit(ctx.maps.ttm, s.fit_days)  # as ``vin.rewards.load_rewards``
        elif isinstance(router, MaxEntRouter):
            dirs = {d.name: d for d in discover_maxent(s.run)}
            self.maxent, _ = load_model(dirs[router.name])

    def with_current(self, day: int, slot: int, current: np.ndarray) -> Router:
        """Return the router planning on ``current`` [8, R, C] as day ``day``'s map from
        ``slot`` on."""
        s, r = self.ctx.setting, self.router
        known_s = self.ctx.known_s.copy()
        known_s[day, slot:] = current[None]
        filled = fill_blanks(known_s, s.fit_days, s.allowed)
        if isinstance(r, StaticDijkstra) and r.method == "dijkstra":
            return replace(r, maps=filled)
        if isinstance(r, VINRouter):
            return replace(r, rewards=self.rewards(r, known_s), clock_maps=filled)
        if isinstance(r, MaxEntRouter) and self.maxent is not None:
            costs = r.costs.copy()
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                c = self.maxent(
                    torch.from_numpy(filled[day].astype(np.float32)),
                    torch.from_numpy((~np.isfinite(known_s[day])).astype(np.float32)),
                )
            c_np = c.double().numpy()
            costs[day] = np.where(c_np < BIG / 2, c_np, np.inf)
            return replace(r, costs=costs)
        return r  # the forecast's Dijkstra: no current map

    def rewards(self, r: VINRouter, known_s: np.ndarray) -> RewardMaps:
        """Return the VIN's inputs with ``known_s`` as its current maps."""
        s, cfg = self.ctx.setting, self.vin_cfg
        assert cfg is not None
        if self.transform is not None:
            cur = torch.from_numpy(self.transform.transform(known_s, s.grid))
            return replace(r.rewards, current=cur, known_s=known_s)
        new = cost_inputs(known_s, None, self.ctx.maps, s.fit_days, r.rewards.allowed, cfg, None)
        return replace(r.rewards, current=new.current, observed=new.observed, known_s=known_s)
