"""Routers: every method the harness scores, behind one interface.

A router gets the test cases and returns one node sequence per case; a route that does not end
at the case's destination (no path, or the step cap hit) is a failure. How long a route takes
is not the router's business: the scorer times every route on the same maps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import nn

from cabbie.evaluation.cases import Cases
from cabbie.routing.td import td_plan
from cabbie.vin.model import VINConfig
from cabbie.vin.route import plan_routes
from cabbie.vin.train import Triads, make_model


class Router(Protocol):
    """A routing method: ``name`` and ``plan(cases)`` -> one node sequence per case."""

    name: str

    def plan(self, cases: Cases) -> list[np.ndarray]: ...


def _exact(
    maps: np.ndarray, which: np.ndarray, cases: Cases, start_s: float, slot_s: float
) -> list[np.ndarray]:
    """Exact (sigma 0) time-dependent Dijkstra; on one-slot maps the static fastest route."""
    return td_plan(
        maps,
        which,
        start_s,
        int(slot_s),
        cases.origin,
        cases.t0,
        cases.dest,
        np.zeros(len(cases), dtype=np.int64),
        0.0,
    )


@dataclass
class StaticDijkstra:
    """Fastest route on one map per case, ``maps[day, slot]`` of the departure (no re-planning).

    ``maps``: the current maps (what is known when the trip departs) for ``dijkstra``, the
    forecast maps for ``dijkstra-predicted``.
    """

    name: str
    maps: np.ndarray  # [day, slot, 8, R, C], inf = no move

    def plan(self, cases: Cases) -> list[np.ndarray]:
        d, s = self.maps.shape[:2]
        flat = self.maps.reshape(d * s, 1, *self.maps.shape[2:])
        return _exact(flat, cases.day * s + cases.slot, cases, 0.0, 1e9)


@dataclass
class TimeDependentOracle:
    """Time-dependent fastest route on the maps the trip will meet (hindsight: the upper bound)."""

    name: str
    maps: np.ndarray  # [day, slot, 8, R, C]
    slot_start: float
    slot_s: float

    def plan(self, cases: Cases) -> list[np.ndarray]:
        return _exact(self.maps, cases.day, cases, self.slot_start, self.slot_s)


@dataclass
class RecordedDriver:
    """The experienced driver's own route, as recorded by GPS."""

    name: str = "driver"

    def plan(self, cases: Cases) -> list[np.ndarray]:
        return cases.driver


@dataclass
class VINRouter:
    """Routes read off a trained VIN step by step, re-planned every slot (planning.route)."""

    name: str
    model: nn.Module
    triads: Triads
    clock_maps: np.ndarray  # [day, slot, 8, R, C]: the known maps the router advances time on
    typical: np.ndarray  # [8]
    slot_start: float
    slot_s: float

    def plan(self, cases: Cases) -> list[np.ndarray]:
        r = plan_routes(
            self.model,
            self.triads,
            self.clock_maps,
            cases.day,
            cases.t0,
            cases.origin,
            cases.dest,
            slot_s=self.slot_s,
            first_slot_s=self.slot_start,
            typical=self.typical,
        )
        return [np.asarray(p, dtype=np.int64) for p in r.nodes]


def load_vin(model_dir: Path) -> tuple[nn.Module, dict[str, object]]:
    """Return the trained VIN of ``RUN/vin/<name>`` and its config.json."""
    import json

    cfg = json.loads((model_dir / "config.json").read_text())
    model = make_model(str(cfg["kind"]), VINConfig(**cfg["vin"]))
    model.load_state_dict(torch.load(model_dir / "model.pt", weights_only=True))
    model.eval()
    return model, cfg
