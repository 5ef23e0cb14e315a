"""HMM map matching of trips onto a road network, through fastmm (FMM: Yang and Gidofalvi 2018,
the Newson and Krumm 2009 HMM with precomputed upper-bounded shortest paths, UBODT).

Fixes and shapes are projected to local metres (equirectangular at the network's mean latitude).
Each trip is one fastmm trajectory; fastmm splits it where a fix has no road within
``radius_m`` or two fixes have no path shorter than ``delta_m`` between their candidates. A trip
is *matched* when one piece explains all its fixes but at most ``max_unmatched`` of them
(fixes with no road near them are dropped as outliers); otherwise it is rejected:

- ``too_sparse``: fewer than ``min_fixes`` fixes;
- ``off_network``: fewer than half of its fixes have a road within ``radius_m``;
- ``broken_path``: the fixes near roads fall into several pieces no path joins.

Before matching, a fix within ``2 gps_error_m`` of the next fix kept is dropped (Newson and
Krumm's rule: a car standing still, its fixes jittering round it, would otherwise read as
U-turns, since a fix behind the last on its edge is no path forward); the last fix of a standing
run is kept, so the time stood is spent on the edge the car stood on. A dropped fix counts as
explained by the edge of the next fix kept. A *spike* is dropped too and explains nothing: a
fix reached and left by more than ``4 gps_error_m`` whose neighbours lie closer together than
a third of the way through it (``d(prev, i) + d(i, next) > 3 d(prev, next) + 8 gps_error_m``);
left in, one such fix pulls the path out and back along a kilometre of road.

A matched trip becomes its *traversals*: the edges driven in order, each with the times it was
entered and left (fastmm interpolates between fixes by the edges' free-flow times), the share of
the edge driven (the first and last edges of a trip are driven in part) and the fixes it explains
(those matched onto it).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import fastmm
import numba
import numpy as np
import numpy.typing as npt

from cabbie.errors import CabbieError
from cabbie.roads.network import RoadNetwork, project

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MATCHED = "matched"
TOO_SPARSE = "too_sparse"
OFF_NETWORK = "off_network"
BROKEN_PATH = "broken_path"
STATUSES = (MATCHED, TOO_SPARSE, OFF_NETWORK, BROKEN_PATH)


@dataclass(frozen=True)
class MatchConfig:
    """The matcher's settings (every one is part of the match stage's fingerprint)."""

    gps_error_m: float = 20.0  # sigma of the emission probability
    radius_m: float = 80.0  # candidate search radius around a fix
    candidates: int = 8  # candidate edges per fix
    # Transition cost: "shortest" (distance; on the 4-day spider 97.5% precision at 30 s
    # against 96.3% for "fastest", the free-flow time on the edges' speed limits).
    transition: str = "shortest"
    delta_m: float = 4000.0  # longest path between two consecutive fixes (shortest)
    delta_s: float = 400.0  # longest free-flow time between two consecutive fixes (fastest)
    reference_speed_mps: float = 10.0  # expected straight-line speed between fixes (fastest)
    # Backwards slack on one edge: a car waiting at a light has fixes that jitter back and forth
    # by the GPS error; without slack each jitter back reads as a loop round the block.
    reverse_tolerance_m: float = 50.0
    min_fixes: int = 2
    max_unmatched: float = 0.1  # share of a trip's fixes that may be dropped as outliers

    def __post_init__(self) -> None:
        """Refuse settings no matching can run with (CabbieError naming the option)."""
        checks = [
            (self.gps_error_m > 0, f"--gps-error {self.gps_error_m}: must be > 0 m"),
            (self.radius_m > 0, f"--radius {self.radius_m}: must be > 0 m"),
            (self.candidates >= 1, f"--candidates {self.candidates}: need >= 1"),
            (self.delta_m > 0, f"--delta {self.delta_m}: must be > 0 m"),
            (self.delta_s > 0, f"--delta-time {self.delta_s}: must be > 0 s"),
            (self.reference_speed_mps > 0, "reference speed: must be > 0 m/s"),
            (
                self.transition in ("fastest", "shortest"),
                f"--transition {self.transition}: use fastest or shortest",
            ),
            (self.min_fixes >= 2, f"min fixes {self.min_fixes}: need >= 2"),
            (0 <= self.max_unmatched < 1, "max unmatched share: need 0 .. 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise CabbieError(message)

    def to_dict(self) -> dict[str, float]:
        """Return the settings as JSON."""
        return asdict(self)


@dataclass
class Traversals:
    """Edges driven by matched trips, in trip and driving order (columns of traversals.parquet)."""

    trip: IntArray  # index into the trips given
    seq: IntArray
    edge: IntArray
    t_enter: FloatArray  # UTC seconds
    t_exit: FloatArray
    share: FloatArray  # of the edge's length driven
    fixes: IntArray  # fixes matched onto the edge

    @classmethod
    def empty(cls) -> Traversals:
        """Return no traversals."""
        i, f = np.empty(0, np.int64), np.empty(0, np.float64)
        return cls(i, i, i, f, f, f, i)

    @classmethod
    def concat(cls, parts: list[Traversals]) -> Traversals:
        """Return the traversals of ``parts`` one after the other."""
        if not parts:
            return cls.empty()
        return cls(
            **{k: np.concatenate([getattr(p, k) for p in parts]) for k in cls.__dataclass_fields__}
        )


@dataclass
class TripResult:
    """What matching made of each trip: status, fixes matched, traversals."""

    status: list[str]
    fixes_matched: IntArray
    traversals: Traversals


@numba.njit(cache=True)
def standing_weights(x: FloatArray, y: FloatArray, min_m: float) -> IntArray:
    """Return, per fix, how many fixes it stands for: 0 for a fix dropped because the next fix
    kept is within ``min_m`` of it (scanning from the last fix back), else 1 + the fixes
    dropped just before it."""
    n = len(x)
    w = np.zeros(n, dtype=np.int64)
    if n == 0:
        return w
    last = n - 1
    w[last] = 1
    for i in range(n - 2, -1, -1):
        if (x[i] - x[last]) ** 2 + (y[i] - y[last]) ** 2 >= min_m * min_m:
            last = i
            w[i] = 1
        else:
            w[last] += 1
    return w


def spikes(x: FloatArray, y: FloatArray, sigma: float) -> npt.NDArray[np.bool_]:
    """Return which fixes are spikes (see the module), among fixes in time order."""
    out = np.zeros(len(x), dtype=bool)
    if len(x) < 3:
        return out
    d1 = np.hypot(x[1:-1] - x[:-2], y[1:-1] - y[:-2])
    d2 = np.hypot(x[2:] - x[1:-1], y[2:] - y[1:-1])
    d13 = np.hypot(x[2:] - x[:-2], y[2:] - y[:-2])
    out[1:-1] = (d1 > 4 * sigma) & (d2 > 4 * sigma) & (d1 + d2 > 3 * d13 + 8 * sigma)
    return out


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Send fastmm's log lines (spdlog, on the process's stdout) to nowhere."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "wb") as devnull:
        os.dup2(devnull.fileno(), 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _drop_undriven(
    edge: IntArray,
    t0: FloatArray,
    t1: FloatArray,
    driven: FloatArray,
    fixes: IntArray,
    geom_len: FloatArray,
    min_m: float,
) -> Traversals:
    """Return the traversals, less the edges of a trip's ends that were driven for under
    ``min_m`` (the GPS error: a fix that close to a node says nothing of the edge beyond it);
    their fixes go to the neighbouring edge."""
    keep = np.ones(len(edge), dtype=bool)
    for end, neighbour in ((0, 1), (len(edge) - 1, len(edge) - 2)):
        if len(edge) > 1 and keep[end] and driven[end] < min_m:
            keep[end] = False
            fixes[neighbour] += fixes[end]
    n = int(keep.sum())
    return Traversals(
        trip=np.zeros(n, np.int64),
        seq=np.arange(n, dtype=np.int64),
        edge=edge[keep],
        t_enter=t0[keep],
        t_exit=t1[keep],
        share=np.clip(driven[keep] / np.maximum(geom_len[edge[keep]], 1e-9), 0.0, 1.0),
        fixes=fixes[keep],
    )


class Matcher:
    """A fastmm matcher over one road network (UBODT cached in ``cache_dir``)."""

    def __init__(self, net: RoadNetwork, cfg: MatchConfig, cache_dir: Path | None = None) -> None:
        self.net, self.cfg = net, cfg
        self.lat0 = float(np.mean(net.node_lat))
        x, y = project(net.shape_lon, net.shape_lat, self.lat0)
        self.geom_len = np.zeros(net.n_edges)
        with _quiet():
            network = fastmm.Network()
            for k in range(net.n_edges):
                a, b = net.offset[k], net.offset[k + 1]
                xy = np.column_stack([x[a:b], y[a:b]])
                keep = np.r_[True, np.any(np.diff(xy, axis=0) != 0, axis=1)]
                xy = xy[keep]
                if len(xy) < 2:  # a degenerate shape: a straight line of its nodes
                    xy = np.vstack([xy[0], xy[0] + 0.01])
                self.geom_len[k] = float(np.hypot(*np.diff(xy, axis=0).T).sum())
                network.add_edge(k, source=int(net.u[k]), target=int(net.v[k]),
                                 geom=[tuple(p) for p in xy.tolist()],
                                 speed=float(net.speed[k]))  # fmt: skip
            network.finalize()
            cache = cache_dir or Path(tempfile.mkdtemp(prefix="cabbie-ubodt-"))
            cache.mkdir(parents=True, exist_ok=True)
            if cfg.transition == "fastest":
                self.fmm = fastmm.FastMapMatch(
                    network,
                    fastmm.TransitionMode.FASTEST,
                    max_time_between_candidates=cfg.delta_s,
                    cache_dir=str(cache),
                )
            else:
                self.fmm = fastmm.FastMapMatch(
                    network,
                    fastmm.TransitionMode.SHORTEST,
                    max_distance_between_candidates=cfg.delta_m,
                    cache_dir=str(cache),
                )
        self.network = network  # fastmm keeps a reference; so must we
        standing_weights(np.zeros(2), np.zeros(2), 1.0)  # compiled here, not in the first trip

    def project(self, lon: FloatArray, lat: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Return fixes in the matcher's metres."""
        return project(lon, lat, self.lat0)

    def match(self, x: FloatArray, y: FloatArray, t: FloatArray) -> tuple[str, int, Traversals]:
        """Return (status, fixes matched, traversals) of one trip's fixes (time order)."""
        n, cfg = len(x), self.cfg
        if n < cfg.min_fixes:
            return TOO_SPARSE, 0, Traversals.empty()
        clean = np.flatnonzero(~spikes(x, y, cfg.gps_error_m))
        weight = np.zeros(n, dtype=np.int64)
        weight[clean] = standing_weights(x[clean], y[clean], 2.0 * cfg.gps_error_m)
        kept = np.flatnonzero(weight)
        if len(kept) < 2:  # standing still all along: no edge driven to tell
            return TOO_SPARSE, 0, Traversals.empty()
        xyt = np.column_stack([x[kept], y[kept], t[kept]])
        traj = fastmm.Trajectory.from_xyt_tuples(list(map(tuple, xyt.tolist())))
        result = self.fmm.match(
            traj,
            max_candidates=cfg.candidates,
            candidate_search_radius=cfg.radius_m,
            gps_error=cfg.gps_error_m,
            reverse_tolerance=cfg.reverse_tolerance_m,
            reference_speed=cfg.reference_speed_mps if cfg.transition == "fastest" else None,
        )
        w = weight[kept]
        cum = np.r_[0, np.cumsum(w)]

        def fixes_in(sub: fastmm.SubTrajectory) -> int:
            return int(cum[sub.end_index + 1] - cum[sub.start_index])

        ok = [s for s in result.subtrajectories if s.error_code == fastmm.MatchErrorCode.SUCCESS]
        covered = [fixes_in(s) for s in ok]
        best = int(np.argmax(covered)) if ok else -1
        matched = covered[best] if ok else 0
        if matched >= max(cfg.min_fixes, (1 - cfg.max_unmatched) * n):
            return MATCHED, matched, self._traversals(ok[best], w)
        near = sum(covered) + sum(
            fixes_in(s)
            for s in result.subtrajectories
            if s.error_code == fastmm.MatchErrorCode.DISCONNECTED_LAYERS
        )
        return (OFF_NETWORK if near < n / 2 else BROKEN_PATH), matched, Traversals.empty()

    def _traversals(self, sub: fastmm.SubTrajectory, weight: IntArray) -> Traversals:
        """Return the edges of one matched piece, consecutive pieces of one edge joined;
        ``weight``: the fixes each kept fix stands for."""
        edge: list[int] = []
        t0: list[float] = []
        t1: list[float] = []
        driven: list[float] = []
        fixes: list[int] = []
        for j_seg, seg in enumerate(sub.segments):
            pieces = seg.edges
            w0, w1 = weight[sub.start_index + j_seg], weight[sub.start_index + j_seg + 1]
            last = len(pieces) - 1
            for j, piece in enumerate(pieces):
                e = int(piece.edge_id)
                start = seg.p0.offset_from_start_of_edge if j == 0 else 0.0
                end = seg.p1.offset_from_start_of_edge if j == last else self.geom_len[e]
                points = piece.points
                a, b = points[0].t, points[-1].t
                if edge and edge[-1] == e and (j == 0 or len(pieces) == 1):
                    t1[-1] = b
                    driven[-1] += max(0.0, end - start)
                else:
                    edge.append(e)
                    t0.append(a)
                    t1.append(b)
                    driven.append(max(0.0, end - start))
                    fixes.append(int(w0) if j == 0 and not edge[:-1] else 0)
                if j == last:
                    fixes[-1] += int(w1)
        if not sub.segments:  # one fix alone: no path, nothing driven
            return Traversals.empty()
        return _drop_undriven(
            np.array(edge, dtype=np.int64),
            np.array(t0, dtype=np.float64),
            np.array(t1, dtype=np.float64),
            np.array(driven, dtype=np.float64),
            np.array(fixes, dtype=np.int64),
            self.geom_len,
            self.cfg.gps_error_m,
        )

    def match_trips(
        self,
        start: IntArray,
        lon: FloatArray,
        lat: FloatArray,
        t: FloatArray,
    ) -> TripResult:
        """Match trips whose fixes are ``[start[i], start[i + 1])`` of the arrays (time order)."""
        x, y = self.project(lon, lat)
        status: list[str] = []
        matched = np.zeros(len(start) - 1, dtype=np.int64)
        parts: list[Traversals] = []
        for i in range(len(start) - 1):
            a, b = int(start[i]), int(start[i + 1])
            s, m, tr = self.match(x[a:b], y[a:b], t[a:b])
            status.append(s)
            matched[i] = m
            if len(tr.edge):
                tr.trip[:] = i
                parts.append(tr)
        return TripResult(status, matched, Traversals.concat(parts))
