"""The MaxEnt IRL route model: settings, learned move costs and their safe storage.

A move (direction d, cell r, c) in a slot costs, in nats (units of the soft-min temperature):

    base = t / (temperature * typical_s) * exp(log_scale)
    z    = isp(max(base - min_cost, eps)) + w_log * log(t / typical_s) + w_blank * blank
           + w_dir[d] + bias[d, r, c]
    cost = min_cost + softplus(z)

``t``: the move's time on the current map known when the slot begins (the last complete
slot's GPS map, blanks filled as every router sees them: ``maps.fill_blanks``); ``blank``: 1
where that map had no entry; ``typical_s``: the fitting days' median move time; ``isp`` the
inverse of softplus. At initialisation (every parameter 0) the cost is exactly ``base``, the
traverse time in units of ``temperature * typical_s`` (clipped below at ``min_cost``, which
only moves faster than ``min_cost * temperature * typical_s`` seconds feel), so the start
routes like Dijkstra on the current map. ``log_scale`` learns the temperature (how sharply the
drivers prefer the faster route), ``w_log`` bends the time scale, ``w_blank`` prices what the
map does not show, ``w_dir`` the directions, and ``bias`` (Gaussian prior ``bias_sd``) the
road structure the demonstrations reveal (a cheap-looking cell the drivers never cross).
``min_cost > ln 8`` keeps the soft values finite (:mod:`cabbie.vin.values`).

Weights are stored as a plain .npz read with ``allow_pickle=False`` beside a JSON config:
nothing loaded can run code.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from cabbie.errors import CabbieError
from cabbie.run import write_npz
from cabbie.specs import MAXENT
from cabbie.vin.values import BIG, above_floor

#: The method's name in ROUTERS, results.json and RUN/maxent/<name> (``specs.MAXENT``).
METHOD = MAXENT
LABEL = "MaxEnt IRL"
_EPS = 1e-2  # the smallest argument of the inverse softplus (nats)


class MaxEntError(CabbieError):
    """A MaxEnt IRL setting or file that cannot be used (the message names it)."""


@dataclass(frozen=True)
class MaxEntConfig:
    """Training settings of the MaxEnt IRL baseline (validated: a bad one is a MaxEntError)."""

    epochs: int = 5
    lr: float = 0.05  # Adam
    batch: int = 512  # demonstrations per mini-batch (whole (day, slot, destination) groups)
    max_train_demos: int | None = 30_000  # per epoch, whole groups drawn at random; None: all
    max_eval_demos: int | None = 10_000  # validation demonstrations that pick the epoch
    temperature: float = 0.1  # seconds per nat at the start, as a share of the typical move time
    margin: float = 0.25  # the smallest move cost is ln 8 + margin nats
    bias_sd: float = 1.0  # the Gaussian prior of the per-(direction, cell) biases, nats
    iters: int | None = None  # most soft backups (None: 2 x Grid.step_cap)
    tol: float = 1e-3  # nats: soft value iteration stops once no value moves more
    seed: int = 0

    def __post_init__(self) -> None:
        checks = [
            (self.epochs >= 1, f"epochs {self.epochs}: need at least 1"),
            (self.lr > 0, f"lr {self.lr}: must be > 0"),
            (self.batch >= 1, f"batch {self.batch}: need at least 1"),
            (self.max_train_demos is None or self.max_train_demos >= 1, "max_train_demos < 1"),
            (self.max_eval_demos is None or self.max_eval_demos >= 1, "max_eval_demos < 1"),
            (self.temperature > 0, f"temperature {self.temperature}: must be > 0"),
            (self.margin > 0, f"margin {self.margin}: must be > 0 (soft values must converge)"),
            (self.bias_sd > 0, f"bias_sd {self.bias_sd}: must be > 0"),
            (self.iters is None or self.iters >= 1, f"iters {self.iters}: need at least 1"),
            (self.tol > 0, f"tol {self.tol}: must be > 0"),
        ]
        bad = [msg for ok, msg in checks if not ok]
        if bad:
            raise MaxEntError("maxent settings: " + "; ".join(bad))

    @property
    def min_cost(self) -> float:
        """Return the smallest move cost, nats (above ln 8: the soft values stay finite)."""
        return math.log(8.0) + self.margin

    def max_iters(self, step_cap: int) -> int:
        """Return the most soft backups on a grid of ``Grid.step_cap`` ``step_cap``."""
        return self.iters if self.iters is not None else 2 * step_cap

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MaxEntConfig:
        """Return the config of :func:`dataclasses.asdict` output; MaxEntError if it is not."""
        try:
            return cls(**d)
        except TypeError as exc:
            raise MaxEntError(f"not a maxent config ({exc})") from None


class MaxEntCost(nn.Module):
    """Learned positive move costs (nats) of a current map; see the module doc."""

    def __init__(self, rows: int, cols: int, typical_s: float, cfg: MaxEntConfig) -> None:
        super().__init__()
        if not (math.isfinite(typical_s) and typical_s > 0):
            raise MaxEntError(f"typical move time {typical_s}: must be a positive number")
        self.typical_s = float(typical_s)
        self.scale_s = cfg.temperature * self.typical_s
        self.min_cost = cfg.min_cost
        self.bias_sd = cfg.bias_sd
        self.log_scale = nn.Parameter(torch.zeros(()))
        self.w_log = nn.Parameter(torch.zeros(()))
        self.w_blank = nn.Parameter(torch.zeros(()))
        self.w_dir = nn.Parameter(torch.zeros(8))
        self.bias = nn.Parameter(torch.zeros(8, rows, cols))

    def forward(self, t: torch.Tensor, blank: torch.Tensor) -> torch.Tensor:
        """Return costs [n, 8, R, C] (nats; ``BIG`` where ``t`` is not finite: no move) of the
        maps' move times ``t[n, 8, R, C]`` (seconds) and blank flags ``blank[n, 8, R, C]``."""
        ok = torch.isfinite(t)
        ts = torch.where(ok, t, torch.full_like(t, self.typical_s)).clamp(min=1.0)
        base = ts / self.scale_s * torch.exp(self.log_scale)
        z = (
            above_floor(base, self.min_cost, _EPS)
            + self.w_log * torch.log(ts / self.typical_s)
            + self.w_blank * blank
            + self.w_dir.view(8, 1, 1)
            + self.bias
        )
        cost = self.min_cost + functional.softplus(z)
        return torch.where(ok, cost, torch.full_like(cost, BIG))

    def prior(self, n_demos: int) -> torch.Tensor:
        """Return the biases' Gaussian prior per demonstration (added to the mean NLL)."""
        return (self.bias**2).sum() / (2 * self.bias_sd**2 * max(n_demos, 1))


def save_weights(model: MaxEntCost, path: Path) -> None:
    """Write the model's parameters to ``path`` as a plain .npz (atomically)."""
    arrays = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}
    write_npz(path, **arrays)


def read_weights(path: Path) -> dict[str, np.ndarray]:
    """Return the arrays of a weights file; MaxEntError for anything but a plain numeric .npz
    (a pickle, an object array, a damaged file), which is never executed."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise MaxEntError(f"{path}: not a weights archive (.npz); refusing to load it")
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise MaxEntError(f"{path}: missing; train the model with `cabbie maxent`") from None
    except AttributeError:
        raise MaxEntError(f"{path}: not a weights archive (.npz); refusing to load it") from None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise MaxEntError(
            f"{path}: not a plain numeric weights file ({exc}); refusing to load it"
        ) from None
    for k, a in arrays.items():
        if a.dtype.kind != "f":
            raise MaxEntError(f"{path}: entry {k!r} is {a.dtype}, not floating point")
    return arrays


def load_weights(model: MaxEntCost, path: Path) -> MaxEntCost:
    """Load ``path`` (:func:`save_weights`) into ``model``; MaxEntError if it does not fit."""
    arrays = read_weights(path)
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    have = {k: tuple(a.shape) for k, a in arrays.items()}
    if have != want:
        raise MaxEntError(f"{path}: holds {have}, the model needs {want}")
    model.load_state_dict({k: torch.from_numpy(a.astype(np.float32)) for k, a in arrays.items()})
    return model
