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
import warnings
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import torch
from torch import nn

from cabbie.ingest.ttm import build_ttm
from cabbie.maps import TrafficMaps, direction_medians
from cabbie.run import RunError, write_json
from cabbie.vin.model import DoubleVIN, SimpleVIN, VINConfig, action_mask, gather_logits
from cabbie.vin.rewards import RewardTransform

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
    # `make demo`: three seeds of three models in a few minutes on two cores.
    "demo": TrainConfig(vin=VINConfig(k=20), epochs=3, batch=256, lr=3e-3, max_train_demos=12_000),
}


SPLITS = ("days", "vehicles")
HOLDOUT = 5  # vehicles split: vehicle hash % 5 == 0 -> test, == 1 -> validation, else fit


@dataclass
class Triads:
    """Everything needed to build mini-batches: rewards per (day, slot) and the demo table.

    ``demo_role`` (per demonstration) and ``trip_role`` (per row of trips.parquet) say which
    demonstrations train (fit), select the epoch (val) or are scored (test).
    """

    r_cur: torch.Tensor  # [day, slot, 8, R, C]
    r_pred: torch.Tensor | None
    allowed: torch.Tensor  # [8, R, C]
    day: np.ndarray
    slot: np.ndarray
    row: np.ndarray
    col: np.ndarray
    dest: np.ndarray  # node
    action: np.ndarray
    demo_role: np.ndarray
    trip_role: np.ndarray = field(default_factory=lambda: np.array([], dtype=str))
    split: str = "days"
    current: np.ndarray | None = None  # the raw current maps (seconds) behind r_cur
    fit_days: np.ndarray | None = None  # days whose statistics the rewards were fitted on


def vehicle_roles(vehicles: np.ndarray) -> np.ndarray:
    """Return fit / val / test per vehicle id, from a stable hash of the id (CRC-32)."""
    h = np.array([zlib.crc32(str(v).encode()) % HOLDOUT for v in vehicles])
    return np.where(h == 0, "test", np.where(h == 1, "val", "fit"))


def day_roles(run: Path, forecast: str) -> np.ndarray:
    """Return the role of each day (fit / val / test / history) from RUN's forecast."""
    fc_path = run / "forecast" / forecast / "forecast.npz"
    if not fc_path.exists():
        raise RunError(
            f"{fc_path} missing: run `cabbie forecast --run {run} --model {forecast}` first "
            "(the split of days comes from it), or train with --split vehicles"
        )
    return np.load(fc_path)["role"].astype(str)


def load_triads(
    run: Path, forecast: str | None, *, split: str = "days", roles_from: str = "ha"
) -> Triads:
    """Return the reward maps and demonstrations of RUN (with the named forecast, if any).

    ``split="days"``: days keep the forecast's roles (``roles_from`` names the forecast whose
    split a model without a forecast uses); the current map of slot s is that day's slot s - 1.
    ``split="vehicles"``: taxis are split by id; the current map is the slot's own map built
    from the fit taxis' trips only, and the "predicted" map (for a double VIN) the same
    slot's mean over all days of those maps, a historical prior.
    """
    if split not in SPLITS:
        raise ValueError(f"--split {split!r}: choose one of {', '.join(SPLITS)}")
    maps = TrafficMaps.load(run / "ttm.npz")
    trips = pq.read_table(run / "trips.parquet", columns=["trip_id", "vehicle_id", "day"])
    demos = pq.read_table(run / "demos.parquet")
    if split == "days":
        role = day_roles(run, forecast or roles_from)
        tday = maps.day_positions(trips["day"])
        trip_role = np.where(tday >= 0, role[np.maximum(tday, 0)], "none")
        fit_days = np.flatnonzero(role == "fit")
        # The "current" map of slot s is the last complete slot, s - 1: at the start of slot s
        # that is what is known. The map of slot s itself is built from the very trips being
        # imitated (and their future), which would leak the answer (top-1 ~90% for a
        # current-map-only VIN).
        known = np.full_like(maps.ttm, np.nan)
        known[:, 1:] = maps.ttm[:, :-1]
        pred = np.load(run / "forecast" / forecast / "forecast.npz")["pred"] if forecast else None
    else:
        trip_role = vehicle_roles(trips["vehicle_id"].to_numpy(zero_copy_only=False))
        known = fit_vehicle_maps(run, trips["trip_id"].to_numpy()[trip_role == "fit"], maps)
        fit_days = np.arange(len(maps.day))
        pred = None
        if forecast:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # entries never observed
                pred = np.broadcast_to(np.nanmean(known, axis=0), known.shape)
    rt = RewardTransform(upper_quantile=0.99).fit(
        known if split == "vehicles" else maps.ttm, fit_days
    )
    r_cur = torch.from_numpy(rt.transform(known, maps.grid))
    r_pred = torch.from_numpy(rt.transform(pred, maps.grid)) if pred is not None else None
    day = maps.day_positions(demos["day"])
    cols = maps.grid.cols
    row, col = demos["row"].to_numpy().astype(np.int64), demos["col"].to_numpy().astype(np.int64)
    visited = np.zeros((maps.grid.rows, cols), dtype=bool)
    visited[row, col] = True
    visited[demos["dest_row"].to_numpy(), demos["dest_col"].to_numpy()] = True
    tid = trips["trip_id"].to_numpy()
    order = np.argsort(tid)
    trip_pos = order[np.searchsorted(tid[order], demos["trip_id"].to_numpy())]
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
        demo_role=trip_role[trip_pos][keep],
        trip_role=trip_role,
        split=split,
        current=known,
        fit_days=fit_days,
    )


def fit_vehicle_maps(run: Path, fit_trips: np.ndarray, maps: TrafficMaps) -> np.ndarray:
    """Return the TTM built from the moves of ``fit_trips`` only, on ``maps``' day axis."""
    from cabbie.db import connect
    from cabbie.ingest.config import IngestConfig
    from cabbie.run import read_manifest

    cfg = IngestConfig.from_dict(read_manifest(run)["config"])
    ids = ",".join(str(int(i)) for i in fit_trips) or "NULL"
    sub = build_ttm(connect(), run / "moves.parquet", maps.grid, cfg, where=f"trip_id IN ({ids})")
    return sub.on_days(maps.day)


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


def topk_hits(
    model: nn.Module, t: Triads, idx: np.ndarray, batch: int = 512
) -> tuple[np.ndarray, np.ndarray]:
    """Return per demonstration of ``idx``: is the driver's action the model's first choice,
    and is it among its first two."""
    hit1, hit2 = np.zeros(len(idx), dtype=bool), np.zeros(len(idx), dtype=bool)
    pos = {int(v): i for i, v in enumerate(idx)}
    model.eval()
    with torch.no_grad():
        for b in grouped_batches(t, idx, batch, np.random.default_rng(0)):
            top = logits_for(model, t, b).topk(2, dim=1).indices.numpy()
            a = t.action[b]
            where = np.array([pos[int(v)] for v in b])
            hit1[where] = top[:, 0] == a
            hit2[where] = (top[:, 0] == a) | (top[:, 1] == a)
    return hit1, hit2


def accuracy(model: nn.Module, t: Triads, idx: np.ndarray, batch: int = 512) -> dict[str, float]:
    """Return top-1 and top-2 accuracy of the driver's action among the model's choices."""
    if not len(idx):
        return {"top1": float("nan"), "top2": float("nan"), "n": 0}
    hit1, hit2 = topk_hits(model, t, idx, batch)
    return {"top1": float(hit1.mean()), "top2": float(hit2.mean()), "n": len(idx)}


def make_model(kind: str, cfg: VINConfig) -> nn.Module:
    """Return a SimpleVIN ('simple') or DoubleVIN ('double')."""
    if kind == "simple":
        return SimpleVIN(cfg)
    if kind == "double":
        return DoubleVIN(cfg)
    raise ValueError(f"--model {kind!r}: choose 'simple' or 'double'")


def vin_name(kind: str, forecast: str, seed: int = 0) -> str:
    """Return the model's directory name: simple-vin or <forecast>-vin, '-s<seed>' past seed 0."""
    base = f"{forecast}-vin" if kind == "double" else "simple-vin"
    return base if seed == 0 else f"{base}-s{seed}"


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
    seed: int = 0,
    split: str = "days",
    score_routes: bool = True,
) -> dict[str, Any]:
    """Train a VIN on RUN's demonstrations; write RUN/vin/<name>/ and return its metrics."""
    if preset not in PRESETS:
        raise ValueError(f"--preset {preset!r}: choose one of {', '.join(PRESETS)}")
    cfg = replace(PRESETS[preset], seed=seed)
    cfg = cfg if epochs is None else replace(cfg, epochs=epochs)
    name = name or vin_name(kind, forecast, seed)
    out = run / "vin" / name
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    # A simple VIN takes the same days as the double model: the forecast's split.
    t = load_triads(run, forecast if kind == "double" else None, split=split, roles_from=forecast)
    by_role = {r: np.flatnonzero(t.demo_role == r) for r in ("fit", "val", "test")}
    if not len(by_role["fit"]):
        raise RunError(f"{run}: no training demonstrations in the '{split}' split")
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
        "split": split,
        "seed": seed,
        "config": asdict(cfg),
        "val": accuracy(model, t, by_role["val"]),
        "test": accuracy(model, t, by_role["test"]),
        # Route success here is a quick check; `cabbie evaluate` scores routes in full.
        "val_routes": route_success(model, t, run, role="val") if score_routes else None,
        "test_routes": route_success(model, t, run) if score_routes else None,
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    torch.save(model.state_dict(), out / "model.pt")
    write_json(
        out / "config.json", {"kind": kind, "forecast": forecast, "split": split, **asdict(cfg)}
    )
    with open(out / "log.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["epoch", "loss", "val_top1", "val_top2", "seconds"])
        w.writeheader()
        w.writerows(log)
    write_json(out / "metrics.json", metrics)
    _figure(model, t, run, out / "fig5.png")
    return metrics


def _figure(model: nn.Module, t: Triads, run: Path, path: Path) -> None:
    """Fig. 5 for the longest test-day trip."""
    from cabbie.vin.plots import fig5

    maps = TrafficMaps.load(run / "ttm.npz")
    trips = pq.read_table(run / "trips.parquet")
    day = maps.day_positions(trips["day"])
    test = np.flatnonzero((day >= 0) & (t.trip_role == "test"))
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
    from cabbie.timezone import seconds_of_day
    from cabbie.vin.route import plan_routes

    maps = TrafficMaps.load(run / "ttm.npz")
    trips = pq.read_table(run / "trips.parquet")
    day = maps.day_positions(trips["day"])
    test = np.flatnonzero((day >= 0) & (t.trip_role == role))[:max_trips]
    if not len(test):
        return {"success": float("nan"), "n": 0}
    start = trips["start"].cast("int64").to_numpy()[test] / 1000
    sod = seconds_of_day(start, maps.tz)
    cols = maps.grid.cols
    o = trips["origin_row"].to_numpy()[test] * cols + trips["origin_col"].to_numpy()[test]
    d = trips["dest_row"].to_numpy()[test] * cols + trips["dest_col"].to_numpy()[test]
    typical = np.nan_to_num(direction_medians(maps.ttm), nan=120.0)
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
