"""Value iteration towards a destination on the 8-connected grid: soft (MaxEnt IRL) and hard.

Soft values (Ziebart et al. 2008, the "backward pass"): with move costs ``c[d, r, c] > 0`` and
the destination absorbing (its value held at 0), ``V(s) = -T log sum_a exp(-(c(s, a) +
V(s + a)) / T)``, iterated from "unreachable" (``BIG``) everywhere else. ``V(s)`` is the soft
minimum over every route from ``s`` to the destination of its total cost; the policy
``pi(a | s) = exp(-(c(s, a) + V(s + a) - V(s)) / T)`` is the MaxEnt route model read one move
at a time. As ``T -> 0`` the soft minimum becomes the minimum: V is the shortest-path cost.
The sum over routes is finite when the spectral radius of ``exp(-c / T)`` is below 1, which a
smallest cost above ``T ln 8`` guarantees (``MaxEntConfig.min_cost``, in units of T = 1).

Gradients (:func:`soft_values`) come from the fixed point, not from the unrolled iterations:
``dV = pi * dc + P dV``, so the backward pass solves the adjoint ``lam = g + P^T lam`` (the
expected visits of each cell from the states whose values the loss reads: Ziebart's "forward
pass") and returns ``lam * pi``. Memory is one value map per group, whatever the iterations.

Hard values (:func:`rank_actions`) are shortest paths (``cabbie.graph``) on the same cost
maps: what a router following the learned costs does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.nn import functional

from cabbie.graph import grid_graph
from cabbie.graph import rank_actions as rank_actions_on
from cabbie.grid import DIRECTION_OFFSETS, DIRECTION_STEPS

#: The value of a cell the destination cannot be reached from, and the cost of a move that is
#: not allowed: finite, so no NaN enters a gradient, and far above any route's cost.
BIG = 1e6
#: Exponents below -UNDERFLOW count as 0 (float32 would go denormal, which is slow, then 0).
UNDERFLOW = 80.0
#: softplus(x) = x beyond this, in float32 (torch's softplus threshold too).
_LINEAR = 20.0


def inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    """Return x with softplus(x) = y (y > 0), computed stably (x = y where they agree in
    float32, without the denormal numbers of exp(-y) for a large y)."""
    small = y.clamp(max=_LINEAR)
    return torch.where(y < _LINEAR, small + torch.log(-torch.expm1(-small)), y)


def above_floor(base: torch.Tensor, floor: float, eps: float) -> torch.Tensor:
    """Return ``inverse_softplus(max(base - floor, eps))``: a cost ``base`` as the argument of
    ``floor + softplus(.)`` (the learned cost form of MaxEnt IRL and the soft planner; it gives
    back ``max(base, floor + eps)`` before anything is added)."""
    return inverse_softplus((base - floor).clamp(min=eps))


def neighbour_values(v: torch.Tensor, fill: float = BIG) -> torch.Tensor:
    """Return [G, 8, R, C]: the value ``v[G, R, C]`` of the neighbour in each direction
    (``fill`` off the map)."""
    _, rows, cols = v.shape
    p = functional.pad(v, (1, 1, 1, 1), value=fill)
    return torch.stack(
        [p[:, 1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols] for dr, dc in DIRECTION_STEPS], dim=1
    )


def push(m: torch.Tensor) -> torch.Tensor:
    """Return [G, R, C]: the mass ``m[G, 8, R, C]`` at each cell moved to its neighbour in each
    direction (mass moving off the map is dropped)."""
    g, _, rows, cols = m.shape
    out = m.new_zeros(g, rows + 2, cols + 2)
    for d, (dr, dc) in enumerate(DIRECTION_STEPS):
        out[:, 1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols] += m[:, d]
    return out[:, 1:-1, 1:-1]


def goal_mask(dest: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """Return [G, R, C] bool: True at each group's destination node ``dest[G]``."""
    goal = torch.zeros(len(dest), rows * cols, dtype=torch.bool)
    goal[torch.arange(len(dest)), dest] = True
    return goal.view(len(dest), rows, cols)


def soft_min(q: torch.Tensor, temperature: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (``-T log sum_a exp(-q_a / T)`` [G, R, C], the weights ``exp(-(q_a - min q) / T)``
    [G, 8, R, C]) over the actions of ``q[G, 8, R, C]``. Terms below ``exp(-UNDERFLOW)`` are 0,
    exactly as float32 would round them, but without denormal numbers (slow on CPUs)."""
    low = q.amin(dim=1, keepdim=True)
    x = (q - low) / temperature
    w = torch.where(x < UNDERFLOW, torch.exp(-x.clamp(max=UNDERFLOW)), torch.zeros_like(x))
    return low[:, 0] - temperature * torch.log(w.sum(dim=1)), w


def soft_backup(
    cost: torch.Tensor, v: torch.Tensor, goal: torch.Tensor, temperature: float
) -> torch.Tensor:
    """Return one soft Bellman backup [G, R, C] of ``v`` under ``cost[G, 8, R, C]``."""
    new, _ = soft_min(cost + neighbour_values(v), temperature)
    new = torch.where(new > BIG / 2, torch.full_like(new, BIG), new)
    return torch.where(goal, torch.zeros_like(new), new)


def iterate_values(
    cost: torch.Tensor, goal: torch.Tensor, *, temperature: float, iters: int, tol: float
) -> tuple[torch.Tensor, int]:
    """Return (soft values [G, R, C], backups run): from ``BIG`` (0 at the goal) until no value
    moves by more than ``tol`` or ``iters`` backups. No gradient."""
    with torch.no_grad():
        v = torch.where(goal, 0.0, BIG).to(cost.dtype)
        for i in range(iters):
            new = soft_backup(cost, v, goal, temperature)
            moved = float((new - v).abs().max()) if new.numel() else 0.0
            v = new
            if moved < tol:
                return v, i + 1
    return v, iters


def policy(
    cost: torch.Tensor, v: torch.Tensor, goal: torch.Tensor, temperature: float
) -> torch.Tensor:
    """Return pi[G, 8, R, C]: the soft policy of values ``v`` (0 at the goal and where the goal
    is unreachable)."""
    _, w = soft_min(cost + neighbour_values(v), temperature)
    pi = w / w.sum(dim=1, keepdim=True)
    live = (~goal) & (v < BIG / 2)
    return pi * live[:, None].to(pi.dtype)


class _SoftValues(torch.autograd.Function):
    """Soft values with the implicit (fixed-point) gradient; see the module doc."""

    @staticmethod
    def forward(
        ctx: Any, cost: torch.Tensor, goal: torch.Tensor, temperature: float, iters: int, tol: float
    ) -> torch.Tensor:
        v, _ = iterate_values(cost, goal, temperature=temperature, iters=iters, tol=tol)
        with torch.no_grad():
            pi = policy(cost, v, goal, temperature)
        ctx.save_for_backward(pi)
        ctx.iters, ctx.tol = iters, tol
        return v

    @staticmethod
    def backward(ctx: Any, grad_v: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        (pi,) = ctx.saved_tensors
        lam = grad_v
        with torch.no_grad():
            for _ in range(ctx.iters):
                new = grad_v + push(pi * lam[:, None])
                moved = float((new - lam).abs().max()) if new.numel() else 0.0
                lam = new
                if moved < ctx.tol * max(1.0, float(lam.abs().max())):
                    break
            grad_cost = lam[:, None] * pi
        return grad_cost, None, None, None, None


def soft_values(
    cost: torch.Tensor,
    goal: torch.Tensor,
    *,
    temperature: float = 1.0,
    iters: int,
    tol: float = 1e-4,
) -> torch.Tensor:
    """Return the soft values V[G, R, C] of ``cost[G, 8, R, C]`` (``BIG`` where a move is not
    allowed) towards the goals ``goal[G, R, C]``, differentiable in ``cost`` (implicit
    gradient at the fixed point). ``BIG`` where the goal cannot be reached."""
    out: torch.Tensor = _SoftValues.apply(cost, goal, temperature, iters, tol)
    return out


def action_logits(
    cost: torch.Tensor,
    v: torch.Tensor,
    which: torch.Tensor,
    row: torch.Tensor,
    col: torch.Tensor,
    *,
    temperature: float = 1.0,
) -> torch.Tensor:
    """Return [n, 8]: the policy's logits ``-(c(s, a) + V(s + a)) / T`` at the states (group
    ``which``, cell ``row``/``col``); -inf for moves that are not allowed."""
    steps = torch.as_tensor(DIRECTION_OFFSETS, dtype=torch.long)
    p = functional.pad(v, (1, 1, 1, 1), value=BIG)
    nr = row[:, None] + 1 + steps[None, :, 0]
    nc = col[:, None] + 1 + steps[None, :, 1]
    q = cost[which, :, row, col] + p[which[:, None], nr, nc]
    return torch.where(q < BIG / 2, -q / temperature, torch.full_like(q, float("-inf")))


# --- hard values: what a router on the learned costs does -------------------------------------


def rank_actions(
    costs: np.ndarray,
    day: np.ndarray,
    slot: np.ndarray,
    row: np.ndarray,
    col: np.ndarray,
    dest: np.ndarray,
    k: int,
) -> np.ndarray:
    """Return [n, k]: at each state the ``k`` actions of least (move cost + cost to go) on
    ``costs[day, slot]`` ([day, slot, 8, R, C]; ``BIG`` or more: no move), best first; ties
    keep the direction order (``graph.rank_actions`` on the grid)."""
    rows, cols = costs.shape[-2:]
    usable = np.where(costs < BIG / 2, costs, np.inf)
    node = row * cols + col
    return rank_actions_on(grid_graph(rows, cols), usable, day, slot, node, dest, k)
