"""``cabbie train --network roads`` and ``cabbie maxent --network roads``: the learned road
planners of ``vin.edges`` fitted to the drivers' edge-level demonstrations.

Demonstrations (RUN/roads/demos.parquet): at every edge of a matched trip but its last, the
next edge driven, towards the trip's last edge; a step whose next edge does not leave the
edge's end junction (a gap in the matched route) is dropped and counted. With ``--demos
hindsight`` the fit and val trips' decisions are instead those of their fastest route on the
GPS edge maps of the slots they drove (``hindsight_demos``): what the fleet measured, known
after the fact, so a planner learns which current and predicted times foretell the fastest
route rather than what the drivers did (SUMO's taxis drive far from it). Trips take their
role (fit / val / test) from the run's split of days; fit trips train, the epoch of best
validation likelihood is kept, test trips are only scored. Each step is timed in its own
(day, slot): the costs are those of that slot's current (and predicted) map.

RUN/roads/models/<name>/: weights.npz (the state dict as plain arrays, read with
``allow_pickle=False``), config.json (the spec, the classes), metrics.json (per role: steps,
mean log likelihood, next-edge top-1), stage.json (the fingerprint of settings and inputs: a
re-run with the same ones is skipped). Names: ``maxent-irl`` and ``<forecast>-vin`` (``vin``
without a forecast), ``-s<seed>`` past seed 0.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cabbie.errors import CabbieError
from cabbie.graph import td_plan
from cabbie.known import Known, build_known, road_truth, run_roles, with_true_last
from cabbie.maps import TrafficMaps
from cabbie.progress import Progress
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.run import (
    ArtifactError,
    Run,
    fingerprint,
    read_json,
    read_npz,
    read_parquet,
    write_json,
    write_npz,
)
from cabbie.specs import MAXENT, SEED_LIMIT
from cabbie.vin.edges import (
    EDGE_KINDS,
    EdgeConfig,
    EdgeCost,
    EdgeInputs,
    action_logits,
    hop_diameter,
    soft_values,
    top_classes,
)

WEIGHTS, CONFIG, METRICS = "weights.npz", "config.json", "metrics.json"
DEMO_SOURCES = ("drivers", "hindsight")
EDGE_CURRENTS = ("last", "true")
#: Bumped when training or the model change meaning (part of the fingerprint).
VERSION = 1


@dataclass(frozen=True)
class EdgeSpec:
    """A learned road planner to train: its kind, forecast and training settings."""

    kind: str = "vin"  # "maxent" (MaxEnt IRL) or "vin" (the double-rewarded graph VIN)
    forecast: str | None = "lstm"  # RUN/roads/forecast/<name> (None: none)
    epochs: int = 8
    lr: float = 0.05
    batch: int = 256  # (day, slot, destination) groups per step
    seed: int = 0
    #: What it imitates: "drivers" (their matched routes) or "hindsight" (the fastest route of
    #: each fit and val trip on the GPS edge maps of the slots it drove, a route a system with
    #: the fleet's past measurements can compute; the name gets -td).
    demos: str = "drivers"
    #: The time of day as a feature (``vin.edges.EdgeConfig.clock``; the name gets -clock).
    clock: bool = False
    #: The current map it learns from: "last" (the last complete slot's GPS edge map) or
    #: "true" (that slot's true edge map: complete and exact, as the closed loop's measured
    #: edge times are; a SUMO run only; the name gets -now-true).
    current: str = "last"

    def __post_init__(self) -> None:
        if self.kind not in EDGE_KINDS:
            raise CabbieError(f"--model {self.kind!r} on roads: choose one of {EDGE_KINDS}")
        if self.current not in EDGE_CURRENTS:
            raise CabbieError(f"--current {self.current!r} on roads: choose last or true")
        if self.demos not in DEMO_SOURCES:
            raise CabbieError(f"--demos {self.demos!r}: choose one of {', '.join(DEMO_SOURCES)}")
        if self.epochs < 0 or self.batch < 1 or not 0 <= self.seed < SEED_LIMIT:
            raise CabbieError(f"epochs {self.epochs}, batch {self.batch}, seed {self.seed}")

    @property
    def method(self) -> str:
        """Return the report's row: ``maxent-irl``, ``<forecast>-vin`` or ``vin``."""
        td = ("-clock" if self.clock else "") + ("-td" if self.demos == "hindsight" else "")
        td += "-now-true" if self.current == "true" else ""
        if self.kind == "maxent":
            return MAXENT + td
        return (f"{self.forecast}-vin" if self.forecast else "vin") + td

    @property
    def name(self) -> str:
        """Return RUN/roads/models/<name>."""
        return self.method + (f"-s{self.seed}" if self.seed else "")


@dataclass
class EdgeDemos:
    """Next-edge decisions: at ``node`` (an edge) in (``day``, ``slot``) towards ``dest`` (the
    trip's last edge), the action taken (position in ``graph.actions[node]``)."""

    trip_id: np.ndarray
    day: np.ndarray
    slot: np.ndarray
    node: np.ndarray
    dest: np.ndarray
    action: np.ndarray
    role: np.ndarray
    dropped: int  # steps whose next edge does not leave the edge's end

    def take(self, sel: np.ndarray) -> EdgeDemos:
        f = {k: (v[sel] if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}
        return EdgeDemos(**f)


def edge_demos(run: Run, known: Known) -> EdgeDemos:
    """Return RUN's edge-level decisions with their trips' roles (the module's rule)."""
    maps = TrafficMaps.load(run.ttm)
    cols = ["trip_id", "step", "day", "slot", "edge", "next_edge"]
    t = read_parquet(run.edge_demos, cols, made_by="cabbie match").sort_by(
        [("trip_id", "ascending"), ("step", "ascending")]
    )
    trip = t["trip_id"].to_numpy()
    edge = t["edge"].to_numpy().astype(np.int64)
    nxt = t["next_edge"].to_numpy().astype(np.int64)
    last = np.r_[trip[1:] != trip[:-1], True] if len(trip) else np.zeros(0, bool)
    dest = edge[last][np.cumsum(np.r_[0, last[:-1]])] if len(trip) else edge
    day = maps.day_positions(t["day"])
    trips = read_parquet(run.trips, ["trip_id", "vehicle_id", "day"])
    roles = run_roles(run, maps, trips, known.split).trip
    role_of = dict(zip(trips["trip_id"].to_pylist(), roles.tolist(), strict=True))
    role = np.array([role_of.get(int(i), "none") for i in trip]) if len(trip) else trip
    g = known.graph
    acts = g.actions[edge]  # [n, A]
    hit = (acts >= 0) & (g.dst[np.maximum(acts, 0)] == nxt[:, None])
    found = hit.any(axis=1)
    step = (nxt >= 0) & (day >= 0)
    keep = step & found
    return EdgeDemos(
        trip_id=trip[keep],
        day=day[keep],
        slot=t["slot"].to_numpy().astype(np.int64)[keep],
        node=edge[keep],
        dest=dest[keep],
        action=np.argmax(hit, axis=1)[keep],
        role=role[keep],
        dropped=int((step & ~found).sum()),
    )


def hindsight_demos(run: Run, known: Known, d: EdgeDemos) -> EdgeDemos:
    """Return next-edge decisions along each fit or val trip's fastest route on the filled GPS
    edge maps of the slots driven (time-dependent, from the middle of its departure slot),
    every decision in the trip's departure (day, slot): the planner plans at departure; test
    trips keep the drivers' decisions (they are only scored)."""
    own = known.memo("own-gps", lambda: known.filled(EdgeMaps.load(run.etm).etm.astype(float)))
    learn = np.isin(d.role, ("fit", "val"))
    first = np.flatnonzero(learn & np.r_[True, d.trip_id[1:] != d.trip_id[:-1]])
    if not len(first):
        return d
    maps = TrafficMaps.load(run.ttm)
    t0 = maps.slot_start[d.slot[first]] + known.slot_s / 2  # the departure slot's middle
    paths = td_plan(known.graph, own, d.day[first], known.first_slot_s, known.slot_s,
                    d.node[first], t0, d.dest[first])  # fmt: skip
    g = known.graph
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("trip_id", "day", "slot", "node",
                                                          "dest", "action", "role")}  # fmt: skip
    for i, p in zip(first, paths, strict=True):
        if len(p) < 2 or p[-1] != d.dest[i]:
            continue
        acts = g.actions[p[:-1]]
        a = np.argmax((acts >= 0) & (g.dst[np.maximum(acts, 0)] == p[1:, None]), axis=1)
        n = len(a)
        for k, v in (("trip_id", d.trip_id[i]), ("day", d.day[i]), ("slot", d.slot[i]),
                     ("dest", d.dest[i]), ("role", d.role[i])):  # fmt: skip
            rows[k].append(np.full(n, v))
        rows["node"].append(p[:-1])
        rows["action"].append(a)
    test = d.take(~learn)
    cat = {k: np.concatenate([*v, getattr(test, k)]) for k, v in rows.items()}
    return EdgeDemos(**cat, dropped=d.dropped)


def group_keys(d: EdgeDemos, n_slots: int, n_nodes: int) -> np.ndarray:
    """Return each decision's (day, slot, destination) group key."""
    return (d.day * n_slots + d.slot) * n_nodes + d.dest


def loglik(
    model: EdgeCost, x: EdgeInputs, d: EdgeDemos, sweeps: int, *, grad: bool
) -> tuple[torch.Tensor, np.ndarray]:
    """Return (sum of log likelihoods, top-1 hits) of the decisions ``d``: one soft value
    iteration per (day, slot, destination) group."""
    key = group_keys(d, x.now.shape[1], x.graph.n_nodes)
    _, rep, inv = np.unique(key, return_index=True, return_inverse=True)
    with torch.set_grad_enabled(grad):
        cost = model(x, torch.from_numpy(d.day[rep]), torch.from_numpy(d.slot[rep]))
        v = soft_values(x.graph, cost, torch.from_numpy(d.dest[rep]), sweeps)
        inv_t = torch.from_numpy(inv)
        logits = action_logits(x.graph, cost[inv_t], v[inv_t], torch.from_numpy(d.node))
        logp = torch.log_softmax(logits, dim=-1)
        act = torch.from_numpy(d.action)
        ll = logp.gather(1, act[:, None])[:, 0]
    hits = (logits.argmax(dim=1) == act).numpy()
    return ll.sum(), hits


def score(model: EdgeCost, x: EdgeInputs, d: EdgeDemos, sweeps: int) -> dict[str, float]:
    """Return the mean log likelihood and next-edge top-1 of ``d`` (in chunks of groups)."""
    if not len(d.node):
        return {"steps": 0, "loglik": float("nan"), "top1": float("nan")}
    key = group_keys(d, x.now.shape[1], x.graph.n_nodes)
    groups = np.unique(key)
    total, hits = 0.0, 0
    for chunk in np.array_split(groups, max(1, len(groups) // 512)):
        sel = np.isin(key, chunk)
        ll, h = loglik(model, x, d.take(sel), sweeps, grad=False)
        total, hits = total + float(ll), hits + int(h.sum())
    n = len(d.node)
    return {"steps": n, "loglik": total / n, "top1": hits / n}


def fit(
    model: EdgeCost,
    x: EdgeInputs,
    d: EdgeDemos,
    spec: EdgeSpec,
    sweeps: int,
    progress: Progress | None = None,
) -> list[dict[str, float]]:
    """Train on the fit decisions by Adam over (day, slot, destination) groups; keep the
    weights of the best validation likelihood (epoch 0 included); return the log."""
    fit_d, val_d = d.take(d.role == "fit"), d.take(d.role == "val")
    if not len(fit_d.node):
        raise CabbieError("no edge demonstration on a fitting day: nothing to train on")
    rng = np.random.default_rng(spec.seed)
    torch.manual_seed(spec.seed)
    opt = torch.optim.Adam(model.parameters(), lr=spec.lr)
    key = group_keys(fit_d, x.now.shape[1], x.graph.n_nodes)
    groups = np.unique(key)
    best = score(model, x, val_d, sweeps)
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    log = [{"epoch": 0, **{f"val_{k}": v for k, v in best.items()}}]
    for epoch in range(1, spec.epochs + 1):
        t0 = time.perf_counter()
        perm = rng.permutation(groups)
        total = 0.0
        for b in range(0, len(perm), spec.batch):
            sel = np.isin(key, perm[b : b + spec.batch])
            ll, _ = loglik(model, x, fit_d.take(sel), sweeps, grad=True)
            loss = -ll / max(int(sel.sum()), 1)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(ll.detach())
        val = score(model, x, val_d, sweeps)
        log.append({"epoch": epoch, "fit_loglik": total / len(fit_d.node),
                    **{f"val_{k}": v for k, v in val.items()},
                    "seconds": time.perf_counter() - t0})  # fmt: skip
        if not np.isfinite(best["loglik"]) or val["loglik"] > best["loglik"]:
            best = val
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        if progress:
            progress("train", epoch, spec.epochs)
    model.load_state_dict(best_state)
    return log


def models_root(run: Run) -> Path:
    """Return RUN/roads/models."""
    return run.road_models_root


def train_edges(
    run_dir: Path | Run, spec: EdgeSpec, *, progress: Progress | None = None
) -> dict[str, Any]:
    """Train ``spec`` on RUN's road network; write RUN/roads/models/<name>/ (kept when done
    with the same settings and inputs); return its metrics."""
    run = run_dir if isinstance(run_dir, Run) else Run(run_dir)
    known = build_known(run, "days", network="roads")
    if spec.forecast is not None and spec.forecast not in known.forecasts:
        known.predicted(spec.forecast)  # the one error that names the command to make it
    out = models_root(run) / spec.name
    inputs = [run.etm, run.edge_demos, run.road_edges, run.split_path, run.trips]
    if spec.current == "true":
        truth = road_truth(run, EdgeMaps.load(run.etm))
        if truth is None:
            raise CabbieError(f"--current true: {run.root} has no true edge maps (a SUMO run has)")
        known = with_true_last(known, truth)
        inputs.append(run.truth_etm)
    inputs += [run.road_turns] if run.road_turns.exists() else []  # the turns it may take
    if spec.forecast:
        inputs.append(run.road_forecast_npz(spec.forecast))
    fp = fingerprint({"spec": asdict(spec), "version": VERSION}, *inputs)
    if (out / WEIGHTS).exists() and run.stage_done(out, fp):
        return dict(read_json(out / METRICS, made_by="cabbie train --network roads"))
    assert known.roads is not None
    cfg = EdgeConfig(spec.kind, spec.forecast, top_classes(known.roads), clock=spec.clock)
    model = EdgeCost(cfg)
    x = EdgeInputs(known, cfg)
    d = edge_demos(run, known)
    if spec.demos == "hindsight":
        d = hindsight_demos(run, known, d)
    sweeps = hop_diameter(known.graph)
    t0 = time.perf_counter()
    log = fit(model, x, d, spec, sweeps, progress)
    metrics = {
        "name": spec.name,
        "method": spec.method,
        "sweeps": sweeps,
        "dropped_steps": d.dropped,
        "seconds": time.perf_counter() - t0,
        "log": log,
        **{r: score(model, x, d.take(d.role == r), sweeps) for r in ("fit", "val", "test")},
    }
    out.mkdir(parents=True, exist_ok=True)
    write_npz(out / WEIGHTS, **{k: v.numpy() for k, v in model.state_dict().items()})
    write_json(out / CONFIG, {"spec": asdict(spec), "model": asdict(cfg)})
    write_json(out / METRICS, metrics)
    run.mark_done(out, fp, stage=f"train {spec.name}")
    return metrics


def load_edge_model(model_dir: Path) -> tuple[EdgeCost, EdgeSpec]:
    """Return a trained road planner and its spec (ArtifactError naming a bad file)."""
    made_by = "cabbie train --network roads"
    info = read_json(model_dir / CONFIG, ("spec", "model"), made_by=made_by)
    m, spec = dict(info["model"]), dict(info["spec"])
    unknown = sorted(set(spec) - {f.name for f in fields(EdgeSpec)})
    try:
        if unknown:  # a model of a newer cabbie: refused, not half-read
            raise TypeError(f"spec field {', '.join(unknown)} unknown to this cabbie")
        cfg = EdgeConfig(m["kind"], m["forecast"], tuple(m["classes"]), int(m["hidden"]),
                         bool(m.get("clock", False)))  # fmt: skip
        saved = EdgeSpec(**spec)  # a spec saved before a field came has its default
    except (KeyError, TypeError, ValueError) as e:
        raise ArtifactError(
            f"{model_dir / CONFIG}: not a road planner's config ({e}); retrain with `{made_by}`"
        ) from None
    model = EdgeCost(cfg)
    keys = tuple(model.state_dict())
    z = read_npz(model_dir / WEIGHTS, keys, made_by=made_by)
    model.load_state_dict({k: torch.from_numpy(np.asarray(z[k])) for k in keys})
    model.eval()
    return model, saved


def discover_edge_models(run: Run) -> list[Path]:
    """Return RUN/roads/models/<name>/ of every trained road planner, by name."""
    return sorted(p.parent for p in models_root(run).glob(f"*/{WEIGHTS}"))
