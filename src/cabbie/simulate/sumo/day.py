"""One simulated day through libsumo: background vehicles, taxi fares, incidents, GPS, edgeData.

The day runs from ``cfg.begin_s`` (a warm-up before the first slot) to ``cfg.end_s`` in SUMO's
mesoscopic model (``--mesosim --meso-junction-control``: queues per edge segment, junctions and
traffic lights modelled) or, with ``cfg.micro``, its microscopic one, stepping 1 s. Per step:
departed taxis are routed on what they know (:mod:`fleet`), arrived ones leave their last
fixes; every ``cfg.fix_interval_s`` the position of every taxi on the road is a fix; every
``cfg.replan_s`` the taxis' expectations are refreshed from what is on the roads and every taxi
re-routes. Incidents drop an edge's speed limit for their time. ``edgeData`` gives each edge's
mean travel time per slot.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path

import libsumo
import numpy as np
import numpy.typing as npt

from cabbie.progress import Progress
from cabbie.simulate.sumo.config import SumoConfig
from cabbie.simulate.sumo.demand import DayFactors, Trips
from cabbie.simulate.sumo.fleet import anticipate
from cabbie.simulate.sumo.roads import Network
from cabbie.simulate.sumo.truth import read_edge_data

FloatArray = npt.NDArray[np.float64]
#: Mesoscopic headways (s): SUMO's defaults x 1.6, so a lane carries about 2,000 vehicles an
#: hour (the defaults give 3,200, far above a city street's).
MESO_HEADWAYS = (
    *("--meso-tauff", "1.81", "--meso-taufj", "1.81"),
    *("--meso-taujf", "2.77", "--meso-taujj", "2.24"),
)
#: Slots ahead whose expected times a re-plan refreshes (today's deviation has faded after).
AHEAD = 6


@dataclass
class DayResult:
    """What a day left: fares (actual departure and arrival, NaN if none), the taxis' true
    positions (fare, time, lon, lat, occupied), edge times tt[slot, edge], counts."""

    depart: FloatArray
    arrive: FloatArray
    sample_fare: npt.NDArray[np.int64]
    sample_t: FloatArray
    sample_lon: FloatArray
    sample_lat: FloatArray
    sample_occupied: npt.NDArray[np.bool_]
    tt: FloatArray
    vehicle_seconds: float
    wall_s: float
    background: int
    teleports: int


def write_fares(path: Path, fares: Trips, net: Network) -> None:
    """Write the fares as SUMO trips of vehicle type ``taxi`` (ids ``f<index>``)."""
    with path.open("w") as f:
        # Only the taxis carry SUMO's vehroute device: their driven edges are the matching's truth.
        f.write(
            '<routes>\n  <vType id="taxi" vClass="taxi">\n'
            '    <param key="has.vehroute.device" value="true"/>\n  </vType>\n'
        )
        for i in range(len(fares)):
            f.write(
                f'  <trip id="f{i}" type="taxi" depart="{fares.depart[i]:.0f}" '
                f'from="{net.edges[fares.origin[i]]}" to="{net.edges[fares.dest[i]]}" '
                'departLane="best"/>\n'
            )
        f.write("</routes>\n")


def vehroute_file(folder: Path) -> Path:
    """Return where a day's taxi routes (SUMO's vehroute output) are written."""
    return folder / "taxi-routes.xml"


def write_edge_data(path: Path, out: Path, cfg: SumoConfig) -> None:
    """Write the additional file asking SUMO for per-slot edge travel times into ``out``."""
    path.write_text(
        f'<additional>\n  <edgeData id="slots" file="{out.resolve()}" period="{cfg.slot_s}" '
        f'begin="{cfg.hours[0] * 3600:.0f}" end="{cfg.end_s:.0f}" excludeEmpty="true"/>\n'
        "</additional>\n"
    )


def sumo_args(
    cfg: SumoConfig,
    net_file: Path,
    routes: list[Path],
    extra: Path,
    seed: int,
    vehroutes: Path | None = None,
) -> list[str]:
    """Return the sumo command line of a day; with ``vehroutes``, the taxis' driven routes (with
    each edge's exit time) go there."""
    args = [
        "sumo",
        "-n", str(net_file),
        "-r", ",".join(str(r) for r in routes),
        "-a", str(extra),
        "--begin", f"{cfg.begin_s:.0f}",
        "--end", f"{cfg.end_s:.0f}",
        "--seed", str(seed),
        "--no-step-log", "--no-warnings", "--ignore-route-errors", "--duration-log.disable",
        "--time-to-teleport", "300",
    ]  # fmt: skip
    if vehroutes is not None:
        args += ["--vehroute-output", str(vehroutes), "--vehroute-output.exit-times"]
        args += ["--device.vehroute.probability", "0"]
    if not cfg.micro:
        args += ["--mesosim", "--meso-junction-control", *MESO_HEADWAYS]
    return args


def simulate_day(
    cfg: SumoConfig,
    net_file: Path,
    net: Network,
    fares: Trips,
    factors: DayFactors,
    known: FloatArray,
    folder: Path,
    *,
    seed: int,
    background: int,
    progress: Progress | None = None,
) -> DayResult:
    """Run one day (see the module) with the background in ``folder/background.rou.xml``;
    ``known``: the taxis' tt[slot, edge] before the day. Return what it left."""
    t0 = time.perf_counter()
    fare_file, extra, edge_data = (
        folder / "fares.rou.xml",
        folder / "edgedata.add.xml",
        folder / "edgedata.xml",
    )
    vehroutes = vehroute_file(folder)
    write_fares(fare_file, fares, net)
    write_edge_data(extra, edge_data, cfg)
    routes = [folder / "background.rou.xml", fare_file]
    libsumo.start(sumo_args(cfg, net_file, routes, extra, seed, vehroutes))
    try:
        sim = _Day(cfg, net, fares, factors, known)
        sim.run(progress)
        result = sim.result()
    finally:
        libsumo.close()
    result.tt = read_edge_data(
        edge_data, net, begin_s=cfg.hours[0] * 3600, slot_s=cfg.slot_s, n_slots=cfg.n_slots
    )
    result.background = background
    result.wall_s = time.perf_counter() - t0
    return result


class _Day:
    """The state of a running day (one libsumo connection)."""

    def __init__(
        self, cfg: SumoConfig, net: Network, fares: Trips, factors: DayFactors, known: FloatArray
    ) -> None:
        self.cfg, self.net, self.fares, self.known = cfg, net, fares, known
        self.depart = np.full(len(fares), np.nan)
        self.arrive = np.full(len(fares), np.nan)
        self.active: set[str] = set()
        self.samples: list[tuple[int, float, float, float, bool]] = []
        self.vehicle_seconds = 0.0
        self.teleports = 0
        self.events = sorted(
            [(i.start, i.edge, cfg.incident_speed) for i in factors.incidents]
            + [(i.end, i.edge, -1.0) for i in factors.incidents]
        )
        self.speed = dict(zip(net.edges, net.speed, strict=True))

    def slot_at(self, t: float) -> int:
        """Return the slot of time ``t`` (clipped to the day's slots)."""
        s = int((t - self.cfg.hours[0] * 3600) // self.cfg.slot_s)
        return min(max(s, 0), self.cfg.n_slots - 1)

    def set_weights(self, now: int, expected: FloatArray) -> None:
        """Make ``expected[k]`` (slots now, now+1, ...) SUMO's global edge weights."""
        h0, slot = self.cfg.hours[0] * 3600, self.cfg.slot_s
        for k in range(expected.shape[0]):
            s = now + k
            begin = h0 + s * slot if s > 0 else 0.0
            end = h0 + (s + 1) * slot if s < self.cfg.n_slots - 1 else 86400.0 * 2
            for e, value in zip(self.net.edges, expected[k], strict=True):
                libsumo.edge.adaptTraveltime(e, float(value), begin, end)

    def replan(self, t: float) -> None:
        """Refresh the taxis' expectations from the roads now and re-route every taxi."""
        now = self.slot_at(t)
        seen = np.array([libsumo.edge.getTraveltime(e) for e in self.net.edges])
        busy = np.array([libsumo.edge.getLastStepVehicleNumber(e) > 0 for e in self.net.edges])
        known = self.known[now]
        # An edge SUMO times at 0 s (a connector of an OSM net) keeps its known time: ratio 1.
        ratio = np.divide(seen, known, out=np.ones_like(seen), where=busy & (known > 0))
        ahead = self.known[: min(now + AHEAD, self.cfg.n_slots)]
        self.set_weights(now, anticipate(ahead, now, ratio))
        for v in self.active:
            self.reroute_ahead(v, t)

    @staticmethod
    def reroute_ahead(v: str, t: float) -> None:
        """Re-route taxi ``v`` on the global weights from its next edge on, keeping that one:
        in the mesoscopic model a vehicle is already queued for its next edge (re-routing it
        there crashes SUMO 1.28's mesoscopic model when weights drop)."""
        route = libsumo.vehicle.getRoute(v)
        i = libsumo.vehicle.getRouteIndex(v)
        if i < 0 or i + 2 >= len(route):
            return
        with contextlib.suppress(libsumo.TraCIException):
            found = libsumo.simulation.findRoute(route[i + 1], route[-1], "taxi", t)
            if len(found.edges) >= 2 and tuple(found.edges) != route[i + 1 :]:
                libsumo.vehicle.setRoute(v, [route[i], *found.edges])

    @staticmethod
    def reroute(v: str) -> None:
        """Re-route taxi ``v`` on the global weights (a taxi inside a junction keeps its route)."""
        with contextlib.suppress(libsumo.TraCIException):
            libsumo.vehicle.rerouteTraveltime(v, False)

    def run(self, progress: Progress | None) -> None:
        """Step the day from begin to end (see the module)."""
        cfg = self.cfg
        self.set_weights(0, self.known)
        t, n_steps = cfg.begin_s, int(cfg.end_s - cfg.begin_s)
        fix_every, replan_every = int(cfg.fix_interval_s), int(cfg.replan_s)
        for step in range(1, n_steps + 1):
            libsumo.simulationStep()
            t = cfg.begin_s + step
            while self.events and self.events[0][0] <= t:
                _, edge, speed = self.events.pop(0)
                libsumo.edge.setMaxSpeed(edge, speed if speed > 0 else float(self.speed[edge]))
            for v in libsumo.simulation.getDepartedIDList():
                if v[0] == "f":
                    self.active.add(v)
                    self.depart[int(v[1:])] = t
                    self.reroute(v)
            for v in libsumo.simulation.getArrivedIDList():
                if v in self.active:
                    self.arrived(v, t)
            self.teleports += libsumo.simulation.getStartingTeleportNumber()
            self.vehicle_seconds += libsumo.vehicle.getIDCount()
            if step % fix_every == 0:
                self.fixes(t)
            if step % replan_every == 0 and t >= cfg.hours[0] * 3600:
                self.replan(t)
            if progress and step % 600 == 0:
                progress("day", step, n_steps)

    def fixes(self, t: float) -> None:
        """Record the position of every taxi on the road at time ``t``."""
        for v in self.active:
            x, y = libsumo.vehicle.getPosition(v)
            if abs(x) > 1e8 or abs(y) > 1e8:  # SUMO has no position for it now: no fix
                continue
            lon, lat = libsumo.simulation.convertGeo(x, y)
            self.samples.append((int(v[1:]), t, lon, lat, True))

    def arrived(self, v: str, t: float) -> None:
        """Close fare ``v``: a last fix at its drop-off, then two empty ones while it waits."""
        self.active.discard(v)
        i = int(v[1:])
        self.arrive[i] = t
        d = int(self.fares.dest[i])
        lon, lat = float(self.net.end_lon[d]), float(self.net.end_lat[d])
        self.samples.append((i, t, lon, lat, True))
        for k in (1, 2):
            self.samples.append((i, t + k * self.cfg.fix_interval_s, lon, lat, False))

    def result(self) -> DayResult:
        """Return what the day left (edge times are read after SUMO closes its files)."""
        s = self.samples
        return DayResult(
            depart=self.depart,
            arrive=self.arrive,
            sample_fare=np.array([x[0] for x in s], dtype=np.int64),
            sample_t=np.array([x[1] for x in s]),
            sample_lon=np.array([x[2] for x in s]),
            sample_lat=np.array([x[3] for x in s]),
            sample_occupied=np.array([x[4] for x in s], dtype=bool),
            tt=np.empty((0, 0)),
            vehicle_seconds=self.vehicle_seconds,
            wall_s=0.0,
            background=0,
            teleports=self.teleports,
        )
