"""``cabbie forecast``: fit a model, forecast every target (day, slot), score, write RUN/forecast.

On ``--network roads`` the same stage reads the edge maps RUN/roads/etm.npz and writes the same
files under RUN/roads/forecast/ (pred[day, slot, edge]); the split of days is the run's one.

RUN/forecast/<model>/forecast.npz  pred[day, slot, dir, row, col] seconds (NaN on history days),
                                   role[day] (history/fit/val/test), fold[day] (which fit made it)
RUN/forecast/<model>/metrics.json  scores on the test days against the GPS-built maps and, for
                                   the built-in city, the true maps; peak / off-peak / per slot
RUN/forecast/<model>/model.json, model.npz (+ model.pt, log.csv for the neural models): the
                                   test days' model (forecast.store; no pickles), params.json
RUN/forecast/<model>/fig6.png, stage.json (the fingerprint of the finished stage)
RUN/forecast/table.md              Table II: every model forecast so far, side by side

Forecasts of training days are out-of-sample: the training days are cut into ``folds`` groups of
consecutive days and each group is forecast by a model fitted without it, so the VIN never
trains on forecasts that have seen their own targets. Test days are forecast by the model fitted
on the fitting days (validation days for early stopping). ``folds = 0`` forecasts the test days
only (Table II of an expensive model, e.g. the paper's preset): fold -1 and NaN on the training
days, and no VIN may train on it (vin.rewards.forecast_maps refuses it).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from cabbie.forecast.data import SlotMaps
from cabbie.forecast.metrics import paired, report
from cabbie.forecast.models import Forecaster, Hooks
from cabbie.forecast.plots import fig6, road_map
from cabbie.forecast.registry import FORECASTERS, check_model, make_forecaster
from cabbie.forecast.settings import ForecastSettings, ForecastSpec
from cabbie.grid import DIRECTION_NAMES
from cabbie.maps import TrafficMaps
from cabbie.progress import Progress
from cabbie.roads.edgemaps import EdgeMaps
from cabbie.roads.network import read_network
from cabbie.run import (
    STAGE,
    Run,
    RunError,
    Split,
    fingerprint,
    read_npz,
    write_json,
    write_npz,
)

AGAINST = {"vs_gps": "gps", "vs_truth": "truth", "vs_truth_observed": "truth where seen"}
METRICS = "metrics.json"
PARAMS = "params.json"
#: The fingerprint the folder's checkpoints were made with: only those may be resumed from.
CHECKPOINTS = "checkpoints.json"
FIG6 = "fig6.png"
#: The road network coloured by the forecast of one test slot (roads only).
ROAD_MAP = "roadmap.png"
TABLE = "table.md"
#: A forecast made more than one slot ahead: RUN/forecast/<model>-h<slots>.
HORIZON_DIR = re.compile(r"[a-z]+-h[0-9]+")


@dataclass(frozen=True)
class ForecastStage:
    """One forecast (a ``stages.Stage``): the spec, the run it reads and the folder it writes,
    RUN/forecast/<model> (RUN/roads/forecast/<model> on the roads)."""

    run: Run
    spec: ForecastSpec
    product = "forecast.npz"

    @classmethod
    def of(cls, run: Path | Run, spec: ForecastSpec) -> ForecastStage:
        """Return the stage that makes ``spec``'s forecast in ``run``."""
        return cls(run if isinstance(run, Run) else Run(run), spec)

    @property
    def label(self) -> str:
        """Return the stage's name in the pipeline's lines."""
        roads = " on roads" if self.spec.network == "roads" else ""
        return f"forecast {self.spec.name}{roads}"

    @property
    def network(self) -> str:
        """Return the network whose maps are forecast (``specs.NETWORKS``)."""
        return self.spec.network

    @property
    def out(self) -> Path:
        """Return RUN/forecast/<model> (RUN/roads/forecast/<model> on the roads)."""
        return self.run.forecast_dir(self.spec.name, self.network)

    def settings(self) -> dict[str, Any]:
        """Return the model's settings (incl. preset, seed and m), the folds and, off the
        grid, the network (a grid forecast's fingerprint is what it was before roads)."""
        config = make_forecaster(self.spec.model, self.spec.settings).config()
        where = {} if self.network == "grid" else {"network": self.network}
        return {
            "model": self.spec.model,
            "folds": self.spec.settings.folds,
            "config": config,
            **where,
        }

    def inputs(self) -> list[Path]:
        """Return the maps, the split and the true maps that metrics.json scores against."""
        r, net = self.run, self.network
        truth = r.truth_maps_of(net)
        graph = [r.road_edges] if net == "roads" else []  # a graph forecaster's links
        return [r.maps_of(net), r.split_path, *([truth] if truth.exists() else []), *graph]

    def fingerprint(self) -> str:
        """Return the fingerprint of settings and inputs."""
        return fingerprint(self.settings(), *self.inputs())

    def resumable(self) -> bool:
        """Return whether RUN/forecast/<model>'s checkpoints were made with exactly these
        settings and inputs, so that a resume continues this forecast (and not another one)."""
        if not all(p.exists() for p in self.inputs()):
            return False
        return _checkpoints_made_with(self.out) == self.fingerprint()

    def execute(self, *, resume: bool, progress: Progress | None) -> dict[str, Any]:
        """Make the forecast; write RUN/forecast/<model> and return its metrics."""
        return _run(self, resume=resume, progress=progress)


def as_spec(spec: ForecastSpec | str, settings: dict[str, Any]) -> ForecastSpec:
    """Return ``spec``, or for a forecaster's name its spec with ``settings`` (ForecastSettings'
    fields: the shorthand ``run_forecast(run, "ha", folds=2)``)."""
    if isinstance(spec, ForecastSpec):
        return replace(spec, settings=replace(spec.settings, **settings)) if settings else spec
    return ForecastSpec(check_model(spec), ForecastSettings(**settings))


def run_forecast(
    run: Path | Run,
    spec: ForecastSpec | str,
    *,
    resume: bool = False,
    progress: Progress | None = None,
    **settings: Any,
) -> dict[str, Any]:
    """Forecast with ``spec`` (or a forecaster's name and ``settings``, :func:`as_spec`) on
    RUN/ttm.npz (RUN/roads/etm.npz for ``spec.network`` roads) and write RUN/forecast/<name>
    (RUN/roads/forecast/<name>); return metrics.

    The days are split as RUN/split.json says (written by the first stage that asks). When every
    output is written, RUN/forecast/<name>/stage.json records the stage's fingerprint
    (``stages.is_done(ForecastStage.of(run, spec))``).
    """
    return _run(ForecastStage.of(run, as_spec(spec, settings)), resume=resume, progress=progress)


def _run(stage: ForecastStage, *, resume: bool, progress: Progress | None) -> dict[str, Any]:
    """Run the forecast ``stage`` (see :func:`run_forecast`)."""
    r, name, settings, net = stage.run, stage.spec.model, stage.spec.settings, stage.network
    out = stage.out
    maps = load_maps(r, net)
    split = r.split(len(maps.day), m=settings.m)
    out.mkdir(parents=True, exist_ok=True)
    (out / STAGE).unlink(missing_ok=True)  # a re-run is not done until it has finished
    fp = stage.fingerprint()
    _claim_checkpoints(out, fp, resume=resume)
    hooks = Hooks(resume=resume, progress=progress, adjacency=adjacency(r, net))
    pred, fold_of, final = _forecast(maps.values, split, name, settings, out, hooks)
    write_npz(
        out / stage.product,
        pred=pred,
        role=np.array(split.roles(len(maps.day))),
        fold=fold_of,
        day=maps.day,
        slot_start=maps.slot_start,
        model=np.array(name),
    )
    metrics = _metrics(r, net, maps, pred, split)
    metrics["model"] = final.state()
    metrics["split"] = {
        "fit": _dates(maps, split.fit),
        "val": _dates(maps, split.val),
        "test": _dates(maps, split.test),
        "folds": int(fold_of.max()),  # the test days' fit comes after the training folds
    }
    final.save(out)
    write_json(out / PARAMS, final.state())
    write_json(out / METRICS, metrics)
    fig6(out / FIG6, maps, pred, split, stage.spec.name)
    if net == "roads":
        _road_figure(r, out / ROAD_MAP, maps, pred, split, stage.spec.name)
    r.mark_done(out, fp, model=name)
    for path in _checkpoint_files(out):  # only an unfinished stage resumes from them
        path.unlink()
    write_table(r.root, net)
    return metrics


def _road_figure(
    r: Run, path: Path, maps: SlotMaps, pred: np.ndarray, split: Split, name: str
) -> None:
    """Draw the roads coloured by the forecast of the first test day's most congested slot
    (by the forecast's mean time over free-flow), beside the GPS-built and the true maps."""
    net = read_network(r.road_nodes, r.road_edges)
    day = split.test[0]
    with np.errstate(invalid="ignore"):
        slot = int(np.nanargmax(np.nanmean(pred[day] / net.free_time, axis=1)))
    hh, mm = divmod(int(maps.slot_start[slot]) // 60, 60)
    when = f"{maps.day[day]} {hh:02d}:{mm:02d}"
    panels = [(f"{name} forecast", pred[day, slot]), ("GPS-built", maps.values[day, slot])]
    if r.truth_maps_of("roads").exists():
        panels.append(("truth", load_maps(r, "roads", truth=True).values[day, slot]))
    road_map(path, net, panels, f"road segments at {when} (local), a test day")


def load_maps(r: Run, network: str, *, truth: bool = False) -> SlotMaps:
    """Return the run's GPS maps (``truth``: the simulator's true maps) of ``network``."""
    path = r.truth_maps_of(network) if truth else r.maps_of(network)
    if network == "roads":
        if not path.exists() and not truth:
            raise RunError(f"{path}: missing; run `cabbie match --run {r.root}` first")
        e = EdgeMaps.load(path)
        ids = e.edge_id
        return SlotMaps(e.etm, e.count, e.day, e.slot_start, e.slot_s, lambda i: f"edge {ids[i]}")
    g = TrafficMaps.load(path)
    shape = g.ttm.shape[2:]

    def cell(i: int) -> str:
        d, row, col = np.unravel_index(i, shape)
        return f"cell ({row}, {col}), direction {DIRECTION_NAMES[d]}"

    return SlotMaps(g.ttm, g.count, g.day, g.slot_start, g.slot_s, cell)


def adjacency(r: Run, network: str) -> np.ndarray | None:
    """Return the road graph's edge-to-edge links [2, L] (edge a's end is edge b's start) for
    a graph forecaster; None on the grid."""
    if network != "roads":
        return None
    net = read_network(r.road_nodes, r.road_edges)
    ids = read_npz(r.etm, ("edge_id",), made_by="cabbie match")["edge_id"]
    if ids.tolist() != net.edge_id.tolist():
        raise RunError(f"{r.etm}: its edges are not those of {r.road_edges}; run `cabbie match`")
    return net.edge_links()


def _checkpoints_made_with(out: Path) -> str | None:
    """Return the fingerprint recorded for ``out``'s checkpoints (None: unknown)."""
    try:
        fp = json.loads((out / CHECKPOINTS).read_text()).get("fingerprint")
    except (OSError, ValueError, AttributeError):
        return None
    return str(fp) if fp is not None else None


def _checkpoint_files(out: Path) -> list[Path]:
    """Return the training checkpoints in ``out`` (one per fold, and the test days' fit)."""
    return sorted(out.glob("checkpoint*.pt"))


def _claim_checkpoints(out: Path, fp: str, *, resume: bool) -> None:
    """Make ``out``'s checkpoints this forecast's (fingerprint ``fp``) before any is written.

    With ``resume`` the checkpoints there must have been made with ``fp`` (RunError otherwise:
    continuing another forecast's training would silently mix the two); without, they go.
    """
    stale = _checkpoint_files(out)
    if resume and stale and _checkpoints_made_with(out) != fp:
        raise RunError(
            f"{stale[0]}: made with other settings or inputs than this forecast (or not by "
            "cabbie); run without --resume to start over"
        )
    if not resume:
        for path in stale:
            path.unlink()
    write_json(out / CHECKPOINTS, {"fingerprint": fp})


def _folds(days: tuple[int, ...], k: int) -> list[list[int]]:
    return [list(f) for f in np.array_split(np.array(days), min(k, len(days))) if len(f)]


def _forecast(
    ttm: np.ndarray,
    split: Split,
    name: str,
    settings: ForecastSettings,
    out: Path,
    hooks: Hooks,
) -> tuple[np.ndarray, np.ndarray, Forecaster]:
    """Return (pred, fold of each day, the test days' model): training days forecast out of
    sample, one fit per fold; test days by the model fitted on the fitting days."""
    pred = np.full(ttm.shape, np.nan, dtype=np.float32)
    fold_of = np.full(ttm.shape[0], -1, dtype=np.int64)

    progress = hooks.progress

    def fitted(fit: list[int], val: list[int], ck: Path) -> Forecaster:
        with_ck = replace(hooks, checkpoint=ck)
        return make_forecaster(name, settings, with_ck).fit(ttm, fit, val)

    train_folds = _folds(split.train, settings.folds) if settings.folds else []
    n_fits = len(train_folds) + 1
    for f, held in enumerate(train_folds):
        rest = [d for d in split.train if d not in held]
        model = fitted(rest[:-1] or rest, rest[-1:], out / f"checkpoint-fold{f}.pt")
        pred[held] = model.predict(ttm, held)
        fold_of[held] = f
        if progress:
            progress(f"{name} folds", f + 1, n_fits)
    final = fitted(list(split.fit), list(split.val), out / "checkpoint.pt")
    pred[list(split.test)] = final.predict(ttm, list(split.test))
    fold_of[list(split.test)] = len(train_folds)
    if progress:
        progress(f"{name} folds", n_fits, n_fits)
    return pred, fold_of, final


def _dates(maps: SlotMaps, days: tuple[int, ...]) -> list[str]:
    return [str(maps.day[d]) for d in days]


def _metrics(
    r: Run, network: str, maps: SlotMaps, pred: np.ndarray, split: Split
) -> dict[str, Any]:
    test = list(split.test)
    values = maps.values
    out: dict[str, Any] = {"vs_gps": report(pred[test], values[test], maps.slot_start)}
    if r.truth_maps_of(network).exists():
        truth = load_maps(r, network, truth=True)
        if truth.values.shape == values.shape and truth.day.tolist() == maps.day.tolist():
            real = truth.values[test]
            out["vs_truth"] = report(pred[test], real, maps.slot_start)
            # The same, on the entries the GPS saw in the test slot: where a forecast is
            # measurable at all, with a noise-free target.
            seen = np.where(np.isfinite(values[test]), real, np.nan)
            out["vs_truth_observed"] = report(pred[test], seen, maps.slot_start)
    return out


def forecast_root(run: Path, network: str = "grid") -> Path:
    """Return RUN/forecast (RUN/roads/forecast on the roads): a folder per model, Table II."""
    return Run(run).forecast_root_of(network)


def load_metrics(run: Path, network: str = "grid") -> dict[str, dict[str, Any]]:
    """Return the metrics of every model forecast in RUN on ``network``, by model name (in
    FORECASTERS order)."""
    if not forecast_root(run, network).exists():
        on = "" if network == "grid" else f" --network {network}"
        raise RunError(f"{run}: no forecasts yet; run `cabbie forecast --run {run}{on} --model ha`")
    r = Run(run)
    paths = {name: r.forecast_dir(name, network) / METRICS for name in forecast_names(r, network)}
    return {name: _read_metrics(p) for name, p in paths.items() if p.exists()}


def forecast_names(r: Run, network: str = "grid") -> list[str]:
    """Return the forecasts' folder names in FORECASTERS order, each model's horizons in
    order ('lstm', 'lstm-h2', 'lstm-h3'; ``ForecastSpec.name``)."""
    root = r.forecast_root_of(network)
    names = []
    for model in FORECASTERS:
        ahead = [p.name for p in root.glob(f"{model}-h*") if HORIZON_DIR.fullmatch(p.name)]
        names += [model, *sorted(ahead, key=lambda n: int(n.rsplit("-h", 1)[1]))]
    return names


def _read_metrics(path: Path) -> dict[str, Any]:
    try:
        data: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise RunError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from exc
    return data


def with_median(s: dict[str, Any]) -> dict[str, Any]:
    """Metrics written before the median was recorded show it as NaN."""
    return {"rel_error_median": float("nan"), **s}


TABLE_HEADER = (
    "model",
    "against",
    "rel. error",
    "median rel.",
    "MSE",
    "MAE",
    "RMSE",
    "entries",
    "rel. error peak",
    "median rel. peak",
    "median rel. off-peak",
)
TABLE_NOTE = (
    "Relative error: the paper's eq. (13), mean |real - predicted| / real over the observed "
    "entries (dominated by the few entries with a tiny real time, hence the median beside "
    "it); 'gps' scores against the maps built from GPS, 'truth' against the built-in city's "
    "true maps, 'truth where seen' against the true maps on the entries the GPS observed in "
    "the test slot."
)
HORIZON_NOTE = (
    " '<model>-h<k>': forecast k slots ahead (today's slots up to k before the target known; "
    "the plain name is 1 slot ahead); ha, yesterday and gp read no slot of the same day and "
    "are the same at every horizon."
)


def table_rows(run: Path, network: str = "grid") -> list[list[str]]:
    """Return the rows of the prediction table (the paper's Table II and more), TABLE_HEADER."""
    rows = []
    for name, m in load_metrics(run, network).items():
        for against, label in AGAINST.items():
            if against not in m:
                continue
            a, pk, op = (with_median(m[against][k]) for k in ("all", "peak", "offpeak"))
            rows.append(
                [
                    name,
                    label,
                    f"{100 * a['rel_error']:.2f}%",
                    f"{100 * a['rel_error_median']:.2f}%",
                    f"{a['mse']:.0f}",
                    f"{a['mae']:.1f}",
                    f"{a['rmse']:.1f}",
                    f"{a['n']:,}",
                    f"{100 * pk['rel_error']:.2f}%",
                    f"{100 * pk['rel_error_median']:.2f}%",
                    f"{100 * op['rel_error_median']:.2f}%",
                ]
            )
    return rows


#: The forecast every other is compared with, entry by entry (the paper's strongest baseline).
BASELINE = "ha"


def against_baseline(r: Run, network: str = "grid") -> str:
    """Return the Markdown table of every forecast's MSE against :data:`BASELINE`'s on the test
    days (``metrics.paired``), or "" when the run has no baseline forecast."""
    if not r.forecast_npz(BASELINE, network).exists():
        return ""
    maps = load_maps(r, network)
    preds = {
        name: read_npz(r.forecast_npz(name, network), ("pred", "role"), made_by="cabbie forecast")
        for name in forecast_names(r, network)
        if r.forecast_npz(name, network).exists()
    }
    base = preds.pop(BASELINE)
    test = base["role"] == "test"
    text = _ratio_table(preds, base["pred"], test, maps.values, maps.slot_start) + (
        "Below 1: the model's squared error is smaller than HA's. Entries where both forecast "
        "and the GPS observed the slot; the interval resamples whole test maps (day, slot).\n"
    )
    truth = r.truth_maps_of(network)
    if network == "roads" and truth.exists():  # a simulator's: the noise-free target
        real = load_maps(r, network, truth=True).values
        seen = np.where(np.isfinite(maps.values), real, np.nan)
        text += "\nThe same against the true maps, on the entries the GPS saw:\n" + _ratio_table(
            preds, base["pred"], test, seen, maps.slot_start
        )
    return f"\n## Against {BASELINE} (the historical average), on the same entries\n" + text


def _ratio_table(
    preds: dict[str, dict[str, np.ndarray]],
    base: np.ndarray,
    test: np.ndarray,
    real: np.ndarray,
    slot_start: np.ndarray,
) -> str:
    """Return the Markdown table of each forecast's paired MSE ratio against ``base``."""
    rows = []
    for name, z in preds.items():
        p = paired(z["pred"][test], base[test], real[test], slot_start)
        rows.append(
            f"| {name} | "
            + " | ".join(
                f"{p[k]['mse_ratio']:.3f} [{p[k]['lo']:.3f}, {p[k]['hi']:.3f}]"
                for k in ("all", "peak", "offpeak")
            )
            + f" | {100 * p['all']['wins']:.0f}% of {p['all']['maps']} |"
        )
    return (
        "\n| model | MSE / HA's, all [95% CI] | peak | off-peak | test maps where lower |\n"
        "|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
    )


def road_figures(r: Run, network: str) -> str:
    """Return the Markdown that shows each forecast's roadmap.png (roads; "" on the grid)."""
    names = [
        n for n in forecast_names(r, network) if (r.forecast_dir(n, network) / ROAD_MAP).exists()
    ]
    if network != "roads" or not names:
        return ""
    return (
        "\n## The roads coloured by each forecast\n\n"
        "Each segment's traverse time over its free-flow time (green 1, red 3 or more, grey no "
        "data) in the forecast, the GPS-built and (simulated runs) the true map, at the first "
        "test day's slot the forecast finds most congested.\n\n"
        + "\n".join(f"![{n}]({n}/{ROAD_MAP})" for n in names)
        + "\n"
    )


def write_table(run: Path, network: str = "grid") -> str:
    """Write RUN/forecast/table.md (RUN/roads/forecast/table.md on the roads: the paper's Table
    II and more) and return it."""
    lines = ["| " + " | ".join(TABLE_HEADER) + " |", "|" + "---|" * len(TABLE_HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(run, network)]
    what = "traverse-time map" if network == "grid" else "edge traverse-time map (roads)"
    text = (
        f"# Forecasts of the next {what} (test days)\n\n"
        + "\n".join(lines)
        + "\n\n"
        + TABLE_NOTE
        + (HORIZON_NOTE if any("-h" in row[0] for row in table_rows(run, network)) else "")
        + "\n"
        + against_baseline(Run(run), network)
        + road_figures(Run(run), network)
    )
    (forecast_root(run, network) / TABLE).write_text(text)
    return text
