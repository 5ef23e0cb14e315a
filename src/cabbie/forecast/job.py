"""``cabbie forecast``: fit a model, forecast every target (day, slot), score, write RUN/forecast.

RUN/forecast/<model>/forecast.npz  pred[day, slot, dir, row, col] seconds (NaN on history days),
                                   role[day] (history/fit/val/test), fold[day] (which fit made it)
RUN/forecast/<model>/metrics.json  scores on the test days against the GPS-built maps and, for
                                   the built-in city, the true maps; peak / off-peak / per slot
RUN/forecast/<model>/model.pt|gp.joblib|params.json, log.csv (neural models), fig6.png
RUN/forecast/table.md              Table II: every model forecast so far, side by side

Forecasts of training days are out-of-sample: the training days are cut into ``folds`` groups of
consecutive days and each group is forecast by a model fitted without it, so the VIN never
trains on forecasts that have seen their own targets. Test days are forecast by the model fitted
on the fitting days (validation days for early stopping).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cabbie.forecast.metrics import report
from cabbie.forecast.models import PRESETS, Baseline, Forecaster, GPForecaster
from cabbie.maps import TrafficMaps
from cabbie.run import RunError, Split, split_days, write_json, write_npz

MODELS = ("last", "yesterday", "ha", "gp", "lstm", "convlstm")
AGAINST = {"vs_gps": "gps", "vs_truth": "truth", "vs_truth_observed": "truth where seen"}
Progress = Callable[[str, int, int], None]


def make_model(
    name: str,
    *,
    preset: str = "default",
    m: int = 4,
    checkpoint: Path | None = None,
    resume: bool = False,
    progress: Progress | None = None,
    epochs: int | None = None,
) -> Forecaster:
    """Return an unfitted forecaster by name."""
    if name in ("last", "yesterday", "ha"):
        return Baseline(name, m=m)
    if name == "gp":
        return GPForecaster(m=m)
    if name in ("lstm", "convlstm"):
        from dataclasses import replace

        from cabbie.forecast.neural import NeuralForecaster

        if preset not in PRESETS:
            raise ValueError(f"--preset {preset!r}: choose one of {', '.join(PRESETS)}")
        p = PRESETS[preset] if epochs is None else replace(PRESETS[preset], epochs=epochs)
        tick = (lambda e, n, v: progress(f"{name} epochs", e, n)) if progress else None
        return NeuralForecaster(name, p, m=m, checkpoint=checkpoint, resume=resume, progress=tick)
    raise ValueError(f"--model {name!r}: choose one of {', '.join(MODELS)}")


def _folds(days: tuple[int, ...], k: int) -> list[list[int]]:
    return [list(f) for f in np.array_split(np.array(days), min(k, len(days))) if len(f)]


def run_forecast(
    run: Path,
    name: str,
    *,
    preset: str = "default",
    m: int = 4,
    folds: int = 3,
    resume: bool = False,
    epochs: int | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Forecast with model ``name`` on RUN/ttm.npz and write RUN/forecast/<name>; return metrics."""
    maps = TrafficMaps.load(run / "ttm.npz")
    ttm = maps.ttm
    split = split_days(len(maps.day), m=m)
    out = run / "forecast" / name
    out.mkdir(parents=True, exist_ok=True)
    pred = np.full(ttm.shape, np.nan, dtype=np.float32)
    fold_of = np.full(len(maps.day), -1, dtype=np.int64)

    def fitted(fit: list[int], val: list[int], ck: Path | None) -> Forecaster:
        return make_model(
            name, preset=preset, m=m, checkpoint=ck, resume=resume, progress=progress, epochs=epochs
        ).fit(ttm, fit, val)

    # Out-of-sample forecasts of the training days, one fit per fold.
    train_folds = _folds(split.train, folds)
    for f, held in enumerate(train_folds):
        rest = [d for d in split.train if d not in held]
        model = fitted(rest[:-1] or rest, rest[-1:], out / f"checkpoint-fold{f}.pt")
        pred[held] = model.predict(ttm, held)
        fold_of[held] = f
        if progress:
            progress(f"{name} folds", f + 1, len(train_folds) + 1)
    # The model for the test days.
    final = fitted(list(split.fit), list(split.val), out / "checkpoint.pt")
    pred[list(split.test)] = final.predict(ttm, list(split.test))
    fold_of[list(split.test)] = len(train_folds)
    if progress:
        progress(f"{name} folds", len(train_folds) + 1, len(train_folds) + 1)

    roles = np.array([split.role(d) for d in range(len(maps.day))])
    write_npz(
        out / "forecast.npz",
        pred=pred,
        role=roles,
        fold=fold_of,
        day=maps.day,
        slot_start=maps.slot_start,
        model=np.array(name),
    )
    metrics = _metrics(run, maps, pred, split)
    metrics["model"] = final.state()
    metrics["split"] = {
        "fit": _dates(maps, split.fit),
        "val": _dates(maps, split.val),
        "test": _dates(maps, split.test),
        "folds": len(train_folds),
    }
    _save_model(final, out)
    write_json(out / "metrics.json", metrics)
    from cabbie.forecast.plots import fig6

    fig6(out / "fig6.png", maps, pred, split, name)
    write_table(run)
    return metrics


def _dates(maps: TrafficMaps, days: tuple[int, ...]) -> list[str]:
    return [str(maps.day[d]) for d in days]


def _metrics(run: Path, maps: TrafficMaps, pred: np.ndarray, split: Split) -> dict[str, Any]:
    test = list(split.test)
    out: dict[str, Any] = {"vs_gps": report(pred[test], maps.ttm[test], maps.slot_start)}
    truth_path = run / "truth" / "ttm.npz"
    if truth_path.exists():
        truth = TrafficMaps.load(truth_path)
        if truth.ttm.shape == maps.ttm.shape and truth.day.tolist() == maps.day.tolist():
            real = truth.ttm[test]
            out["vs_truth"] = report(pred[test], real, maps.slot_start)
            # The same, on the entries the GPS saw in the test slot: where a forecast is
            # measurable at all, with a noise-free target.
            seen = np.where(np.isfinite(maps.ttm[test]), real, np.nan)
            out["vs_truth_observed"] = report(pred[test], seen, maps.slot_start)
    return out


def _save_model(model: Forecaster, out: Path) -> None:
    from cabbie.forecast.neural import NeuralForecaster

    if isinstance(model, NeuralForecaster):
        model.save(out / "model.pt")
        model.write_log(out / "log.csv")
    elif isinstance(model, GPForecaster):
        import joblib

        joblib.dump({"gp": model.gp_, "scaler": model.scaler_}, out / "gp.joblib")
    write_json(out / "params.json", model.state())


def load_metrics(run: Path) -> dict[str, dict[str, Any]]:
    """Return the metrics of every model forecast in RUN, by model name (in MODELS order)."""
    root = run / "forecast"
    if not root.exists():
        raise RunError(f"{run}: no forecasts yet; run `cabbie forecast --run {run} --model ha`")
    found = {p.parent.name: json.loads(p.read_text()) for p in root.glob("*/metrics.json")}
    return {
        k: found[k]
        for k in sorted(found, key=lambda k: MODELS.index(k) if k in MODELS else len(MODELS))
    }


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


def table_rows(run: Path) -> list[list[str]]:
    """Return the rows of the prediction table (the paper's Table II and more), TABLE_HEADER."""
    rows = []
    for name, m in load_metrics(run).items():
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


def write_table(run: Path) -> str:
    """Write RUN/forecast/table.md (the paper's Table II and more) and return it."""
    lines = ["| " + " | ".join(TABLE_HEADER) + " |", "|" + "---|" * len(TABLE_HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in table_rows(run)]
    text = (
        "# Forecasts of the next traverse-time map (test days)\n\n"
        + "\n".join(lines)
        + "\n\n"
        + TABLE_NOTE
        + "\n"
    )
    (run / "forecast" / "table.md").write_text(text)
    return text
