"""Neural forecasters (PyTorch): the paper's LSTM and a ConvLSTM, with one training loop.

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
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cabbie.forecast.data import Scaler, history, recent
from cabbie.forecast.models import FloatArray, Presets, fallback

Progress = Callable[[int, int, float], None]  # (epoch, epochs, validation loss)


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


def masked_rmse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Return the RMSE over the entries where ``mask`` is true (0 if there are none)."""
    n = mask.sum()
    err = torch.where(mask, pred - target, torch.zeros_like(pred))
    return torch.sqrt((err**2).sum() / n.clamp(min=1))


@dataclass
class NeuralForecaster:
    """``lstm`` or ``convlstm``; hyperparameters from a :class:`Presets`."""

    name: str
    preset: Presets
    m: int = 4
    checkpoint: Path | None = None  # written every epoch; ``resume`` continues from it
    resume: bool = False
    progress: Progress | None = None
    scaler_: Scaler | None = None
    net_: nn.Module | None = None
    log_: list[dict[str, float]] = field(default_factory=list)

    # ------------------------------------------------------------------ data
    def _tensors(self, z: FloatArray, days: list[int]) -> tuple[torch.Tensor, ...]:
        """Return (x [n, T, 8, R, C], ha [n, 8, R, C], y, mask) for every slot of ``days``."""
        assert self.scaler_ is not None
        s = z.shape[1]
        h = self.scaler_.filled(history(z, days, self.m), slice(None))  # [n_d, m, S, 8, R, C]
        steps = [np.moveaxis(h, 1, 2)]  # [n_d, S, m, 8, R, C]
        if self.preset.recent:
            rec = recent(z, days, self.preset.recent)  # [n_d, S, k, 8, R, C]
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
        if self.name == "lstm":
            return LSTMNet(int(np.prod(z.shape[2:])), self.preset)
        return ConvLSTMNet(z.shape[2], self.preset)

    def _forward(self, x: torch.Tensor, ha: torch.Tensor) -> torch.Tensor:
        assert self.net_ is not None
        out = self.net_(x)
        return out + ha if self.preset.residual else out

    # ------------------------------------------------------------------ fit / predict
    def fit(self, ttm: FloatArray, fit_days: list[int], val_days: list[int]) -> NeuralForecaster:
        p = self.preset
        torch.manual_seed(p.seed)
        rng = np.random.default_rng(p.seed)
        self.scaler_ = Scaler.fit(ttm, fit_days)
        z = self.scaler_.transform(ttm)
        x, ha, y, mask = self._tensors(z, fit_days)
        xv, hav, yv, mv = self._tensors(z, val_days) if val_days else (x, ha, y, mask)
        self.net_ = self._net(z)
        opt: torch.optim.Optimizer = (
            torch.optim.SGD(self.net_.parameters(), lr=p.lr)
            if p.optimizer == "sgd"
            else torch.optim.Adam(self.net_.parameters(), lr=p.lr)
        )
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=p.decay)
        start, best, best_state, stale = 0, np.inf, copy.deepcopy(self.net_.state_dict()), 0
        if self.resume and self.checkpoint is not None and self.checkpoint.exists():
            ck = torch.load(self.checkpoint, weights_only=False)
            self.net_.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optim"])
            sched.load_state_dict(ck["sched"])
            start, best, best_state, stale, self.log_ = (
                ck["epoch"] + 1,
                ck["best"],
                ck["best_state"],
                ck["stale"],
                ck["log"],
            )
        for epoch in range(start, p.epochs):
            if stale >= p.patience:
                break
            t0 = time.perf_counter()
            self.net_.train()
            order = rng.permutation(len(x))
            losses = []
            for i in range(0, len(order), p.batch):
                b = torch.from_numpy(order[i : i + p.batch])
                loss = masked_rmse(self._forward(x[b], ha[b]), y[b], mask[b])
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.item())
            sched.step()
            val = self._loss(xv, hav, yv, mv)
            if val < best:
                best, best_state, stale = val, copy.deepcopy(self.net_.state_dict()), 0
            else:
                stale += 1
            self.log_.append(
                {
                    "epoch": epoch,
                    "train_rmse": float(np.mean(losses)),
                    "val_rmse": val,
                    "seconds": time.perf_counter() - t0,
                }
            )
            if self.checkpoint is not None:
                self._save_checkpoint(epoch, opt, sched, best, best_state, stale)
            if self.progress:
                self.progress(epoch + 1, p.epochs, val)
        self.net_.load_state_dict(best_state)
        return self

    def _loss(self, x: torch.Tensor, ha: torch.Tensor, y: torch.Tensor, m: torch.Tensor) -> float:
        assert self.net_ is not None
        self.net_.eval()
        with torch.no_grad():
            sq, n = 0.0, 0
            for i in range(0, len(x), 64):
                err = torch.where(
                    m[i : i + 64], self._forward(x[i : i + 64], ha[i : i + 64]) - y[i : i + 64], 0.0
                )
                sq += float((err**2).sum())
                n += int(m[i : i + 64].sum())
        return float(np.sqrt(sq / max(n, 1)))

    def _save_checkpoint(
        self,
        epoch: int,
        opt: torch.optim.Optimizer,
        sched: Any,
        best: float,
        best_state: dict[str, Any],
        stale: int,
    ) -> None:
        assert self.checkpoint is not None and self.net_ is not None
        self.checkpoint.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.checkpoint.with_name(f".{self.checkpoint.name}.tmp")
        torch.save(
            {
                "model": self.net_.state_dict(),
                "optim": opt.state_dict(),
                "sched": sched.state_dict(),
                "epoch": epoch,
                "best": best,
                "best_state": best_state,
                "stale": stale,
                "log": self.log_,
            },
            tmp,
        )
        tmp.replace(self.checkpoint)

    def predict(self, ttm: FloatArray, days: list[int]) -> FloatArray:
        assert self.scaler_ is not None and self.net_ is not None
        z = self.scaler_.transform(ttm)
        x, ha, _, _ = self._tensors(z, days)
        self.net_.eval()
        with torch.no_grad():
            out = torch.cat(
                [self._forward(x[i : i + 64], ha[i : i + 64]) for i in range(0, len(x), 64)]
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
        }

    def save(self, path: Path) -> None:
        """Write the weights and the scaler (torch format) to ``path``."""
        assert self.net_ is not None and self.scaler_ is not None
        tmp = path.with_name(f".{path.name}.tmp")
        torch.save(
            {
                "model": self.net_.state_dict(),
                "state": self.state(),
                "scaler": {
                    "mean": self.scaler_.mean_,
                    "std": self.scaler_.std_,
                    "climatology": self.scaler_.climatology_,
                },
            },
            tmp,
        )
        tmp.replace(path)

    def write_log(self, path: Path) -> None:
        """Write the training log as CSV."""
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=["epoch", "train_rmse", "val_rmse", "seconds"])
            w.writeheader()
            w.writerows(self.log_)
