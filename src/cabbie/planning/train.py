"""``cabbie train``: imitate the drivers' moves with a SimpleVIN or a DoubleVIN.

A training triad (the paper's Algorithm 2) is (current reward map, predicted reward map, state,
action) built from demos.parquet, RUN/ttm.npz and RUN/forecast/<model>/forecast.npz (the
out-of-sample forecast of the same day and slot). The current map is the last complete slot's
(what is known when the slot begins; the slot's own map contains the imitated trips). Days
keep the forecast's roles: demonstrations of fitting days train, of validation days select the
epoch, of test days are scored.

Efficiency: demonstrations are grouped by (day, slot, destination); a mini-batch is a set of
whole groups, value iteration runs once per group and its Q maps are read out at all the group's
states (``bench/vin.py`` measures this against one VI per state).

Writes RUN/vin/<name>/: model.pt, config.json, log.csv, metrics.json (top-1 / top-2 accuracy on
validation and test demonstrations; success rate of planned routes on test trips).
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import torch
from torch import nn

from cabbie.artifacts import RunError, write_json
from cabbie.planning.vin import DoubleVIN, SimpleVIN, VINConfig, action_mask, gather_logits
from cabbie.traffic import RewardTransform, TrafficMaps

Progress = Callable[[str, int, int], None]
DEST_REWARD = 10.0


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (paper Table III: 200 epochs, batch 64, learning rate 0.001)."""

    vin: VINConfig = field(default_factory=VINConfig)
    epochs: int = 200
    batch: int = 64  # demonstrations per mini-batch (made of whole (day, slot, dest) groups)
    lr: float = 1e-3
    max_train_demos: int | None = None  # subsample per epoch (the fast preset)
    seed: int = 0


PRESETS = {
    "paper": TrainConfig(),
    "fast": TrainConfig(vin=VINConfig(k=20), epochs=4, batch=256, lr=3e-3, max_train_demos=60_000),
}


@dataclass
class Triads:
    """Everything needed to build mini-batches: rewards per (day, slot) and the demo table."""

    r_cur: torch.Tensor  # [day, slot, 8, R, C]
    r_pred: torch.Tensor | None
    allowed: torch.Tensor  # [8, R, C]
    day: np.ndarray
    slot: np.ndarray
    row: np.ndarray
    col: np.ndarray
    dest: np.ndarray  # node
    action: np.ndarray
    role: np.ndarray  # per day: fit / val / test / history


def load_triads(run: Path, forecast: str | None) -> Triads:
    """Return the reward maps and demonstrations of RUN (with the named forecast, if any)."""
    maps = TrafficMaps.load(run / "ttm.npz")
    fc_path = run / "forecast" / (forecast or "ha") / "forecast.npz"
    if not fc_path.exists():
        raise RunError(
            f"{fc_path} missing: run `cabbie forecast --run {run} --model "
            f"{forecast or 'ha'}` first (the split of days comes from it)"
        )
    fc = np.load(fc_path)
    role = fc["role"].astype(str)
    fit = np.flatnonzero(role == "fit")
    rt = RewardTransform(upper_quantile=0.99).fit(maps.ttm, fit)
    # The "current" map of slot s is the last complete slot, s - 1: at the start of slot s that
    # is what is known. The map of slot s itself is built from the very trips being imitated
    # (and their future), which would leak the answer (top-1 ~90% for a current-map-only VIN).
    known = np.full_like(maps.ttm, np.nan)
    known[:, 1:] = maps.ttm[:, :-1]
    r_cur = torch.from_numpy(rt.transform(known, maps.grid))
    r_pred = torch.from_numpy(rt.transform(fc["pred"], maps.grid)) if forecast else None
    demos = pq.read_table(run / "demos.parquet")
    day = maps.day_positions(demos["day"])
    cols = maps.grid.cols
    row, col = demos["row"].to_numpy().astype(np.int64), demos["col"].to_numpy().astype(np.int64)
    visited = np.zeros((maps.grid.rows, cols), dtype=bool)
    visited[row, col] = True
    visited[demos["dest_row"].to_numpy(), demos["dest_col"].to_numpy()] = True
    keep = day >= 0
    return Triads(
        r_cur=r_cur,
        r_pred=r_pred,
        allowed=action_mask(torch.from_numpy(visited)),
        day=day[keep],
        slot=demos["slot"].to_numpy().astype(np.int64)[keep],
        row=row[keep],
        col=col[keep],
        dest=(
            demos["dest_row"].to_numpy().astype(np.int64) * cols
            + demos["dest_col"].to_numpy().astype(np.int64)
        )[keep],
        action=demos["action"].to_numpy().astype(np.int64)[keep],
        role=role,
    )


def _inputs(
    t: Triads, day: np.ndarray, slot: np.ndarray, dest: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Return reward inputs [n, 9, R, C] (current, and predicted) for (day, slot, dest) keys."""
    rows, cols = t.r_cur.shape[-2:]
    goal = torch.zeros(len(day), 1, rows, cols)
    goal[
        torch.arange(len(day)), 0, torch.from_numpy(dest // cols), torch.from_numpy(dest % cols)
    ] = DEST_REWARD
    d, s = torch.from_numpy(day), torch.from_numpy(slot)
    cur = torch.cat([t.r_cur[d, s], goal], dim=1)
    pred = torch.cat([t.r_pred[d, s], goal], dim=1) if t.r_pred is not None else None
    return cur, pred


def grouped_batches(
    t: Triads, idx: np.ndarray, batch: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """Return mini-batches of demonstration indices made of whole (day, slot, dest) groups."""
    key = (t.day[idx] * 10_000 + t.slot[idx]) * 100_000 + t.dest[idx]
    order = np.argsort(key, kind="stable")
    idx, key = idx[order], key[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    groups = np.split(idx, starts[1:])
    rng.shuffle(groups)
    out, cur, n = [], [], 0
    for g in groups:
        cur.append(g)
        n += len(g)
        if n >= batch:
            out.append(np.concatenate(cur))
            cur, n = [], 0
    if cur:
        out.append(np.concatenate(cur))
    return out


def logits_for(model: nn.Module, t: Triads, idx: np.ndarray) -> torch.Tensor:
    """Return masked logits [len(idx), 8]: one value iteration per distinct group of ``idx``."""
    key = (t.day[idx] * 10_000 + t.slot[idx]) * 100_000 + t.dest[idx]
    _uniq, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    cur, pred = _inputs(t, t.day[idx][first], t.slot[idx][first], t.dest[idx][first])
    q = model(cur, pred, t.allowed)
    return gather_logits(
        q,
        torch.from_numpy(inverse),
        torch.from_numpy(t.row[idx]),
        torch.from_numpy(t.col[idx]),
        t.allowed,
    )


def accuracy(model: nn.Module, t: Triads, idx: np.ndarray, batch: int = 512) -> dict[str, float]:
    """Return top-1 and top-2 accuracy of the driver's action among the model's choices."""
    if not len(idx):
        return {"top1": float("nan"), "top2": float("nan"), "n": 0}
    model.eval()
    hit1 = hit2 = 0
    with torch.no_grad():
        for b in grouped_batches(t, idx, batch, np.random.default_rng(0)):
            top = logits_for(model, t, b).topk(2, dim=1).indices.numpy()
            a = t.action[b]
            hit1 += int((top[:, 0] == a).sum())
            hit2 += int(((top[:, 0] == a) | (top[:, 1] == a)).sum())
    return {"top1": hit1 / len(idx), "top2": hit2 / len(idx), "n": len(idx)}


def make_model(kind: str, cfg: VINConfig) -> nn.Module:
    """Return a SimpleVIN ('simple') or DoubleVIN ('double')."""
    if kind == "simple":
        return SimpleVIN(cfg)
    if kind == "double":
        return DoubleVIN(cfg)
    raise ValueError(f"--model {kind!r}: choose 'simple' or 'double'")


def train(
    run: Path,
    kind: str,
    *,
    forecast: str = "ha",
    preset: str = "fast",
    epochs: int | None = None,
    resume: bool = False,
    progress: Progress | None = None,
    name: str | None = None,
) -> dict[str, Any]:
    """Train a VIN on RUN's demonstrations; write RUN/vin/<name>/ and return its metrics."""
    if preset not in PRESETS:
        raise ValueError(f"--preset {preset!r}: choose one of {', '.join(PRESETS)}")
    cfg = PRESETS[preset] if epochs is None else replace(PRESETS[preset], epochs=epochs)
    name = name or (f"{forecast}-vin" if kind == "double" else "simple-vin")
    out = run / "vin" / name
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t = load_triads(run, forecast if kind == "double" else None)
    if kind == "simple":  # same days as the double model: the forecast's split
        t = replace(
            t, role=np.load(run / "forecast" / forecast / "forecast.npz")["role"].astype(str)
        )
    by_role = {r: np.flatnonzero(t.role[t.day] == r) for r in ("fit", "val", "test")}
    model = make_model(kind, cfg.vin)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ck = out / "checkpoint.pt"
    start, best, best_state, log = 0, -1.0, None, []
    if resume and ck.exists():
        state = torch.load(ck, weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        start, best, best_state, log = (
            state["epoch"] + 1,
            state["best"],
            state["best_state"],
            state["log"],
        )
        rng = np.random.default_rng(cfg.seed + start)
    loss_fn = nn.CrossEntropyLoss()
    for epoch in range(start, cfg.epochs):
        t0 = time.perf_counter()
        model.train()
        idx = by_role["fit"]
        if cfg.max_train_demos and len(idx) > cfg.max_train_demos:
            idx = rng.choice(idx, cfg.max_train_demos, replace=False)
        losses = []
        batches = grouped_batches(t, idx, cfg.batch, rng)
        for i, b in enumerate(batches):
            loss = loss_fn(logits_for(model, t, b), torch.from_numpy(t.action[b]))
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            if progress:
                progress(f"{name} epoch {epoch + 1}/{cfg.epochs}", i + 1, len(batches))
        val = accuracy(model, t, by_role["val"])
        log.append(
            {
                "epoch": epoch,
                "loss": float(np.mean(losses)),
                "val_top1": val["top1"],
                "val_top2": val["top2"],
                "seconds": time.perf_counter() - t0,
            }
        )
        if val["top1"] > best:
            best, best_state = val["top1"], {k: v.clone() for k, v in model.state_dict().items()}
        tmp = ck.with_name(f".{ck.name}.tmp")
        torch.save(
            {
                "model": model.state_dict(),
                "optim": opt.state_dict(),
                "epoch": epoch,
                "best": best,
                "best_state": best_state,
                "log": log,
            },
            tmp,
        )
        tmp.replace(ck)
    if best_state is not None:
        model.load_state_dict(best_state)
    metrics = {
        "model": kind,
        "forecast": forecast if kind == "double" else None,
        "preset": preset,
        "config": asdict(cfg),
        "val": accuracy(model, t, by_role["val"]),
        "test": accuracy(model, t, by_role["test"]),
        "val_routes": route_success(model, t, run, role="val"),
        "test_routes": route_success(model, t, run),
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    torch.save(model.state_dict(), out / "model.pt")
    write_json(out / "config.json", {"kind": kind, "forecast": forecast, **asdict(cfg)})
    with open(out / "log.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["epoch", "loss", "val_top1", "val_top2", "seconds"])
        w.writeheader()
        w.writerows(log)
    write_json(out / "metrics.json", metrics)
    _figure(model, t, run, out / "fig5.png")
    return metrics


def _figure(model: nn.Module, t: Triads, run: Path, path: Path) -> None:
    """Fig. 5 for the longest test-day trip."""
    from cabbie.planning.plots import fig5

    maps = TrafficMaps.load(run / "ttm.npz")
    trips = pq.read_table(run / "trips.parquet")
    day = maps.day_positions(trips["day"])
    test = np.flatnonzero((day >= 0) & (t.role[np.maximum(day, 0)] == "test"))
    if not len(test):
        return
    i = int(test[np.argmax(trips["n_cells"].to_numpy()[test])])
    cols = maps.grid.cols
    slot = int(trips["slot"][i].as_py())
    fig5(
        path,
        model,
        t,
        maps.ttm,
        day=int(day[i]),
        slot=slot,
        origin=int(trips["origin_row"][i].as_py()) * cols + int(trips["origin_col"][i].as_py()),
        dest=int(trips["dest_row"][i].as_py()) * cols + int(trips["dest_col"][i].as_py()),
        t0=float(maps.slot_start[slot]),
        slot_s=maps.slot_s,
        first_slot_s=float(maps.slot_start[0]),
        typical=np.full(8, 120.0),
    )


def route_success(
    model: nn.Module, t: Triads, run: Path, max_trips: int = 5000, role: str = "test"
) -> dict[str, float]:
    """Return the success rate of routes planned for the ``role`` days' trips (origin -> dest)."""
    from cabbie.planning.route import plan_routes
    from cabbie.timezone import seconds_of_day

    maps = TrafficMaps.load(run / "ttm.npz")
    trips = pq.read_table(run / "trips.parquet")
    day = maps.day_positions(trips["day"])
    test = np.flatnonzero((day >= 0) & (t.role[np.maximum(day, 0)] == role))[:max_trips]
    if not len(test):
        return {"success": float("nan"), "n": 0}
    start = trips["start"].cast("int64").to_numpy()[test] / 1000
    sod = seconds_of_day(start, maps.tz)
    cols = maps.grid.cols
    o = trips["origin_row"].to_numpy()[test] * cols + trips["origin_col"].to_numpy()[test]
    d = trips["dest_row"].to_numpy()[test] * cols + trips["dest_col"].to_numpy()[test]
    fit = np.flatnonzero(t.role == "fit")
    with np.errstate(all="ignore"):
        typical = np.nan_to_num(np.nanmedian(maps.ttm[fit], axis=(0, 1, 3, 4)), nan=120.0)
    r = plan_routes(
        model,
        t,
        maps.ttm,
        day[test],
        sod,
        o.astype(np.int64),
        d.astype(np.int64),
        slot_s=maps.slot_s,
        first_slot_s=float(maps.slot_start[0]),
        typical=typical,
    )
    return {
        "success": float(r.success.mean()),
        "n": len(test),
        "mean_steps": float(r.steps.mean()),
    }


def load_vin_metrics(run: Path) -> dict[str, dict[str, Any]]:
    """Return RUN/vin/*/metrics.json by model name."""
    return {
        p.parent.name: json.loads(p.read_text())
        for p in sorted((run / "vin").glob("*/metrics.json"))
    }
