"""``cabbie maxent``: fit the MaxEnt IRL baseline to the drivers' demonstrations.

The data are what is known at departure (``cabbie.known``): the current map of each (day, slot),
known when the slot begins, with blanks filled as every router sees them
(``maps.fill_blanks``), the allowed moves, and the demonstrations with their roles under the
run's split of days (RUN/split.json). A demonstration's likelihood is the soft policy
(:mod:`cabbie.vin.values`) of the learned costs (:mod:`cabbie.maxent.model`) of its
departure slot's current map, towards its destination. Training maximises the mean
log-likelihood of the fitting days' demonstrations (plus the biases' prior) with Adam, in
mini-batches of whole (day, slot, destination) groups (one soft value iteration per group, as
``vin.train``), each epoch on ``max_train_demos`` demonstrations of groups drawn at random.
The epoch kept is the best on validation demonstrations by top-1 (then log-likelihood) of the
router's ranking (move cost + cost to go, Dijkstra on the learned costs); epoch 0, the start
(cost = traverse time), is a candidate, so the kept model is never worse than it there.

Writes RUN/maxent/<name>/: weights.npz, config.json, log.csv, metrics.json (validation and test
top-1 / top-2 and log-likelihood) and stage.json (fingerprint of settings and inputs:
``stages.is_done(MaxEntStage.of(run, spec))``).
"""

from __future__ import annotations

import csv
import json
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from cabbie.grid import Grid
from cabbie.known import Roles, build_known, run_roles
from cabbie.maps import TrafficMaps, fill_blanks
from cabbie.maxent.model import METHOD, MaxEntConfig, MaxEntCost, MaxEntError, load_weights
from cabbie.maxent.model import save_weights as save_model_weights
from cabbie.progress import Progress
from cabbie.run import Run, RunError, fingerprint, read_parquet, safe_name, write_json
from cabbie.specs import MaxEntSpec
from cabbie.vin.demos import Demonstrations, load_demonstrations
from cabbie.vin.train import grouped_batches, split_info
from cabbie.vin.values import (
    BIG,
    action_logits,
    goal_mask,
    iterate_values,
    rank_actions,
    soft_values,
)

ROOT = "maxent"  # RUN/maxent/<name>
WEIGHTS = "weights.npz"
CONFIG = "config.json"
METRICS = "metrics.json"
LOG = "log.csv"
LOG_FIELDS = ["epoch", "loss", "top1", "top2", "loglik", "n", "vi_iters", "seconds"]


@dataclass(frozen=True)
class MaxEntData:
    """What the model learns from: current maps, allowed moves and demonstrations."""

    times: torch.Tensor  # [day, slot, 8, R, C] filled current maps, seconds (inf: no move)
    blank: torch.Tensor  # [day, slot, 8, R, C] 1 where the current map had no entry
    demos: Demonstrations
    grid: Grid
    typical_s: float  # the fitting days' median move time on the current maps

    def key(self, idx: np.ndarray) -> np.ndarray:
        """Return one integer per demonstration of ``idx``: its (day, slot, destination) group."""
        d = self.demos
        days, slots = self.times.shape[:2]
        shape = (int(days), int(slots), self.grid.n_cells)
        return np.ravel_multi_index((d.day[idx], d.slot[idx], d.dest[idx]), shape).astype(np.int64)


def make_data(
    known_s: np.ndarray,
    fit_days: np.ndarray,
    allowed: np.ndarray,
    demos: Demonstrations,
    grid: Grid,
) -> MaxEntData:
    """Return the model's data from the current maps ``known_s`` (seconds, NaN: blank), the
    fitting days, the allowed moves [8, R, C] and the demonstrations (those whose move is not
    allowed are dropped)."""
    filled = fill_blanks(known_s, fit_days, allowed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # no finite entry: caught below
        fit = np.where(allowed[None, None], known_s[fit_days], np.nan)
        typical = float(np.nanmedian(fit)) if fit.size else float("nan")
    if not np.isfinite(typical) or typical <= 0:
        raise MaxEntError("no observed move times on the fitting days' current maps")
    ok = allowed[demos.action, demos.row, demos.col]
    kept = Demonstrations(**{f.name: getattr(demos, f.name)[ok] for f in fields(Demonstrations)})
    return MaxEntData(
        times=torch.from_numpy(filled.astype(np.float32)),
        blank=torch.from_numpy((~np.isfinite(known_s)).astype(np.float32)),
        demos=kept,
        grid=grid,
        typical_s=typical,
    )


def load_data(run: Run, split: str) -> tuple[MaxEntData, Roles]:
    """Return RUN's data under ``split`` (what is known at departure) and the trips' roles."""
    maps = TrafficMaps.load(run.ttm)
    known = build_known(run, split, maps=maps)
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    roles = run_roles(run, maps, trips, split)
    demos = load_demonstrations(run, maps, roles)
    return make_data(known.current_raw, known.fit_days, known.allowed, demos, known.grid), roles


# --- the job: settings, inputs, fingerprint ---------------------------------------------------


@dataclass(frozen=True)
class MaxEntStage:
    """One MaxEnt IRL training (a ``stages.Stage``): the spec, the settings resolved from it
    (``cfg``: MaxEntConfig's, or the given base, with the spec's seed and epochs), the run it
    reads and the folder it writes, RUN/maxent/<name> (the spec's name unless given)."""

    run: Run
    spec: MaxEntSpec
    cfg: MaxEntConfig
    name: str
    product = WEIGHTS

    @classmethod
    def of(
        cls,
        run: Path | Run,
        spec: MaxEntSpec,
        *,
        name: str | None = None,
        cfg: MaxEntConfig | None = None,
    ) -> MaxEntStage:
        """Return the stage that trains ``spec`` on ``run`` (``cfg``: the other settings)."""
        base = replace(cfg or MaxEntConfig(), seed=spec.seed)
        base = base if spec.epochs is None else replace(base, epochs=spec.epochs)
        r = run if isinstance(run, Run) else Run(run)
        return cls(run=r, spec=spec, cfg=base, name=name or spec.name)

    @property
    def label(self) -> str:
        """Return the stage's name in the pipeline's lines."""
        return f"train {self.name}"

    @property
    def split(self) -> str:
        """Return the split of trips it trains on."""
        return self.spec.split

    @property
    def out(self) -> Path:
        """Return RUN/maxent/<name>."""
        return maxent_root(self.run) / safe_name(self.name, "model")

    def settings(self) -> dict[str, Any]:
        """Return every setting the model depends on (the fingerprint's settings part)."""
        return {"method": METHOD, "split": self.split, "config": asdict(self.cfg)}

    def inputs(self) -> list[Path]:
        """Return the run's files the model is made from."""
        r = self.run
        extra = [r.split_path] if self.split == "days" else [r.moves, r.manifest]
        return [r.demos, r.trips, r.ttm, *extra]

    def fingerprint(self) -> str:
        """Return the fingerprint of settings and inputs."""
        return fingerprint(self.settings(), *self.inputs())

    def resumable(self) -> bool:
        """Return False: a MaxEnt fit takes seconds and keeps no checkpoint."""
        return False

    def execute(self, *, resume: bool, progress: Progress | None) -> dict[str, Any]:
        """Fit the model (on one torch thread, see :func:`train_maxent`); return its metrics."""
        with torch_threads(1):
            return _train(self, progress)


def maxent_root(run: Run) -> Path:
    """Return RUN/maxent (one folder per trained MaxEnt IRL model)."""
    return run.root / ROOT


def as_spec(spec: MaxEntSpec | None, fields: dict[str, Any]) -> MaxEntSpec:
    """Return ``spec`` (default: MaxEntSpec's defaults) with ``fields`` (MaxEntSpec's)."""
    return replace(spec or MaxEntSpec(), **fields)


# --- likelihood, ranking, training -------------------------------------------------------------


def cost_maps(model: nn.Module, times: torch.Tensor, blank: torch.Tensor) -> np.ndarray:
    """Return the learned costs [day, slot, 8, R, C] of the filled current maps ``times`` with
    their ``blank`` flags (nats; inf: no move)."""
    out = np.empty(tuple(times.shape), dtype=np.float64)
    with torch.no_grad():
        for d in range(int(times.shape[0])):
            c = model(times[d], blank[d]).double().numpy()
            out[d] = np.where(c < BIG / 2, c, np.inf)
    return out


def batch_logits(
    model: MaxEntCost, data: MaxEntData, b: np.ndarray, cfg: MaxEntConfig
) -> torch.Tensor:
    """Return the soft policy's logits [len(b), 8] at the states of demonstrations ``b``
    (one soft value iteration per (day, slot, destination) group), differentiable."""
    d = data.demos
    day, slot, row, col, dest = d.states(b)
    _, first, which = np.unique(data.key(b), return_index=True, return_inverse=True)
    ds = day[first] * data.times.shape[1] + slot[first]
    maps, inv = np.unique(ds, return_inverse=True)
    md, ms = np.divmod(maps, data.times.shape[1])
    cost = model(data.times[md, ms], data.blank[md, ms])[torch.from_numpy(inv)]
    goal = goal_mask(torch.from_numpy(dest[first]), data.grid.rows, data.grid.cols)
    v = soft_values(cost, goal, iters=cfg.max_iters(data.grid.step_cap), tol=cfg.tol)
    return action_logits(cost, v, *(torch.from_numpy(x) for x in (which, row, col)))


def loglik(
    model: MaxEntCost, data: MaxEntData, idx: np.ndarray, cfg: MaxEntConfig
) -> tuple[float, int]:
    """Return (mean log-likelihood of the demonstrations ``idx``, most soft backups any group
    needed); NaN for none."""
    if not len(idx):
        return float("nan"), 0
    total, most = 0.0, 0
    rows, cols = data.grid.rows, data.grid.cols
    with torch.no_grad():
        for b in grouped_batches(data.key(idx), cfg.batch, np.random.default_rng(0)):
            b = idx[b]
            day, slot, row, col, dest = data.demos.states(b)
            _, first, which = np.unique(data.key(b), return_index=True, return_inverse=True)
            cost = model(data.times[day[first], slot[first]], data.blank[day[first], slot[first]])
            goal = goal_mask(torch.from_numpy(dest[first]), rows, cols)
            v, n = iterate_values(
                cost, goal, temperature=1.0, iters=cfg.max_iters(data.grid.step_cap), tol=cfg.tol
            )
            logits = action_logits(cost, v, *(torch.from_numpy(x) for x in (which, row, col)))
            a = torch.from_numpy(data.demos.action[b])
            total += float(torch.log_softmax(logits, dim=1).gather(1, a[:, None]).sum())
            most = max(most, n)
    return total / len(idx), most


def score(
    model: MaxEntCost, data: MaxEntData, idx: np.ndarray, cfg: MaxEntConfig
) -> dict[str, float]:
    """Return top-1 / top-2 of the router's ranking on the demonstrations ``idx``, their count,
    the mean log-likelihood of at most ``max_eval_demos`` of them (whole groups drawn with a
    fixed seed) and the most soft backups a group needed (NaN where there are none)."""
    if not len(idx):
        nan = float("nan")
        return {"top1": nan, "top2": nan, "loglik": nan, "n": 0, "vi_iters": 0}
    d = data.demos
    day, slot, row, col, dest = d.states(idx)
    top = rank_actions(cost_maps(model, data.times, data.blank), day, slot, row, col, dest, 2)
    hit1 = top[:, 0] == d.action[idx]
    hit2 = hit1 | (top[:, 1] == d.action[idx])
    some = draw_groups(data, idx, cfg.max_eval_demos, np.random.default_rng(cfg.seed + 2))
    ll, iters = loglik(model, data, some, cfg)
    return {
        "top1": float(hit1.mean()),
        "top2": float(hit2.mean()),
        "loglik": ll,
        "n": len(idx),
        "vi_iters": iters,
    }


def draw_groups(
    data: MaxEntData, idx: np.ndarray, limit: int | None, rng: np.random.Generator
) -> np.ndarray:
    """Return the demonstrations of whole groups of ``idx``, drawn at random until ``limit``."""
    if limit is None or len(idx) <= limit:
        return idx
    groups = grouped_batches(data.key(idx), 1, rng)
    sizes = np.cumsum([len(g) for g in groups])
    take = int(np.searchsorted(sizes, limit)) + 1
    return np.sort(idx[np.concatenate(groups[:take])])


def run_epoch(
    model: MaxEntCost,
    opt: torch.optim.Optimizer,
    data: MaxEntData,
    cfg: MaxEntConfig,
    rng: np.random.Generator,
    progress: Progress | None = None,
    task: str = "maxent epoch",
) -> float:
    """Train one epoch on the fitting demonstrations (``max_train_demos`` of them, in whole
    groups); return the mean loss (negative log-likelihood per demonstration + prior)."""
    fit = data.demos.of_role("fit")
    idx = draw_groups(data, fit, cfg.max_train_demos, rng)
    batches = [idx[b] for b in grouped_batches(data.key(idx), cfg.batch, rng)]
    losses = []
    for i, b in enumerate(batches):
        a = torch.from_numpy(data.demos.action[b])
        nll = functional.cross_entropy(batch_logits(model, data, b, cfg), a)
        loss = nll + model.prior(len(fit))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if progress:
            progress(task, i + 1, len(batches))
    return float(np.mean(losses))


def _better(new: dict[str, float], best: dict[str, float]) -> bool:
    """Return whether validation scores ``new`` beat ``best`` (top-1, then log-likelihood)."""
    if not np.isfinite(best["top1"]):
        return True
    return (new["top1"], new["loglik"]) > (best["top1"], best["loglik"])


def fit_model(
    model: MaxEntCost,
    data: MaxEntData,
    cfg: MaxEntConfig,
    *,
    progress: Progress | None = None,
    task: str = METHOD,
) -> tuple[list[dict[str, float]], int]:
    """Train ``model`` for ``cfg.epochs`` epochs and keep the best validation epoch (epoch 0,
    the start, included); return the log (one row per epoch, 0 first) and the kept epoch."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    val = draw_groups(
        data, data.demos.of_role("val"), cfg.max_eval_demos, np.random.default_rng(cfg.seed + 1)
    )
    best = score(model, data, val, cfg)
    log = [{"epoch": 0, "loss": float("nan"), **best, "seconds": 0.0}]
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    kept = 0
    for epoch in range(1, cfg.epochs + 1):
        t0 = time.perf_counter()
        loss = run_epoch(model, opt, data, cfg, rng, progress, f"{task} epoch {epoch}/{cfg.epochs}")
        now = score(model, data, val, cfg)
        log.append({"epoch": epoch, "loss": loss, **now, "seconds": time.perf_counter() - t0})
        if _better(now, best) or not len(val):
            best, best_state = now, {k: v.clone() for k, v in model.state_dict().items()}
            kept = epoch
    model.load_state_dict(best_state)
    return log, kept


# --- the stage ---------------------------------------------------------------------------------


def train_maxent(
    run: Path | Run,
    spec: MaxEntSpec | None = None,
    *,
    name: str | None = None,
    cfg: MaxEntConfig | None = None,
    progress: Progress | None = None,
    threads: int | None = 1,
    **fields: Any,
) -> dict[str, Any]:
    """Fit the MaxEnt IRL baseline of ``spec`` (with ``fields``, MaxEntSpec's) on RUN; write
    RUN/maxent/<name>/ and return its metrics. ``cfg``: the settings a spec does not name.

    ``threads``: torch's intra-op threads while training (restored after; None: leave them).
    One by default: a batch's tensors are small, and on a busy two-core machine two threads
    made each soft backup several times slower, not faster.
    """
    stage = MaxEntStage.of(run, as_spec(spec, fields), name=name, cfg=cfg)
    with torch_threads(threads):
        return _train(stage, progress)


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (None: as they are), then restore them."""
    before = torch.get_num_threads()
    if n is not None:
        if n < 1:
            raise MaxEntError(f"--threads {n}: need at least 1")
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _train(job: MaxEntStage, progress: Progress | None) -> dict[str, Any]:
    """:func:`train_maxent` under its thread setting."""
    split = job.split
    data, roles = load_data(job.run, split)
    if not len(data.demos.of_role("fit")):
        raise RunError(f"{job.run.root}: no training demonstrations in the '{split}' split")
    fp = job.fingerprint()  # after loading: the first stage writes split.json
    job.run.clear_done(job.out)  # until this training has finished
    job.out.mkdir(parents=True, exist_ok=True)
    model = MaxEntCost(data.grid.rows, data.grid.cols, data.typical_s, job.cfg)
    t0 = time.perf_counter()
    log, kept = fit_model(model, data, job.cfg, progress=progress, task=job.name)
    metrics = model_metrics(job, model, data, log, kept, time.perf_counter() - t0)
    save_outputs(job, model, data, log, metrics)
    job.run.mark_done(job.out, fp, name=job.name, method=METHOD, split=split_info(roles))
    return metrics


def model_metrics(
    job: MaxEntStage,
    model: MaxEntCost,
    data: MaxEntData,
    log: list[dict[str, float]],
    kept: int,
    seconds: float,
) -> dict[str, Any]:
    """Return metrics.json's content: validation and test scores of the kept epoch."""
    d = data.demos
    epochs = [r["seconds"] for r in log[1:]]
    return {
        "method": METHOD,
        "split": job.split,
        "seed": job.cfg.seed,
        "config": asdict(job.cfg),
        "epoch": kept,
        "val": score(model, data, d.of_role("val"), job.cfg),
        "test": score(model, data, d.of_role("test"), job.cfg),
        "parameters": sum(p.numel() for p in model.parameters()),
        "seconds_per_epoch": float(np.mean(epochs)) if epochs else 0.0,
        "seconds": seconds,
        "learned": {
            "log_scale": model.log_scale.item(),
            "w_log": model.w_log.item(),
            "w_blank": model.w_blank.item(),
            "w_dir": model.w_dir.detach().tolist(),
            "bias_abs_mean": float(model.bias.detach().abs().mean()),
        },
    }


def save_outputs(
    job: MaxEntStage,
    model: MaxEntCost,
    data: MaxEntData,
    log: list[dict[str, float]],
    metrics: dict[str, Any],
) -> None:
    """Write weights.npz, config.json, log.csv and metrics.json."""
    out = job.out
    save_model_weights(model, out / WEIGHTS)
    config = {
        "method": METHOD,
        "split": job.split,
        "rows": data.grid.rows,
        "cols": data.grid.cols,
        "typical_s": data.typical_s,
        "config": asdict(job.cfg),
    }
    write_json(out / CONFIG, config)
    with open(out / LOG, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=LOG_FIELDS)
        w.writeheader()
        w.writerows(log)
    write_json(out / METRICS, metrics)


# --- trained models ---------------------------------------------------------------------------


def discover_maxent(run: Path | Run) -> list[Path]:
    """Return the folders RUN/maxent/<name>/ that hold trained weights, sorted by name."""
    r = run if isinstance(run, Run) else Run(run)
    return sorted(p.parent for p in maxent_root(r).glob(f"*/{WEIGHTS}"))


def model_files(run: Path | Run) -> list[Path]:
    """Return every trained model's weights and config (what an evaluation's fingerprint needs)."""
    return [d / f for d in discover_maxent(run) for f in (WEIGHTS, CONFIG) if (d / f).exists()]


def read_config(model_dir: Path) -> dict[str, Any]:
    """Return RUN/maxent/<name>/config.json; MaxEntError if it is missing or not JSON."""
    path = model_dir / CONFIG
    try:
        cfg: dict[str, Any] = json.loads(path.read_text())
    except FileNotFoundError:
        raise MaxEntError(f"{path}: missing; train the model with `cabbie maxent`") from None
    except json.JSONDecodeError as exc:
        raise MaxEntError(f"{path}: line {exc.lineno}: not valid JSON") from None
    except UnicodeDecodeError:
        raise MaxEntError(f"{path}: not text (a damaged file?)") from None
    return cfg


def load_model(model_dir: Path) -> tuple[MaxEntCost, dict[str, Any]]:
    """Return the trained cost model of RUN/maxent/<name> and its config.json."""
    info = read_config(model_dir)
    try:
        cfg = MaxEntConfig.from_dict(dict(info["config"]))
        rows, cols, typical = int(info["rows"]), int(info["cols"]), float(info["typical_s"])
    except (KeyError, TypeError, ValueError) as exc:
        raise MaxEntError(f"{model_dir / CONFIG}: not a maxent config ({exc})") from None
    model = load_weights(MaxEntCost(rows, cols, typical, cfg), model_dir / WEIGHTS)
    model.eval()
    return model, info


def trained_models(run: Path | Run, split: str) -> dict[str, MaxEntCost]:
    """Return every trained model of RUN by name; RunError if one was trained on another split
    than ``split``."""
    r = run if isinstance(run, Run) else Run(run)
    out = {}
    for d in discover_maxent(r):
        model, info = load_model(d)
        if info.get("split") != split:
            raise RunError(
                f"{d} was trained on the '{info.get('split')}' split, the evaluation uses "
                f"'{split}'; retrain it with `cabbie maxent --run {r.root} --split {split}`"
            )
        out[d.name] = model
    return out
