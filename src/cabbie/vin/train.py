"""``cabbie train``: imitate the drivers' moves with a SimpleVIN or a DoubleVIN.

A training example (the paper's Algorithm 2) is a model input (current reward map, predicted
reward map, destination: ``vin.rewards``) and a label (the state and the driver's action:
``vin.demos``). The current map is the last complete slot's (what is known when the slot
begins; the slot's own map contains the imitated trips); the predicted one is the out-of-sample
forecast RUN/forecast/<model> of the same day and slot (DoubleVIN only). Days keep the run's
split (RUN/split.json): demonstrations of fitting days train, of validation days select the
epoch, of test days are scored.

Efficiency: demonstrations are grouped by (day, slot, destination); a mini-batch is a set of
whole groups, value iteration runs once per group and its Q maps are read out at all the group's
states (``bench/vin.py`` measures this against one VI per state).

Writes RUN/vin/<name>/: model.pt, config.json, log.csv, metrics.json (top-1 / top-2 accuracy on
validation and test demonstrations; success rate of planned routes on test trips), fig5.png and
stage.json (the fingerprint of settings and inputs: ``stages.is_done(VINStage.of(run, spec))``).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cabbie.errors import CabbieError
from cabbie.forecast.store import READ_ERRORS, CheckpointError, load_torch, refused, save_torch
from cabbie.grid import Grid
from cabbie.known import VEHICLE_RULE, Roles
from cabbie.maps import TrafficMaps
from cabbie.progress import Progress
from cabbie.run import (
    Run,
    RunError,
    atomic_path,
    fingerprint,
    read_json,
    read_parquet,
    write_json,
)
from cabbie.specs import COST_PLANNERS, TRUE_CURRENT_MAPS, VIN_PRESETS, VINSpec
from cabbie.vin.demos import Demonstrations, load_vin_data
from cabbie.vin.model import (
    COST_K,
    SOFT_Z_DOWN,
    VINConfig,
    gather_logits,
    make_model,
)
from cabbie.vin.plots import FIG5, fig5_longest_trip
from cabbie.vin.rewards import InputFit, RewardMaps, model_inputs
from cabbie.vin.route import route_success

MODEL = "model.pt"
CONFIG = "config.json"
#: The fitted input transform (``vin.rewards.InputFit``), saved with the weights.
INPUTS = "inputs.npz"
METRICS = "metrics.json"
LOG = "log.csv"
CHECKPOINT = "checkpoint.pt"
CHECKPOINT_KEYS = (
    "model",
    "optim",
    "epoch",
    "best",
    "best_state",
    "log",
    "fingerprint",
    "rng",
    "torch_rng",
)
LOG_FIELDS = ["epoch", "loss", "val_top1", "val_top2", "seconds"]


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (paper Table III: 200 epochs, batch 64, learning rate 0.001)."""

    vin: VINConfig = field(default_factory=VINConfig)
    epochs: int = 200
    batch: int = 64  # demonstrations per mini-batch (made of whole (day, slot, dest) groups)
    lr: float = 1e-3
    max_train_demos: int | None = None  # subsample per epoch (the fast preset)
    seed: int = 0
    #: The learning rate of the cost planner's per-move prior (a table, one entry per move of
    #: the grid, each seen by few batches: it needs larger steps than the shared weights).
    prior_lr: float = 0.03


PRESETS = {
    "paper": TrainConfig(),
    "fast": TrainConfig(vin=VINConfig(k=20), epochs=4, batch=256, lr=3e-3, max_train_demos=60_000),
    # `make demo`: three seeds of three models in a few minutes on two cores.
    "demo": TrainConfig(vin=VINConfig(k=20), epochs=3, batch=256, lr=3e-3, max_train_demos=12_000),
}
#: The soft planner's presets: an epoch of soft backups (implicit gradient, no unrolled
#: iterations) costs a third of a hard one, so the same time buys more demonstrations; its
#: per-move prior takes larger steps. Chosen on the demo city seed (validation top-1, and the
#: regret of 2,000 of its test trips), never on the unseen seeds (docs/results.md).
SOFT_PRESETS = {
    "paper": PRESETS["paper"],
    "fast": replace(PRESETS["fast"], epochs=6, prior_lr=0.05),
    "demo": replace(PRESETS["demo"], epochs=5, max_train_demos=30_000, prior_lr=0.05),
}


if not tuple(PRESETS) == tuple(SOFT_PRESETS) == VIN_PRESETS:
    raise ImportError("vin.train and specs.VIN_PRESETS list other presets")


@dataclass(frozen=True)
class VINStage:
    """One VIN training (a ``stages.Stage``): the spec, the run it reads and the folder it
    writes, RUN/vin/<name> (the spec's name unless given), and the settings resolved from the
    spec (its preset's, the cost planner's grid shape)."""

    run: Run
    spec: VINSpec
    name: str
    cfg: TrainConfig
    product = METRICS

    @classmethod
    def of(cls, run: Path | Run, spec: VINSpec, name: str | None = None) -> VINStage:
        """Return the stage that trains ``spec`` on ``run``."""
        the_run = run if isinstance(run, Run) else Run(run)
        return cls(the_run, spec, name or spec.name, train_config(the_run, spec))

    @property
    def label(self) -> str:
        """Return the stage's name in the pipeline's lines."""
        return f"train {self.name}"

    @property
    def out(self) -> Path:
        """Return RUN/vin/<name>."""
        return self.run.vin_dir(self.name)

    def settings(self) -> dict[str, Any]:
        """Return every setting the model depends on (the fingerprint's settings part)."""
        config = asdict(self.cfg)
        if config["vin"]["current"] == "last":
            # Added after models were trained on the last map: theirs stay valid.
            del config["vin"]["current"]
        out: dict[str, Any] = {
            "kind": self.spec.kind,
            "forecast": self.spec.forecast,
            "split": self.spec.split,
            "config": config,
            "score_routes": self.spec.score_routes,
        }
        if self.cfg.vin.planner == "soft":
            # The soft cost form's lower bound: soft models trained before it are stale.
            out["soft_z_down"] = SOFT_Z_DOWN
        return out

    def inputs(self) -> list[Path]:
        """Return the run's files the model is made from."""
        r, spec = self.run, self.spec
        paths = [r.demos, r.trips, r.ttm]
        paths += [r.split_path] if spec.split == "days" else [r.moves, r.manifest]
        if spec.forecast is not None and spec.split == "days":
            paths.append(r.forecast_npz(spec.forecast))
        if spec.current in TRUE_CURRENT_MAPS:
            paths.append(r.truth_ttm)
        return paths

    def fingerprint(self, *, resume: bool = False) -> str:
        """Return the fingerprint of settings and inputs. ``resume``: of what a checkpoint
        depends on (not the epochs, which a resumed run may raise, nor the route check)."""
        settings = self.settings()
        if resume:
            del settings["score_routes"]
            settings["config"] = {k: v for k, v in settings["config"].items() if k != "epochs"}
        return fingerprint(settings, *self.inputs())

    def resumable(self) -> bool:
        """Return whether RUN/vin/<name> holds a checkpoint this stage can resume from: made
        with the same settings on the same inputs."""
        if not all(p.exists() for p in self.inputs()):
            return False
        try:
            return matching_checkpoint(self) is not None
        except CheckpointError:
            return False

    def execute(self, *, resume: bool, progress: Progress | None) -> dict[str, Any]:
        """Train the VIN; write RUN/vin/<name>/ and return its metrics."""
        return train_stage(self, resume=resume, progress=progress)


def train_config(run: Run, spec: VINSpec) -> TrainConfig:
    """Return the training settings of ``spec``: its preset's (the soft planner's own), with the
    spec's seed, epochs and current map; K and the grid's shape for the cost planners."""
    cfg = replace(
        (SOFT_PRESETS if spec.planner == "soft" else PRESETS)[spec.preset], seed=spec.seed
    )
    cfg = cfg if spec.epochs is None else replace(cfg, epochs=spec.epochs)
    cfg = replace(cfg, vin=replace(cfg.vin, current=spec.current))
    if spec.planner in COST_PLANNERS:  # K: at most; the cost planner stops when values converge
        shape = run_shape(run)
        cfg = replace(cfg, vin=replace(cfg.vin, planner=spec.planner, k=COST_K, shape=shape))
    return cfg


def as_spec(spec: VINSpec | str, fields: dict[str, Any]) -> VINSpec:
    """Return ``spec``, or for a kind ("simple", "double") the spec of that kind with ``fields``
    (the shorthand ``train(run, "simple", epochs=2)``)."""
    if isinstance(spec, VINSpec):
        return replace(spec, **fields) if fields else spec
    return VINSpec(kind=spec, **fields)


def run_shape(run: Run) -> tuple[int, int]:
    """Return RUN's grid (rows, cols) as its manifest records it."""
    grid = Grid.from_dict(run.read_manifest()["grid"])
    return grid.rows, grid.cols


# --- mini-batches and logits ------------------------------------------------------------------


def grouped_batches(key: np.ndarray, batch: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Return mini-batches of positions into ``key`` made of whole groups of equal keys
    (``RewardMaps.key``: one (day, slot, dest) group shares one value iteration), in random
    order, each of at least ``batch`` positions (the last may be smaller)."""
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    starts = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])
    groups = np.split(order, starts[1:])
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


def demo_batches(
    rewards: RewardMaps,
    demos: Demonstrations,
    idx: np.ndarray,
    batch: int,
    rng: np.random.Generator,
) -> list[np.ndarray]:
    """Return mini-batches of the demonstration indices ``idx`` (see :func:`grouped_batches`)."""
    key = rewards.key(demos.day[idx], demos.slot[idx], demos.dest[idx])
    return [idx[b] for b in grouped_batches(key, batch, rng)]


def state_logits(
    model: nn.Module,
    rewards: RewardMaps,
    day: np.ndarray,
    slot: np.ndarray,
    row: np.ndarray,
    col: np.ndarray,
    dest: np.ndarray,
) -> torch.Tensor:
    """Return masked logits [n, 8] at states: one value iteration per distinct (day, slot, dest)."""
    _uniq, first, inverse = np.unique(
        rewards.key(day, slot, dest), return_index=True, return_inverse=True
    )
    cur, pred = model_inputs(rewards, day[first], slot[first], dest[first])
    q = model(cur, pred, rewards.allowed)
    return gather_logits(
        q,
        torch.from_numpy(inverse),
        torch.from_numpy(row),
        torch.from_numpy(col),
        rewards.allowed,
    )


def logits_for(
    model: nn.Module, rewards: RewardMaps, demos: Demonstrations, idx: np.ndarray
) -> torch.Tensor:
    """Return masked logits [len(idx), 8] at the states of demonstrations ``idx``."""
    return state_logits(model, rewards, *demos.states(idx))


def top_actions(
    model: nn.Module,
    rewards: RewardMaps,
    day: np.ndarray,
    slot: np.ndarray,
    row: np.ndarray,
    col: np.ndarray,
    dest: np.ndarray,
    *,
    k: int = 2,
    batch: int = 512,
) -> np.ndarray:
    """Return [n, k]: at each state the model's ``k`` best actions, best first."""
    out = np.zeros((len(day), k), dtype=np.int64)
    model.eval()
    with torch.no_grad():
        key = rewards.key(day, slot, dest)
        for b in grouped_batches(key, batch, np.random.default_rng(0)):
            logits = state_logits(model, rewards, day[b], slot[b], row[b], col[b], dest[b])
            out[b] = logits.topk(k, dim=1).indices.numpy()
    return out


def topk_hits(
    model: nn.Module, rewards: RewardMaps, demos: Demonstrations, idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return per demonstration of ``idx``: is the driver's action the model's first choice,
    and is it among its first two."""
    top = top_actions(model, rewards, *demos.states(idx))
    a = demos.action[idx]
    hit1 = top[:, 0] == a
    return hit1, hit1 | (top[:, 1] == a)


def accuracy(
    model: nn.Module, rewards: RewardMaps, demos: Demonstrations, idx: np.ndarray
) -> dict[str, float]:
    """Return top-1 and top-2 accuracy of the driver's action among the model's choices."""
    if not len(idx):
        return {"top1": float("nan"), "top2": float("nan"), "n": 0}
    hit1, hit2 = topk_hits(model, rewards, demos, idx)
    return {"top1": float(hit1.mean()), "top2": float(hit2.mean()), "n": len(idx)}


# --- the training loop ------------------------------------------------------------------------


@dataclass
class Fit:
    """The state of a training run: what a checkpoint holds."""

    model: nn.Module
    opt: torch.optim.Optimizer
    rng: np.random.Generator
    start: int = 0  # the next epoch
    best: float = -1.0  # the best validation top-1 so far
    best_state: dict[str, torch.Tensor] | None = None
    log: list[dict[str, float]] = field(default_factory=list)


def start_fit(job: VINStage, *, resume: bool) -> Fit:
    """Return a fresh model and optimiser, or with ``resume`` the checkpoint's state (weights,
    optimiser, random generators, best epoch, log: the run continues exactly as if never
    stopped). RunError if the checkpoint was made with other settings or inputs."""
    model = make_model(job.spec.kind, job.cfg.vin)
    fit = Fit(model, optimiser(model, job.cfg), rng=job_rng(job))
    ck = job.out / CHECKPOINT
    if not (resume and ck.exists()):
        return fit
    state = matching_checkpoint(job)
    if state is None:
        raise RunError(
            f"{ck} was made with other settings or inputs than this training; "
            "train without --resume to start over"
        )
    model.load_state_dict(state["model"])
    fit.opt.load_state_dict(state["optim"])
    fit.start, fit.best, fit.best_state, fit.log = (
        state["epoch"] + 1,
        state["best"],
        state["best_state"],
        state["log"],
    )
    fit.rng.bit_generator.state = json.loads(state["rng"])
    torch.set_rng_state(state["torch_rng"])
    return fit


def optimiser(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """Return Adam over the model's weights (the cost planner's prior at ``cfg.prior_lr``)."""
    prior = [p for n, p in model.named_parameters() if n == "prior"]
    rest = [p for n, p in model.named_parameters() if n != "prior"]
    groups: list[dict[str, Any]] = [{"params": rest}]
    if prior:
        groups.append({"params": prior, "lr": cfg.prior_lr})
    return torch.optim.Adam(groups, lr=cfg.lr)


def matching_checkpoint(job: VINStage) -> dict[str, Any] | None:
    """Return the state in RUN/vin/<name>/checkpoint.pt if it was made with this job's settings
    and inputs; None if there is none or it was made otherwise. CheckpointError if it cannot
    be read safely (the one place that loads a checkpoint and compares its fingerprint)."""
    ck = job.out / CHECKPOINT
    if not ck.exists():
        return None
    state = load_torch(ck, CHECKPOINT_KEYS)
    return state if state["fingerprint"] == job.fingerprint(resume=True) else None


def job_rng(job: VINStage) -> np.random.Generator:
    """Return the job's generator of mini-batch draws (seeded by the training seed)."""
    return np.random.default_rng(job.cfg.seed)


def run_epoch(
    fit: Fit,
    rewards: RewardMaps,
    demos: Demonstrations,
    fit_idx: np.ndarray,
    cfg: TrainConfig,
    progress: Progress | None = None,
    task: str = "epoch",
) -> float:
    """Train one epoch on the demonstrations ``fit_idx`` (subsampled); return the mean loss."""
    fit.model.train()
    idx = fit_idx
    if cfg.max_train_demos and len(idx) > cfg.max_train_demos:
        idx = fit.rng.choice(idx, cfg.max_train_demos, replace=False)
    loss_fn = nn.CrossEntropyLoss()
    losses = []
    batches = demo_batches(rewards, demos, idx, cfg.batch, fit.rng)
    for i, b in enumerate(batches):
        loss = loss_fn(logits_for(fit.model, rewards, demos, b), torch.from_numpy(demos.action[b]))
        fit.opt.zero_grad()
        loss.backward()
        fit.opt.step()
        losses.append(loss.item())
        if progress:
            progress(task, i + 1, len(batches))
    return float(np.mean(losses))


def save_checkpoint(fit: Fit, epoch: int, path: Path, fp: str) -> None:
    """Write the training state after ``epoch`` (atomically; tensors, numbers and strings only,
    so it loads with ``weights_only=True``)."""
    save_torch(
        path,
        {
            "model": fit.model.state_dict(),
            "optim": fit.opt.state_dict(),
            "epoch": epoch,
            "best": fit.best,
            "best_state": fit.best_state,
            "log": fit.log,
            "fingerprint": fp,
            "rng": json.dumps(fit.rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
        },
    )


def fit_epochs(
    job: VINStage,
    fit: Fit,
    rewards: RewardMaps,
    demos: Demonstrations,
    progress: Progress | None,
) -> None:
    """Train from ``fit.start`` to the last epoch; keep the best validation epoch's weights."""
    cfg, fit_idx, val_idx = job.cfg, demos.of_role("fit"), demos.of_role("val")
    fp = job.fingerprint(resume=True)
    if fit.start == 0 and not fit.log:  # the start is a candidate: training may only improve it
        val = accuracy(fit.model, rewards, demos, val_idx)
        fit.log.append(
            {
                "epoch": -1,
                "loss": float("nan"),
                "val_top1": val["top1"],
                "val_top2": val["top2"],
                "seconds": 0.0,
            }
        )
        fit.best = val["top1"]
        fit.best_state = {k: v.clone() for k, v in fit.model.state_dict().items()}
    for epoch in range(fit.start, cfg.epochs):
        t0 = time.perf_counter()
        task = f"{job.name} epoch {epoch + 1}/{cfg.epochs}"
        loss = run_epoch(fit, rewards, demos, fit_idx, cfg, progress, task)
        val = accuracy(fit.model, rewards, demos, val_idx)
        fit.log.append(
            {
                "epoch": epoch,
                "loss": loss,
                "val_top1": val["top1"],
                "val_top2": val["top2"],
                "seconds": time.perf_counter() - t0,
            }
        )
        if val["top1"] > fit.best:
            fit.best = val["top1"]
            fit.best_state = {k: v.clone() for k, v in fit.model.state_dict().items()}
        save_checkpoint(fit, epoch, job.out / CHECKPOINT, fp)
    if fit.best_state is not None:
        fit.model.load_state_dict(fit.best_state)


# --- results ----------------------------------------------------------------------------------


def model_metrics(
    job: VINStage, model: nn.Module, rewards: RewardMaps, demos: Demonstrations, roles: Roles
) -> dict[str, Any]:
    """Return metrics.json's content: accuracy on validation and test, quick route success."""
    routes: dict[str, Any] = {"val_routes": None, "test_routes": None}
    if job.spec.score_routes:  # a quick check; `cabbie evaluate` scores routes in full
        maps = TrafficMaps.load(job.run.ttm)
        trips = read_parquet(job.run.trips)
        for role in ("val", "test"):
            routes[f"{role}_routes"] = route_success(
                model, rewards, maps, trips, roles.trip, role=role, typical_s=job.cfg.vin.typical_s
            )
    return {
        "model": job.spec.kind,
        "forecast": job.spec.forecast,
        "preset": job.spec.preset,
        "split": job.spec.split,
        "seed": job.cfg.seed,
        "config": asdict(job.cfg),
        "val": accuracy(model, rewards, demos, demos.of_role("val")),
        "test": accuracy(model, rewards, demos, demos.of_role("test")),
        **routes,
        "parameters": sum(p.numel() for p in model.parameters()),
    }


def save_outputs(job: VINStage, fit: Fit, inputs: InputFit, metrics: dict[str, Any]) -> None:
    """Write model.pt, inputs.npz, config.json, log.csv and metrics.json."""
    out = job.out
    save_torch(out / MODEL, fit.model.state_dict())
    inputs.save(out / INPUTS)
    spec = job.spec
    config = {"kind": spec.kind, "forecast": spec.forecast, "split": spec.split, **asdict(job.cfg)}
    config["spec"] = spec.to_dict()  # read back by model_spec
    if job.cfg.vin.planner == "soft":
        config["soft_z_down"] = SOFT_Z_DOWN  # the cost form it was trained with
    write_json(out / CONFIG, config)
    with atomic_path(out / LOG) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=LOG_FIELDS)
        w.writeheader()
        w.writerows(fit.log)
    write_json(out / METRICS, metrics)


def draw_figure(job: VINStage, model: nn.Module, rewards: RewardMaps, roles: Roles) -> None:
    """Fig. 5 for the longest test trip."""
    maps = TrafficMaps.load(job.run.ttm)
    trips = read_parquet(job.run.trips)
    fig5_longest_trip(
        job.out / FIG5, model, rewards, maps, trips, roles.trip, typical_s=job.cfg.vin.typical_s
    )


def split_info(roles: Roles) -> dict[str, Any]:
    """Return how the trips were split (recorded in stage.json)."""
    info: dict[str, Any] = {"kind": roles.split, "trips": roles.counts()}
    if roles.split == "vehicles":
        info["rule"] = VEHICLE_RULE
    return info


def train(
    run: Path | Run,
    spec: VINSpec | str,
    *,
    resume: bool = False,
    progress: Progress | None = None,
    name: str | None = None,
    **fields: Any,
) -> dict[str, Any]:
    """Train the VIN of ``spec`` (or of a kind and ``VINSpec`` fields, :func:`as_spec`) on RUN's
    demonstrations; write RUN/vin/<name>/ (the spec's name unless given) and return its
    metrics."""
    return train_stage(
        VINStage.of(run, as_spec(spec, fields), name), resume=resume, progress=progress
    )


def train_stage(job: VINStage, *, resume: bool, progress: Progress | None) -> dict[str, Any]:
    """Run the training ``job`` (see :func:`train`)."""
    split = job.spec.split
    job.out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(job.cfg.seed)
    rewards, demos, roles, _, inputs = load_vin_data(
        job.run, job.spec.forecast, split=split, cfg=job.cfg.vin
    )
    if not len(demos.of_role("fit")):
        raise RunError(f"{job.run.root}: no training demonstrations in the '{split}' split")
    fp = job.fingerprint()
    job.run.clear_done(job.out)  # until this training has finished
    fit = start_fit(job, resume=resume)
    fit_epochs(job, fit, rewards, demos, progress)
    metrics = model_metrics(job, fit.model, rewards, demos, roles)
    save_outputs(job, fit, inputs, metrics)
    draw_figure(job, fit.model, rewards, roles)
    job.run.mark_done(job.out, fp, name=job.name, split=split_info(roles))
    return metrics


# --- trained models ---------------------------------------------------------------------------


def discover_vins(run: Path | Run) -> dict[str, list[Path]]:
    """Return RUN/vin/<name>/ model directories by method (its spec's, read from config.json:
    'lstm-vin-s2' -> 'lstm-vin'); a model given another name than its spec's is a method of
    its own."""
    r = run if isinstance(run, Run) else Run(run)
    out: dict[str, list[Path]] = {}
    for d in sorted(r.vin_root.glob(f"*/{MODEL}")):
        spec = model_spec(d.parent)
        method = spec.method if d.parent.name == spec.name else d.parent.name
        out.setdefault(method, []).append(d.parent)
    return out


def model_spec(model_dir: Path) -> VINSpec:
    """Return the spec RUN/vin/<name> was trained with (its config.json); ArtifactError naming
    the file if it is missing or damaged."""
    config = model_config(model_dir)
    try:
        return VINSpec.from_config(config)
    except (KeyError, TypeError, ValueError, AttributeError, CabbieError) as exc:
        raise refused(model_dir / CONFIG, exc) from exc


def model_config(model_dir: Path) -> dict[str, Any]:
    """Return RUN/vin/<name>/config.json; ArtifactError naming it if missing or damaged."""
    made_by = f"cabbie train --run {model_dir.parent.parent}"
    return read_json(model_dir / CONFIG, ("kind", "vin"), made_by=made_by)


def load_vin(model_dir: Path) -> tuple[nn.Module, dict[str, Any]]:
    """Return the trained VIN of ``RUN/vin/<name>`` (in eval mode) and its config.json."""
    cfg = model_config(model_dir)
    if cfg["vin"].get("planner") == "soft" and cfg.get("soft_z_down") != SOFT_Z_DOWN:
        raise RunError(
            f"{model_dir}: a soft-planner model of an older cost form (soft_z_down "
            f"{cfg.get('soft_z_down')}, now {SOFT_Z_DOWN}): its weights would mean other costs; "
            f"retrain it (cabbie train --run {model_dir.parent.parent} --planner soft ...)"
        )
    try:
        model = make_model(str(cfg["kind"]), VINConfig(**cfg["vin"]))
    except (*READ_ERRORS, CabbieError) as exc:
        raise refused(model_dir / CONFIG, exc) from exc
    path = model_dir / MODEL
    try:
        model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    except (*READ_ERRORS, KeyError, RuntimeError) as exc:
        raise refused(path, exc) from exc
    model.eval()
    return model, cfg


def load_inputs(model_dir: Path, cfg: VINConfig) -> InputFit | None:
    """Return the input transform saved with the VIN of ``RUN/vin/<name>`` (None for a model
    trained before inputs.npz was written); ArtifactError naming the file if damaged."""
    path = model_dir / INPUTS
    if not path.exists():
        return None
    made_by = f"cabbie train --run {model_dir.parent.parent}"
    return InputFit.load(path, static=cfg.planner in COST_PLANNERS, made_by=made_by)


def trained_split(run: Path | Run) -> str:
    """Return the split RUN's trained VINs share; RunError if none is trained or they differ."""
    r = run if isinstance(run, Run) else Run(run)
    dirs = [d for ds in discover_vins(r).values() for d in ds]
    if not dirs:
        raise RunError(
            f"{r.vin_root} has no trained model: run `cabbie train --run {r.root}` first"
        )
    splits = {str(model_config(d).get("split", "days")) for d in dirs}
    if len(splits) > 1:
        raise RunError(
            f"{r.vin_root} mixes models trained on different splits ({', '.join(sorted(splits))}); "
            "evaluate them in separate runs"
        )
    return splits.pop()


def load_vin_metrics(run: Path | Run) -> dict[str, dict[str, Any]]:
    """Return RUN/vin/*/metrics.json by model name."""
    r = run if isinstance(run, Run) else Run(run)
    found = sorted(r.vin_root.glob(f"*/{METRICS}"))
    made_by = f"cabbie train --run {r.root}"
    return {p.parent.name: read_json(p, made_by=made_by) for p in found}
