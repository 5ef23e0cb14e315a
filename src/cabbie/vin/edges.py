"""Learned planners on the road graph: MaxEnt IRL on edges and the double-rewarded graph VIN.

Both plan on a road ``Known``'s line graph (a node per road edge, a turn ``e -> e'`` per graph
edge) and learn the cost of every turn in a (day, slot) from what is known at departure:

    c(e -> e') = floor + (w_now * now[e'] + w_pred * pred[e']) / tau * exp(g(x[e'])) + turn[k]

``now``: the current edge map (the last complete slot's, filled as every router sees it);
``pred``: the forecast of the slot (the current map again when the planner has none);
``tau``: the fitting days' median edge time / ``NATS_PER_EDGE``; ``x``: the edge's features
(PROCAB-style: log length, road class, log free-flow time, log(now / free), log(pred / free),
a blank flag: no current measurement; with ``clock`` the time of day) and, for the VIN, the
same times of the edges one turn ahead (a graph convolution's message, in the sense of GVIN:
congestion just past the edge);
``turn[k]``: a learned non-negative price of the turn's kind (straight, right, left, U-turn);
``floor``: ``ln(most turns at a junction) + 0.05``, which keeps the soft values finite.
MaxEnt IRL (Ziebart et al. 2008) takes ``g`` linear, ``w_now = 1``, ``w_pred = 0`` (the
predicted time enters as a feature only); the VIN takes ``g`` a small MLP and learns both
weights of its two reward maps (the current and the predicted), the paper's double reward.
At initialisation (every weight 0, ``w_now = 1``) both cost ``floor + now / tau``: Dijkstra on
the current map plus a price per edge.

Training (``vin.edgetrain``) maximises the drivers' next-edge likelihood under the soft
(log-sum-exp) value iteration towards each trip's last edge, ``K`` sweeps of
``V(n) = -log sum_a exp(-(c(n, a) + V(dst(n, a))))`` with ``V(dest) = 0`` (``soft_values``),
``K`` the graph's hop diameter: the MaxEnt route likelihood. Planning is the hard minimum: the
cheapest route on the learned costs of the departure slot (compiled Dijkstra).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path
from torch import nn

from cabbie.graph import Graph
from cabbie.known import Known
from cabbie.roads.network import RoadNetwork

#: The kinds of learned planners on roads (``EdgeConfig.kind``).
EDGE_KINDS = ("maxent", "vin")
#: The median edge costs this many nats at initialisation (the soft-min's temperature).
NATS_PER_EDGE = 3.0
#: Road classes kept as their own feature (the most common ones; the rest share one).
CLASSES = 8
TURN_KINDS = ("straight", "right", "left", "uturn")
BIG = 1e6


@dataclass(frozen=True)
class EdgeConfig:
    """What a learned road planner is (the shape of its weights)."""

    kind: str  # "maxent" or "vin"
    forecast: str | None  # the predicted map's forecaster (None: the current map again)
    classes: tuple[str, ...]  # the road classes with a feature of their own
    hidden: int = 16  # the VIN's MLP width
    #: The time of day (sine and cosine of the slot's start) as two more features, so the
    #: weight of the current against the predicted map may differ between peak and off-peak
    #: (False: the models trained before it, whose config.json lacks it).
    clock: bool = False


def headings(net: RoadNetwork) -> np.ndarray:
    """Return [E, 2]: each edge's heading (radians, counter-clockwise from east) as it starts
    and as it ends (from its shape's first and last segments)."""
    lon, lat, off = net.shape_lon, net.shape_lat, net.offset
    k = math.cos(math.radians(float(np.mean(lat)) if len(lat) else 0.0))
    first, last = off[:-1], off[1:] - 1
    second, before = np.minimum(first + 1, last), np.maximum(last - 1, first)
    start = np.arctan2(lat[second] - lat[first], (lon[second] - lon[first]) * k)
    end = np.arctan2(lat[last] - lat[before], (lon[last] - lon[before]) * k)
    return np.stack([start, end], axis=1)


def turn_kinds(g: Graph, net: RoadNetwork) -> np.ndarray:
    """Return each turn's kind (an index of ``TURN_KINDS``): a U-turn onto the reverse edge,
    else by the angle between the headings: within 30 degrees straight, else right or left."""
    h = headings(net)
    angle = np.degrees((h[g.dst, 0] - h[g.src, 1] + math.pi) % (2 * math.pi) - math.pi)
    uturn = (net.u[g.dst] == net.v[g.src]) & (net.v[g.dst] == net.u[g.src])
    kind = np.where(np.abs(angle) <= 30, 0, np.where(angle < 0, 1, 2))
    return np.where(uturn, 3, kind).astype(np.int64)


def top_classes(net: RoadNetwork) -> tuple[str, ...]:
    """Return the network's most common road classes (at most ``CLASSES``), most common first."""
    names, counts = np.unique(net.road_class.astype(str), return_counts=True)
    return tuple(str(c) for c in names[np.argsort(-counts, kind="stable")][:CLASSES])


def hop_diameter(g: Graph, sample: int = 24) -> int:
    """Return the most turns on a fewest-turns route from a sample of nodes (the sweeps the
    value iteration needs to reach every node)."""
    ok = g.dst >= 0
    m = csr_matrix((np.ones(ok.sum()), (g.src[ok], g.dst[ok])), shape=(g.n_nodes, g.n_nodes))
    idx = np.linspace(0, g.n_nodes - 1, min(sample, g.n_nodes)).astype(np.int64)
    d = shortest_path(m, directed=True, unweighted=True, indices=idx)
    return int(np.nanmax(np.where(np.isfinite(d), d, np.nan))) + 1


def turn_graph(g: Graph) -> Graph:
    """Return ``g`` with one cost per turn (not per road edge): what the learned costs are."""
    return replace(g, cost_of=None, edge_shape=(g.n_edges,))


class EdgeInputs:
    """A planner's inputs on a road ``Known``: per (day, slot, edge) the two times and the
    features, per turn its kind; made once per ``Known`` (``Known.memo``)."""

    def __init__(self, known: Known, cfg: EdgeConfig) -> None:
        net = known.roads
        if net is None:
            raise ValueError("a learned road planner needs a road Known (network='roads')")
        self.graph = known.graph
        self.cfg = cfg
        self.turn = torch.from_numpy(turn_kinds(known.graph, net))
        free = net.free_time
        now = known.current
        pred = known.filled(known.predicted(cfg.forecast)) if cfg.forecast else now
        fit = now[known.fit_days]
        self.tau = float(np.median(fit[np.isfinite(fit)])) / NATS_PER_EDGE if fit.size else 1.0
        self.now = torch.from_numpy(now.astype(np.float32))
        self.pred = torch.from_numpy(pred.astype(np.float32))
        static = [np.log(net.length / np.median(net.length)), np.log(free / np.median(free))]
        static += [(net.road_class == c).astype(np.float64) for c in cfg.classes]
        self.static = torch.from_numpy(np.stack(static, axis=-1).astype(np.float32))  # [E, S]
        self.blank = torch.from_numpy((~np.isfinite(known.current_raw)).astype(np.float32))
        self.free = torch.from_numpy(free.astype(np.float32))
        phase = 2 * math.pi * np.asarray(known.slot_start, dtype=np.float64) / 86400.0
        self.clock = torch.from_numpy(
            np.stack([np.sin(phase), np.cos(phase)], -1).astype(np.float32)
        )
        # The mean over the edges one turn ahead (a node's out-turns), for the VIN's message.
        g = known.graph
        deg = np.bincount(g.src, minlength=net.n_edges).astype(np.float32)
        idx = torch.from_numpy(np.stack([g.src, g.dst]))
        w = torch.from_numpy(1.0 / np.maximum(deg[g.src], 1.0))
        self.ahead = torch.sparse_coo_tensor(
            idx, w, (net.n_edges, net.n_edges), check_invariants=True
        ).coalesce()
        self.floor = math.log(max(int((known.graph.actions >= 0).sum(axis=1).max()), 1)) + 0.05

    def features(self, day: torch.Tensor, slot: torch.Tensor, vin: bool) -> torch.Tensor:
        """Return [b, E, F]: the features of every edge in the (day, slot) pairs."""
        now, pred = self.now[day, slot], self.pred[day, slot]  # [b, E]
        ln_now = torch.log(now / self.free)
        ln_pred = torch.log(pred / self.free)
        parts = [self.static.expand(len(day), -1, -1), ln_now[..., None], ln_pred[..., None]]
        parts.append(self.blank[day, slot][..., None])
        if self.cfg.clock:
            parts.append(self.clock[slot][:, None, :].expand(-1, now.shape[1], -1))
        if vin:
            for t in (ln_now, ln_pred):
                parts.append(torch.sparse.mm(self.ahead, t.T).T[..., None])
        return torch.cat(parts, dim=-1)


def n_features(cfg: EdgeConfig) -> int:
    """Return how many features an edge has for ``cfg``."""
    return 2 + len(cfg.classes) + 3 + (2 if cfg.kind == "vin" else 0) + (2 if cfg.clock else 0)


class EdgeCost(nn.Module):
    """The learned turn costs (the module's formula) of a MaxEnt IRL or a VIN planner."""

    def __init__(self, cfg: EdgeConfig) -> None:
        super().__init__()
        self.cfg = cfg
        f = n_features(cfg)
        if cfg.kind == "vin":
            out = nn.Linear(cfg.hidden, 1)
            nn.init.zeros_(out.weight)
            nn.init.zeros_(out.bias)
            self.g: nn.Module = nn.Sequential(nn.Linear(f, cfg.hidden), nn.Tanh(), out)
        else:
            self.g = nn.Linear(f, 1)
            nn.init.zeros_(self.g.weight)
            nn.init.zeros_(self.g.bias)
        self.mix = nn.Parameter(torch.zeros(2))  # log weights of the current and predicted maps
        self.turn = nn.Parameter(torch.full((len(TURN_KINDS),), -4.0))

    def forward(self, x: EdgeInputs, day: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        """Return [b, T]: the cost of every turn in the (day, slot) pairs."""
        vin = self.cfg.kind == "vin"
        feats = x.features(day, slot, vin)
        now, pred = x.now[day, slot], x.pred[day, slot]
        if vin:
            w = torch.exp(self.mix) / 2  # both maps at half weight to start: their mean
            time = w[0] * now + w[1] * pred
        else:
            time = now
        edge = time / x.tau * torch.exp(self.g(feats)[..., 0])  # [b, E]
        turn = nn.functional.softplus(self.turn)[x.turn]  # [T]
        return x.floor + edge[:, x.graph.dst] + turn[None]


def soft_values(g: Graph, cost: torch.Tensor, dest: torch.Tensor, sweeps: int) -> torch.Tensor:
    """Return [b, N]: soft (log-sum-exp) values towards ``dest[b]`` on turn costs ``cost[b, T]``
    after ``sweeps`` sweeps (``BIG`` where the destination is not reached yet)."""
    actions = torch.from_numpy(g.actions)
    has = actions >= 0
    a0 = torch.where(has, actions, 0)
    nxt = torch.from_numpy(g.dst)[a0]  # [N, A]
    b, n = cost.shape[0], g.n_nodes
    at_dest = torch.zeros(b, n, dtype=torch.bool)
    at_dest[torch.arange(b), dest] = True
    v = torch.where(at_dest, 0.0, BIG)
    c = cost[:, a0]  # [b, N, A]
    for _ in range(sweeps):
        q = c + v[:, nxt]
        q = torch.where(has[None], q, BIG)
        v = torch.where(at_dest, 0.0, -torch.logsumexp(-q, dim=-1).clamp(max=BIG))
        v = v.clamp(max=BIG)
    return v


def action_logits(
    g: Graph, cost: torch.Tensor, v: torch.Tensor, node: torch.Tensor
) -> torch.Tensor:
    """Return [m, A]: the soft policy's logits -(c + V(next)) at ``node[m]`` (row m of ``cost``
    and ``v``); -BIG where a node has no such action."""
    actions = torch.from_numpy(g.actions)[node]  # [m, A]
    has = actions >= 0
    a0 = torch.where(has, actions, 0)
    nxt = torch.from_numpy(g.dst)[a0]
    q = torch.gather(cost, 1, a0) + torch.gather(v, 1, nxt)
    return torch.where(has, -q, -BIG)


def turn_costs(model: EdgeCost, x: EdgeInputs, day: int) -> np.ndarray:
    """Return the model's turn costs [slot, T] of day ``day`` (float64, for the searches)."""
    slots = torch.arange(x.now.shape[1])
    with torch.no_grad():
        out = model(x, torch.full_like(slots, day), slots)
    return out.numpy().astype(np.float64)
