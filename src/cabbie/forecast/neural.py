"""Neural forecasters (PyTorch): the paper's LSTM, a ConvLSTM (grid) and a diffusion GRU
(roads: DCRNN-style, over the road graph), with one training loop.

Input of a sample (target day j, slot s): the scaled maps of slot s on days j-m .. j-1 and, with
``recent = k``, of slots s-k .. s-1 of day j, as a sequence of T = m + k steps (blanks filled
with the fitting days' climatology). Output: the scaled map of (j, s); with ``residual`` the
network predicts the deviation from the mean of the m history maps (the HA baseline), which is
what lets a small network beat history instead of relearning it. Loss: RMSE over the observed
entries of the target only (blanks never count as 0).
"""

from __future__ import annotations

import copy
import csv
import itertools
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cabbie.forecast.data import ForecastDataError, Scaler, history, recent
from cabbie.forecast.models import SCALER_KEYS, FloatArray, Hooks, fallback, horizon_of
from cabbie.forecast.settings import GRAPH_MODELS, ForecastSettings, Presets
from cabbie.forecast.store import (
    CONFIG,
    WEIGHTS,
    CheckpointError,
    load_torch,
    read_arrays,
    read_config,
    refused,
    save_model,
    save_torch,
)
from cabbie.progress import Progress
from cabbie.run import HISTORY_DAYS, atomic_path

log = logging.getLogger(__name__)
#: Samples per forward pass when scoring or predicting (no gradients).
EVAL_BATCH = 64
LOG = "log.csv"
LOG_FIELDS = ("epoch", "train_rmse", "val_rmse", "seconds")
CHECKPOINT_KEYS = ("model", "optim", "sched", "epoch", "best", "best_state", "stale", "log")


class LSTMNet(nn.Module):
    """Two LSTM layers over the sequence of flattened 8XY maps, then fully connected layers."""

    def __init__(self, n_features: int, p: Presets) -> None:
        super().__init__()
        self.lstm = nn.LSTM(n_features, p.hidden, num_layers=p.layers, batch_first=True)
        sizes = [p.hidden, *p.fc]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(sizes[-1], n_features))
        self.head = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [batch, T, 8, R, C] -> [batch, 8, R, C]
        b, t = x.shape[:2]
        out, _ = self.lstm(x.reshape(b, t, -1))  # [batch, T, hidden]
        return self.head(out[:, -1]).reshape(b, *x.shape[2:])


class ConvLSTMNet(nn.Module):
    """A ConvLSTM (Shi et al. 2015) over the sequence of 8 x R x C maps: keeps the spatial
    structure the flattening LSTM loses (the paper's stated future work)."""

    def __init__(self, channels: int, p: Presets) -> None:
        super().__init__()
        self.hidden = p.conv_hidden
        self.gates = nn.Conv2d(channels + self.hidden, 4 * self.hidden, kernel_size=3, padding=1)
        self.out = nn.Conv2d(self.hidden, channels, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _, r, c = x.shape
        h = x.new_zeros(b, self.hidden, r, c)
        cell = torch.zeros_like(h)
        for k in range(t):
            i, f, o, g = self.gates(torch.cat([x[:, k], h], dim=1)).chunk(4, dim=1)
            cell = torch.sigmoid(f) * cell + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(cell)
        return self.out(h)


#: Random-walk steps of the diffusion convolution, each way (DCRNN's K; they use 2).
DIFFUSION_STEPS = 2
#: The diffusion GRU's learning rate over the preset's: its few weights, each shared by every
#: segment, move ~10x slower per step than the LSTM's wide head at the same rate (DCRNN
#: trains with 1e-2).
GRAPH_LR_SCALE = 10.0


def random_walks(adjacency: np.ndarray, n: int) -> list[torch.Tensor]:
    """Return the downstream and upstream random-walk matrices of a graph of ``n`` nodes with
    links ``adjacency`` [2, L] (a -> b), as sparse [n, n] tensors: row b of the downstream one
    averages b's predecessors (traffic of the edges that feed b), the upstream one b's
    successors (queues spill back against the flow)."""
    src, dst = (torch.from_numpy(np.asarray(a, dtype=np.int64)) for a in adjacency)
    walks = []
    for rows, cols in ((dst, src), (src, dst)):
        deg = torch.bincount(rows, minlength=n).clamp(min=1).to(torch.float32)
        vals = 1.0 / deg[rows]
        index = torch.stack([rows, cols])
        walk = torch.sparse_coo_tensor(index, vals, (n, n), check_invariants=True)
        walks.append(walk.coalesce())
    return walks


class DiffusionConv(nn.Module):
    """x [batch, n, c_in] -> [batch, n, c_out]: a linear map of x and of its 1..K steps of
    diffusion along each random walk (Li et al. 2018, eq. 2)."""

    def __init__(self, walks: list[torch.Tensor], c_in: int, c_out: int) -> None:
        super().__init__()
        self.walks = walks
        self.lin = nn.Linear(c_in * (1 + DIFFUSION_STEPS * len(walks)), c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        flat = x.permute(1, 0, 2).reshape(n, b * c)  # [n, batch * c]
        feats = [flat]
        for walk in self.walks:
            h = flat
            for _ in range(DIFFUSION_STEPS):
                h = torch.sparse.mm(walk, h)
                feats.append(h)
        z = torch.stack(feats, dim=-1).reshape(n, b, c * len(feats)).permute(1, 0, 2)
        return self.lin(z)


class DiffusionGRUNet(nn.Module):
    """A DCRNN-style encoder (Li et al. 2018): a GRU per road segment whose gates are diffusion
    convolutions over the road graph's line graph, run over the sequence of edge vectors; a
    per-segment linear read-out of the last state. What the flattening LSTM cannot see: that
    a segment's neighbours up- and downstream share its congestion."""

    def __init__(self, adjacency: np.ndarray, n_edges: int, p: Presets) -> None:
        super().__init__()
        self.hidden = p.conv_hidden
        walks = random_walks(adjacency, n_edges)
        self.gates = DiffusionConv(walks, 1 + self.hidden, 2 * self.hidden)
        self.cand = DiffusionConv(walks, 1 + self.hidden, self.hidden)
        self.out = nn.Linear(self.hidden, 1)
        # Untrained, it forecasts no deviation: with ``residual`` it starts as the HA baseline.
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [batch, T, E] -> [batch, E]
        b, t, n = x.shape
        h = x.new_zeros(b, n, self.hidden)
        for k in range(t):
            xk = x[:, k, :, None]
            r, u = torch.sigmoid(self.gates(torch.cat([xk, h], dim=-1))).chunk(2, dim=-1)
            c = torch.tanh(self.cand(torch.cat([xk, r * h], dim=-1)))
            h = u * h + (1 - u) * c
        return self.out(h)[..., 0]


def masked_rmse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Return the RMSE over the entries where ``mask`` is true (0 if there are none)."""
    n = mask.sum()
    err = torch.where(mask, pred - target, torch.zeros_like(pred))
    return torch.sqrt((err**2).sum() / n.clamp(min=1))


@dataclass
class TrainState:
    """Where a training stands: the next epoch, the best validation loss so far and its weights,
    and how many epochs in a row have not improved on it."""

    best_state: dict[str, Any]
    start: int = 0
    best: float = np.inf
    stale: int = 0


@dataclass
class NeuralForecaster:
    """``lstm``, ``convlstm`` (grid) or ``dcrnn`` (roads, over ``adjacency``); hyperparameters
    from a :class:`Presets`."""

    name: str
    preset: Presets
    m: int = HISTORY_DAYS
    checkpoint: Path | None = None  # written every epoch; ``resume`` continues from it
    resume: bool = False
    progress: Progress | None = None  # ("<name> epochs", epoch, epochs)
    adjacency: np.ndarray | None = None  # [2, L] edge links (dcrnn's graph), saved with it
    horizon: int = 1  # slots ahead: today's slots up to s - horizon are known
    scaler_: Scaler | None = None
    net_: nn.Module | None = None
    log_: list[dict[str, float]] = field(default_factory=list)

    @classmethod
    def create(cls, name: str, settings: ForecastSettings, hooks: Hooks) -> NeuralForecaster:
        return cls(
            name,
            settings.presets(),
            m=settings.m,
            checkpoint=hooks.checkpoint,
            resume=hooks.resume,
            progress=hooks.progress,
            adjacency=hooks.adjacency if name in GRAPH_MODELS else None,
            horizon=settings.horizon,
        )

    def config(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "m": self.m,
            "preset": asdict(self.preset),
            **horizon_of(self.horizon),
        }

    # ------------------------------------------------------------------ data
    def _tensors(self, z: FloatArray, days: list[int]) -> tuple[torch.Tensor, ...]:
        """Return (x [n, T, 8, R, C], ha [n, 8, R, C], y, mask) for every slot of ``days``."""
        assert self.scaler_ is not None
        s = z.shape[1]
        h = self.scaler_.filled(history(z, days, self.m), slice(None))  # [n_d, m, S, 8, R, C]
        steps = [np.moveaxis(h, 1, 2)]  # [n_d, S, m, 8, R, C]
        if self.preset.recent:
            rec = recent(z, days, self.preset.recent, self.horizon)  # [n_d, S, k, 8, R, C]
            clim = self.scaler_.climatology_[None, :, None]
            steps.append(np.where(np.isfinite(rec), rec, clim))
        x = np.concatenate(steps, axis=2).reshape(len(days) * s, -1, *z.shape[2:])
        ha = steps[0].mean(axis=2).reshape(len(days) * s, *z.shape[2:])
        y = z[list(days)].reshape(len(days) * s, *z.shape[2:])
        mask = np.isfinite(y)
        return (
            torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)),
            torch.from_numpy(ha.astype(np.float32)),
            torch.from_numpy(np.nan_to_num(y).astype(np.float32)),
            torch.from_numpy(mask),
        )

    def _net(self, z: FloatArray) -> nn.Module:
        """Return an untrained network for maps shaped like ``z`` [day, slot, dir, row, col]."""
        if self.name == "lstm":
            return LSTMNet(int(np.prod(z.shape[2:])), self.preset)
        if self.name in GRAPH_MODELS:
            if self.adjacency is None or z.ndim != 3:
                raise ForecastDataError(f"{self.name} forecasts road segments: needs the roads")
            return DiffusionGRUNet(self.adjacency, z.shape[2], self.preset)
        return ConvLSTMNet(z.shape[2], self.preset)

    def _forward(self, x: torch.Tensor, ha: torch.Tensor) -> torch.Tensor:
        assert self.net_ is not None
        out = self.net_(x)
        return out + ha if self.preset.residual else out

    def _optimizer(self) -> torch.optim.Optimizer:
        assert self.net_ is not None
        p = self.preset
        lr = p.lr * (GRAPH_LR_SCALE if self.name in GRAPH_MODELS else 1.0)
        if p.optimizer == "sgd":
            return torch.optim.SGD(self.net_.parameters(), lr=lr)
        return torch.optim.Adam(self.net_.parameters(), lr=lr)

    # ------------------------------------------------------------------ fit / predict
    def fit(self, ttm: FloatArray, fit_days: list[int], val_days: list[int]) -> NeuralForecaster:
        p = self.preset
        torch.manual_seed(p.seed)
        rng = np.random.default_rng(p.seed)
        self.scaler_ = Scaler.fit(ttm, fit_days)
        z = self.scaler_.transform(ttm)
        train = self._tensors(z, fit_days)
        val = self._tensors(z, val_days) if val_days else train
        self.net_ = self._net(z)
        opt = self._optimizer()
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=p.decay)
        t = TrainState(copy.deepcopy(self.net_.state_dict()))
        if self.resume and self.checkpoint is not None and self.checkpoint.exists():
            t = self._restore(self.checkpoint, opt, sched, rng)
        for epoch in range(t.start, p.epochs):
            if t.stale >= p.patience:
                break
            self._epoch(epoch, train, val, opt, sched, rng, t)
            if self.checkpoint is not None:
                self._save_checkpoint(self.checkpoint, epoch, opt, sched, rng, t)
            if self.progress:
                self.progress(f"{self.name} epochs", epoch + 1, p.epochs)
        self.net_.load_state_dict(t.best_state)
        return self

    def _epoch(
        self,
        epoch: int,
        train: tuple[torch.Tensor, ...],
        val: tuple[torch.Tensor, ...],
        opt: torch.optim.Optimizer,
        sched: Any,
        rng: np.random.Generator,
        t: TrainState,
    ) -> None:
        """Train one epoch on shuffled mini-batches, score it on ``val``, keep the best."""
        assert self.net_ is not None
        t0 = time.perf_counter()
        x, ha, y, mask = train
        self.net_.train()
        order = rng.permutation(len(x))
        losses = []
        for i in range(0, len(order), self.preset.batch):
            b = torch.from_numpy(order[i : i + self.preset.batch])
            loss = masked_rmse(self._forward(x[b], ha[b]), y[b], mask[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        sched.step()
        v = self._loss(*val)
        if v < t.best:
            t.best, t.best_state, t.stale = v, copy.deepcopy(self.net_.state_dict()), 0
        else:
            t.stale += 1
        row = {
            "epoch": epoch,
            "train_rmse": float(np.mean(losses)),
            "val_rmse": v,
            "seconds": time.perf_counter() - t0,
        }
        self.log_.append(row)
        log.info(
            "%s epoch %d: train RMSE %.4f, validation RMSE %.4f",
            self.name,
            epoch,
            row["train_rmse"],
            v,
        )

    def _loss(self, x: torch.Tensor, ha: torch.Tensor, y: torch.Tensor, m: torch.Tensor) -> float:
        assert self.net_ is not None
        self.net_.eval()
        n_b = EVAL_BATCH
        with torch.no_grad():
            sq, n = 0.0, 0
            for i in range(0, len(x), n_b):
                err = torch.where(
                    m[i : i + n_b],
                    self._forward(x[i : i + n_b], ha[i : i + n_b]) - y[i : i + n_b],
                    0.0,
                )
                sq += float((err**2).sum())
                n += int(m[i : i + n_b].sum())
        return float(np.sqrt(sq / max(n, 1)))

    def _save_checkpoint(
        self,
        path: Path,
        epoch: int,
        opt: torch.optim.Optimizer,
        sched: Any,
        rng: np.random.Generator,
        t: TrainState,
    ) -> None:
        """Write everything a resumed fit needs (tensors, numbers, lists and dicts only)."""
        assert self.net_ is not None
        save_torch(
            path,
            {
                "model": self.net_.state_dict(),
                "optim": opt.state_dict(),
                "sched": sched.state_dict(),
                "epoch": epoch,
                "best": t.best,
                "best_state": t.best_state,
                "stale": t.stale,
                "log": self.log_,
                "rng": rng.bit_generator.state,
            },
        )

    def _restore(
        self, path: Path, opt: torch.optim.Optimizer, sched: Any, rng: np.random.Generator
    ) -> TrainState:
        """Load the checkpoint at ``path`` (safely) into the network, optimiser, schedule and
        shuffling RNG; return where the training stood."""
        assert self.net_ is not None
        ck = load_torch(path, CHECKPOINT_KEYS)
        try:
            self.net_.load_state_dict(ck["best_state"])  # checks the best weights fit, too
            self.net_.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optim"])
            sched.load_state_dict(ck["sched"])
            if "rng" in ck:
                rng.bit_generator.state = ck["rng"]
            self.log_ = list(ck["log"])
            return TrainState(ck["best_state"], int(ck["epoch"]) + 1, ck["best"], int(ck["stale"]))
        except (RuntimeError, ValueError, TypeError, KeyError) as exc:
            raise CheckpointError(
                f"{path}: a checkpoint of another model or settings; delete it or run without "
                f"--resume ({str(exc).strip().splitlines()[0][:200]})"
            ) from exc

    def predict(self, ttm: FloatArray, days: list[int]) -> FloatArray:
        assert self.scaler_ is not None and self.net_ is not None
        z = self.scaler_.transform(ttm)
        x, ha, _, _ = self._tensors(z, days)
        self.net_.eval()
        n_b = EVAL_BATCH
        with torch.no_grad():
            out = torch.cat(
                [self._forward(x[i : i + n_b], ha[i : i + n_b]) for i in range(0, len(x), n_b)]
            )
        pred = self.scaler_.inverse(out.numpy().reshape(len(days), *ttm.shape[1:]))
        return fallback(pred, self.scaler_)

    def state(self) -> dict[str, Any]:
        n = sum(p.numel() for p in self.net_.parameters()) if self.net_ is not None else 0
        return {
            "name": self.name,
            "m": self.m,
            "preset": asdict(self.preset),
            "parameters": n,
            "epochs_run": len(self.log_),
            **horizon_of(self.horizon),
        }

    # ------------------------------------------------------------------ save / load
    def save(self, folder: Path) -> None:
        """Write model.json, the scaler (model.npz), the weights (model.pt) and log.csv."""
        assert self.net_ is not None and self.scaler_ is not None
        graph = {} if self.adjacency is None else {"adjacency": self.adjacency}
        save_model(folder, self.config(), {**self.scaler_.arrays(), **graph})
        save_torch(folder / WEIGHTS, {"model": self.net_.state_dict(), "log": self.log_})
        self.write_log(folder / LOG)

    @classmethod
    def load(cls, folder: Path) -> NeuralForecaster:
        c = read_config(folder, ("name", "m", "preset"))
        try:
            model = cls(
                str(c["name"]),
                Presets.from_dict(c["preset"]),
                m=int(c["m"]),
                horizon=int(c.get("horizon", 1)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise refused(folder / CONFIG, exc) from exc
        graph = ("adjacency",) if model.name in GRAPH_MODELS else ()
        arrays = read_arrays(folder, SCALER_KEYS + graph)
        model.scaler_ = Scaler.from_arrays(arrays)
        model.adjacency = arrays.get("adjacency")
        model.net_ = model._net(model.scaler_.climatology_[None])
        w = load_torch(folder / WEIGHTS, ("model", "log"))
        try:
            model.net_.load_state_dict(w["model"])
        except (RuntimeError, ValueError, TypeError) as exc:
            raise refused(folder / WEIGHTS, exc) from exc
        model.log_ = list(w["log"])
        return model

    def write_log(self, path: Path) -> None:
        """Write the training log as CSV (atomically)."""
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(LOG_FIELDS))
            w.writeheader()
            w.writerows(self.log_)
