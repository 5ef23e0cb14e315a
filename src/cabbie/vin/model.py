"""Value iteration networks: the single-reward ``SimpleVIN`` and the paper's ``DoubleVIN``.

Input: reward maps ``R[batch, 9, rows, cols]``: the 8 traverse-time rewards of a slot
(``vin.rewards.RewardTransform``: in [-1, 0], blanks and moves off the map a large negative) plus a
destination layer (``VINConfig.dest_reward`` at the destination cell, 0 elsewhere).

SimpleVIN (Tamar et al. 2016; the authors' 2018 design): ``q_r = conv1x1(R; 9 -> 8)``, then K
times ``Q = q_r + conv3x3(V; 1 -> 8)``, ``V = max_a Q``, with tied weights; the 8 logits are Q at
the agent's cell. DoubleVIN: two sub-VINs, one on the current and one on the predicted reward
map, each with its own weights, run K-1 iterations; the K-th fuses them:
``Q = conv1x1([R_cur, R_pred]; 18 -> 8) + conv3x3([V_cur, V_pred]; 2 -> 8)`` (``fusion="conv"``),
or, for ablation, ``Q = w * Q_cur + (1 - w) * Q_pred`` with a learned weight per action
(``fusion="weighted"``). Moves that leave the map or enter a blocked cell are masked (-inf).

Value iteration runs once per distinct (maps, destination) and its Q maps are read out at every
state that shares them (:func:`gather_logits`), which is what makes training fast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from cabbie.errors import CabbieError
from cabbie.grid import DIRECTION_OFFSETS
from cabbie.known import allowed_moves
from cabbie.maps import TYPICAL_S
from cabbie.specs import COST_PLANNERS, PLANNERS
from cabbie.vin.values import BIG, above_floor, neighbour_values, soft_values

#: The soft planner's move cost at the start, in nats per typical move is 1 / SOFT_TEMPERATURE:
#: how sharply the drivers are assumed to prefer the faster route before training (MaxEnt IRL's
#: starting temperature too). Its cheapest move costs ln 8 + SOFT_MARGIN nats, which keeps the
#: soft values finite (:mod:`cabbie.vin.values`).
SOFT_TEMPERATURE = 0.1
SOFT_MARGIN = 0.25
SOFT_FLOOR = math.log(8.0) + SOFT_MARGIN
SOFT_EPS = 1e-2  # nats: the smallest argument of the inverse softplus
#: How far (in nats, smoothly) the soft planner's learned term may push a move's cost below its
#: time: without a bound, half the moves sank to exactly the floor, where they all tie (hard
#: routes then break ties by direction index) and their gradient vanishes (validation top-1
#: fell during training; docs/results.md). Chosen on the demo city seed (2, 4 and 8 alike).
SOFT_Z_DOWN = 4.0
#: The cost planner's value of a cell the destination cannot be reached from (in typical
#: moves): far beyond any path's cost, finite so that gradients stay finite.
UNREACHABLE = 1e4
#: The cost planner's input channels: 8 move times (in typical moves), 8 "observed now" flags,
#: 8 per-move log demonstration counts and 8 per-move observed shares of the fitting days,
#: then the destination layer.
COST_FEATURES = 3
COST_CHANNELS = 8 * (1 + COST_FEATURES) + 1
#: The bounds of the cost planner's learned log cost factor (see ``_log_factor``).
COST_FACTOR_UP, COST_FACTOR_DOWN = 3.0, 1.0
#: The cost planner's most Bellman backups (it stops earlier when its values converge).
COST_K = 200


@dataclass(frozen=True)
class VINConfig:
    """Hyperparameters (paper Table III: K = 30, 3x3 kernels, 9 input and 8 action channels)."""

    k: int = 30
    channels_in: int = 9
    actions: int = 8
    learned_reward: bool = False  # a conv3x3(9 -> 150) -> conv1x1(150 -> 9) reward layer first
    hidden: int = 150
    fusion: str = "conv"  # DoubleVIN only: "conv" or "weighted"
    absorbing_goal: bool = True  # the destination's value is held at 0 (see _clamp_goal)
    vi_init: bool = True  # start from exact value iteration on the rewards (see SubVIN)
    discount: float = 1.0  # gamma: Q = q_r + conv3x3(gamma * V); 1 = shortest time
    dest_reward: float = 10.0  # the destination layer's value at the destination cell
    blank: float = -5.0  # the reward of a blank entry or a move off the map (eq. 12: [-1, 0])
    #: The traverse time assumed for a move that no map gives a time for (planning clock, filling).
    typical_s: float = TYPICAL_S
    #: "learned": the paper's VIN (learned reward and transition convolutions on eq. 12
    #: rewards). "cost": value iteration on learned positive move costs (:class:`CostVIN`),
    #: trained through hard backups; "soft": the same costs trained through soft backups
    #: (the MaxEnt route likelihood), routing by hard backups.
    planner: str = "learned"
    #: The cost planner's grid (rows, cols): it learns a cost factor per move of it (None: not).
    shape: tuple[int, int] | None = None
    #: The current map it is given (``known.CURRENT_MAPS``): "last" but for information ceilings.
    current: str = "last"


class _Reward(nn.Module):
    def __init__(self, cfg: VINConfig) -> None:
        super().__init__()
        self.net = (
            nn.Sequential(
                nn.Conv2d(cfg.channels_in, cfg.hidden, 3, padding=1),
                nn.Conv2d(cfg.hidden, cfg.channels_in, 1),
            )
            if cfg.learned_reward
            else nn.Identity()
        )

    def forward(self, r: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(r)
        return out


class SubVIN(nn.Module):
    """The value iteration module on one reward map."""

    def __init__(self, cfg: VINConfig) -> None:
        super().__init__()
        self.reward = _Reward(cfg)
        # With a bias: eq. (12) is affine, and a per-step constant changes the optimal policy.
        self.q_r = nn.Conv2d(cfg.channels_in, cfg.actions, 1, bias=True)
        self.q_v = nn.Conv2d(1, cfg.actions, 3, padding=1, bias=False, padding_mode="replicate")
        self.absorbing_goal = cfg.absorbing_goal
        self.discount = cfg.discount
        if cfg.vi_init:
            self._vi_init()

    def _vi_init(self) -> None:
        """Start as exact value iteration: ``q_r`` passes move a's reward to action a, ``q_v``
        shifts V from the neighbour in direction a. Learning then corrects it (e.g. the bias for
        eq. 12's affine scale); from a random start the network learns the planning operator
        itself and, on small data, much worse (test_vin)."""
        with torch.no_grad():
            self.q_r.weight.zero_()
            self.q_v.weight.zero_()
            if self.q_r.bias is not None:
                self.q_r.bias.zero_()
            for a, (dr, dc) in enumerate(DIRECTION_OFFSETS.tolist()):
                self.q_r.weight[a, a] = 1.0
                self.q_v.weight[a, 0, 1 + dr, 1 + dc] = 1.0

    def forward(self, r: torch.Tensor, iterations: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (Q [b, 8, R, C], V [b, 1, R, C]) after ``iterations`` backups.

        V is padded by replicating the border (zero padding would make the outside of the map
        look like free value); impossible moves carry the blank reward inside the backups and
        are masked out of the policy at read-out (by the caller).
        """
        goal = (r[:, -1:] > 0) if self.absorbing_goal else None
        r = self.reward(r)
        qr = self.q_r(r)
        q = qr
        v = _clamp_goal(torch.amax(q, dim=1, keepdim=True), goal)
        for _ in range(iterations):
            q = qr + self.q_v(self.discount * v)
            v = _clamp_goal(torch.amax(q, dim=1, keepdim=True), goal)
        return q, v


def _clamp_goal(v: torch.Tensor, goal: torch.Tensor | None) -> torch.Tensor:
    """Hold the destination's value at 0: the trip ends there. Without this, a large goal reward
    is collected again every second iteration (out and back in), V counts visits to the goal,
    and the policy minimises hops instead of time."""
    return v if goal is None else v.masked_fill(goal, 0.0)


def _mask(q: torch.Tensor, allowed: torch.Tensor | None) -> torch.Tensor:
    return q if allowed is None else q.masked_fill(~allowed, float("-inf"))


class SimpleVIN(nn.Module):
    """Single-reward VIN: Q maps from the current reward map only."""

    def __init__(self, cfg: VINConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.vin = SubVIN(cfg)

    def forward(
        self,
        r_cur: torch.Tensor,
        r_pred: torch.Tensor | None = None,
        allowed: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Return Q maps [b, 8, R, C] (``r_pred`` is ignored)."""
        q, _ = self.vin(r_cur, self.cfg.k - 1)
        return _mask(q, allowed)


class DoubleVIN(nn.Module):
    """Double-rewarded VIN: current and predicted reward maps, fused in the K-th iteration."""

    def __init__(self, cfg: VINConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.cur, self.pred = SubVIN(cfg), SubVIN(cfg)
        if cfg.fusion == "conv":
            self.fuse_r = nn.Conv2d(2 * cfg.channels_in, cfg.actions, 1, bias=True)
            self.fuse_v = nn.Conv2d(
                2, cfg.actions, 3, padding=1, bias=False, padding_mode="replicate"
            )
            if cfg.vi_init:
                self._vi_init()
        elif cfg.fusion == "weighted":
            self.w = nn.Parameter(torch.zeros(1, cfg.actions, 1, 1))
        else:
            raise ValueError(f"fusion {cfg.fusion!r}: choose 'conv' or 'weighted'")

    def _vi_init(self) -> None:
        """Start the fusion as the mean of the two sub-VINs' next backup."""
        c = self.cfg.channels_in
        with torch.no_grad():
            self.fuse_r.weight.zero_()
            if self.fuse_r.bias is not None:
                self.fuse_r.bias.zero_()
            self.fuse_v.weight.zero_()
            for a, (dr, dc) in enumerate(DIRECTION_OFFSETS.tolist()):
                self.fuse_r.weight[a, a] = 0.5
                self.fuse_r.weight[a, c + a] = 0.5
                self.fuse_v.weight[a, :, 1 + dr, 1 + dc] = 0.5

    def forward(
        self,
        r_cur: torch.Tensor,
        r_pred: torch.Tensor | None = None,
        allowed: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Return fused Q maps [b, 8, R, C]."""
        if r_pred is None:
            raise ValueError("DoubleVIN needs the predicted reward map")
        _, v_c = self.cur(r_cur, self.cfg.k - 2)
        _, v_p = self.pred(r_pred, self.cfg.k - 2)
        if self.cfg.fusion == "weighted":
            w = torch.sigmoid(self.w)
            q = w * (self.cur.q_r(self.cur.reward(r_cur)) + self.cur.q_v(v_c)) + (1 - w) * (
                self.pred.q_r(self.pred.reward(r_pred)) + self.pred.q_v(v_p)
            )
        else:
            rc, rp = self.cur.reward(r_cur), self.pred.reward(r_pred)
            q = self.fuse_r(torch.cat([rc, rp], dim=1)) + self.fuse_v(torch.cat([v_c, v_p], dim=1))
        return _mask(q, allowed)


class CostVIN(nn.Module):
    """Value iteration on learned move costs: exactly Dijkstra on the map at initialisation.

    The inputs (``vin.rewards``, planner "cost") are the filled traverse times in typical moves
    (``typical_s``), so costs add up along a path, and per-move features. A move's cost is its
    time times a learned factor ``exp(f(z))`` (``_log_factor``: smooth, within [-1, 3]); ``z`` is
    a 3x3 convolution of the features plus a learned prior per move of the grid (what the
    demonstrations reveal about each road; ``VINConfig.shape``), both zero at initialisation
    (factor 1). Costs stay positive, so no route gains by a loop. A double model first mixes
    current and predicted times, ``w t_cur + (1 - w) t_pred``, with a learned ``w`` per direction
    (0.5 at first). Values start at "unreachable" (-UNREACHABLE) except 0 at the destination,
    which is absorbing; each iteration is one Bellman backup over the 8 fixed neighbour moves,
    so after K iterations V is minus the cost of the cheapest route of at most K moves
    (Bellman-Ford). The iteration stops once V stops changing, so a generous K costs nothing
    where routes are short. The logits are Q times a learned inverse temperature, which sharpens
    the imitation loss without changing any route.

    ``soft=True`` (planner "soft") trains the same costs by maximum likelihood of the drivers' moves
    under the MaxEnt route model (Ziebart et al. 2008): in training mode the logits are ``-(c(s, a)
    + V(s + a))`` with V the *soft* minimum over all routes (log-sum-exp backups, implicit
    fixed-point gradient, :func:`cabbie.vin.values.soft_values`), so every route near the best one
    carries learning signal, where a hard max sends it along one. Costs are in nats, MaxEnt IRL's
    form (``maxent.model``): ``floor + softplus(isp(t e^log_temp / SOFT_TEMPERATURE - floor) + z)``
    (``log_temp``: a learned temperature) with ``floor = ln 8 + SOFT_MARGIN`` (soft values stay
    finite), ``isp`` the inverse softplus and ``z`` the convolution of the features and the log
    times of the maps (so it may bend the time scale: the drivers trust a GPS time less than its
    face value) plus the per-move prior, smoothly bounded below by ``-SOFT_Z_DOWN`` (so costs
    never tie at the floor); at initialisation (z = 0) the cost is the time in units of
    ``SOFT_TEMPERATURE`` typical moves. In eval mode (routing, ranking) the values are hard backups
    on those costs, so the route is the cheapest under the learned costs, as for the hard planner.
    """

    #: [8, 1, 3, 3] one-hot kernels: V of the neighbour in direction a. Kept as a buffer so
    #: saved models load as they were; ``neighbour_values`` shifts by slicing (the same
    #: numbers, about 5x faster than this convolution on CPU).
    shift: torch.Tensor

    def __init__(self, cfg: VINConfig, *, double: bool, soft: bool = False) -> None:
        super().__init__()
        self.cfg, self.two_maps, self.soft = cfg, double, soft
        # The soft planner also sees the log times of its maps (it may bend the time scale).
        n_in = 8 * COST_FEATURES + (8 * (1 + double) if soft else 0)
        self.features = nn.Conv2d(n_in, 8, 3, padding=1, padding_mode="replicate")
        with torch.no_grad():
            self.features.weight.zero_()
            if self.features.bias is not None:
                self.features.bias.zero_()
        self.mix = nn.Parameter(torch.zeros(1, 8, 1, 1))
        rows, cols = cfg.shape if cfg.shape is not None else (1, 1)
        self.prior = nn.Parameter(
            torch.zeros(1, 8, rows, cols), requires_grad=cfg.shape is not None
        )
        self.log_temp = nn.Parameter(torch.zeros(()))
        shift = torch.zeros(8, 1, 3, 3)
        for a, (dr, dc) in enumerate(DIRECTION_OFFSETS.tolist()):
            shift[a, 0, 1 + dr, 1 + dc] = 1.0
        self.register_buffer("shift", shift)

    def costs(self, r_cur: torch.Tensor, r_pred: torch.Tensor | None) -> torch.Tensor:
        """Return the positive move costs [b, 8, R, C] of the inputs."""
        t = r_cur[:, :8]
        if self.two_maps:
            if r_pred is None:
                raise ValueError("a double model needs the predicted map")
            w = torch.sigmoid(self.mix)
            t = w * t + (1 - w) * r_pred[:, :8]
        if not self.soft:
            z = self.features(_features(r_cur)) + self.prior
            return t * torch.exp(_log_factor(z))
        logs = [_log_time(r_cur)] + (
            [_log_time(r_pred)] if self.two_maps and r_pred is not None else []
        )
        z = _bounded_below(self.features(torch.cat([_features(r_cur), *logs], dim=1)) + self.prior)
        base = t * torch.exp(self.log_temp) / SOFT_TEMPERATURE
        return SOFT_FLOOR + nn.functional.softplus(above_floor(base, SOFT_FLOOR, SOFT_EPS) + z)

    def values(
        self, cost: torch.Tensor, goal: torch.Tensor, allowed: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (Q [b, 8, R, C], V [b, 1, R, C]) after at most K Bellman backups (fewer when
        V stops changing: then it is exact)."""
        v = torch.full_like(goal, -UNREACHABLE, dtype=cost.dtype).masked_fill(goal, 0.0)
        q = -cost
        for _ in range(self.cfg.k):
            ahead = neighbour_values(v[:, 0], fill=-UNREACHABLE)
            q = -cost + ahead
            if allowed is not None:
                q = q.masked_fill(~allowed, -UNREACHABLE)
            # Held at -UNREACHABLE where the destination is out of reach (else such cells sink
            # by a move's cost per backup and the values never converge).
            v_next = _clamp_goal(torch.amax(q, dim=1, keepdim=True).clamp_min(-UNREACHABLE), goal)
            if torch.equal(v_next, v):
                break  # converged: every further backup is the identity
            v = v_next
        return q, v

    def forward(
        self,
        r_cur: torch.Tensor,
        r_pred: torch.Tensor | None = None,
        allowed: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Return the logits [b, 8, R, C] (-inf where not allowed)."""
        goal = r_cur[:, -1:] > 0
        cost = self.costs(r_cur, r_pred)
        if not self.soft:
            q, _ = self.values(cost, goal, allowed)
            return _mask(q * torch.exp(self.log_temp), allowed)
        if self.training:
            return _mask(self.soft_q(cost, goal, allowed), allowed)
        # Hard backups on the nats in typical moves (the same routes; values stay far from
        # UNREACHABLE however sharp the learned temperature).
        q, _ = self.values(cost * SOFT_TEMPERATURE, goal, allowed)
        return _mask(q, allowed)

    def soft_q(
        self, nats: torch.Tensor, goal: torch.Tensor, allowed: torch.Tensor | None
    ) -> torch.Tensor:
        """Return Q [b, 8, R, C] = -(move cost + soft value of the cell it leads to), nats."""
        c = nats if allowed is None else nats.masked_fill(~allowed, BIG)
        v = soft_values(c, goal[:, 0], iters=self.cfg.k, tol=1e-3)
        return -(c + neighbour_values(v))


def _log_factor(z: torch.Tensor) -> torch.Tensor:
    """Return the log of a move's learned cost factor: smooth, slope 1 at 0, within
    [-COST_FACTOR_DOWN, COST_FACTOR_UP]. A move may look up to e^3 = 20x slower than its time (a
    road the drivers shun) but only e^1 = 2.7x faster: cheaper moves lengthen the cheapest
    routes in moves, and with them the backups value iteration needs to converge."""
    up = COST_FACTOR_UP * torch.tanh(z / COST_FACTOR_UP)
    down = COST_FACTOR_DOWN * torch.tanh(z / COST_FACTOR_DOWN)
    return torch.where(z > 0, up, down)


def _bounded_below(z: torch.Tensor) -> torch.Tensor:
    """Return z, smoothly bounded below by -SOFT_Z_DOWN (slope 1 at 0): a move's soft cost then
    always grows with its time, so no two moves of different times tie."""
    return torch.where(z < 0, SOFT_Z_DOWN * torch.tanh(z / SOFT_Z_DOWN), z)


def _log_time(r: torch.Tensor) -> torch.Tensor:
    """Return the log of the 8 move times of an input (in typical moves; 0 where masked)."""
    return torch.log(r[:, :8].clamp(min=0.05))


def _features(r: torch.Tensor) -> torch.Tensor:
    """Return the per-move feature channels of a cost planner's input (after the 8 times)."""
    return r[:, 8 : 8 * (1 + COST_FEATURES)]


def make_model(kind: str, cfg: VINConfig) -> nn.Module:
    """Return a SimpleVIN ('simple') or DoubleVIN ('double'), or with ``cfg.planner`` "cost" or
    "soft" a single or double :class:`CostVIN`."""
    if kind not in ("simple", "double"):
        raise CabbieError(f"--model {kind!r}: choose 'simple' or 'double'")
    if cfg.planner not in PLANNERS:
        raise CabbieError(f"planner {cfg.planner!r}: choose one of {', '.join(PLANNERS)}")
    if cfg.planner in COST_PLANNERS:
        return CostVIN(cfg, double=kind == "double", soft=cfg.planner == "soft")
    return SimpleVIN(cfg) if kind == "simple" else DoubleVIN(cfg)


def action_mask(passable: torch.Tensor) -> torch.Tensor:
    """Return allowed[8, R, C]: the move stays on the map and lands on a passable cell."""
    return torch.from_numpy(allowed_moves(passable.numpy()))


def gather_logits(
    q: torch.Tensor,
    which: torch.Tensor,
    row: torch.Tensor,
    col: torch.Tensor,
    allowed: torch.Tensor,
) -> torch.Tensor:
    """Return masked logits [n, 8]: ``q[which[i], :, row[i], col[i]]`` (-inf where not allowed)."""
    logits = q[which, :, row, col]
    return logits.masked_fill(~allowed[:, row, col].T, float("-inf"))


def value_iteration(
    reward: torch.Tensor, dest: tuple[int, int], allowed: torch.Tensor, iterations: int
) -> torch.Tensor:
    """Return V[R, C] after ``iterations`` exact Bellman backups with known rewards.

    ``reward[8, R, C]``: the reward of each move (e.g. minus its traverse time); the destination
    is absorbing with value 0. This is what SimpleVIN computes when its ``q_v`` kernels are the 8
    one-hot shifts and ``q_r`` passes the rewards through: the planning part, before learning.
    """
    rows, cols = reward.shape[1:]
    v = torch.full((rows, cols), -1e9)
    v[dest] = 0.0
    for _ in range(iterations):
        q = torch.full((8, rows, cols), -1e9)
        for d, (dr, dc) in enumerate(DIRECTION_OFFSETS.tolist()):
            nxt = torch.full((rows, cols), -1e9)
            r0, r1 = max(0, -dr), rows - max(0, dr)
            c0, c1 = max(0, -dc), cols - max(0, dc)
            nxt[r0:r1, c0:c1] = v[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
            q[d] = torch.where(allowed[d], reward[d] + nxt, torch.tensor(-1e9))
        v = q.max(dim=0).values
        v[dest] = 0.0
    return v
