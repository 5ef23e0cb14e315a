from __future__ import annotations

import json
import os
import pickle
import re
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.errors import CabbieError
from cabbie.forecast.data import Scaler
from cabbie.forecast.job import ForecastStage, run_forecast
from cabbie.forecast.metrics import paired, scores
from cabbie.forecast.models import Baseline, GPForecaster, Hooks
from cabbie.forecast.neural import NeuralForecaster, masked_rmse
from cabbie.forecast.registry import FORECASTERS, load_forecaster, make_forecaster
from cabbie.forecast.settings import PRESETS, ForecastSettings, ForecastSpec, parse_models
from cabbie.forecast.store import CheckpointError
from cabbie.known import FORECAST_FLOOR_S, forecast_maps
from cabbie.run import HISTORY_DAYS, Run, RunError, SplitError, read_split, split_days
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.stages import is_done


def test_split_is_by_whole_days_in_time_order() -> None:
    s = split_days(21, m=4)
    assert s.fit == tuple(range(4, 16)) and s.val == (16, 17) and s.test == (18, 19, 20)
    assert len(s.train) == 14 and s.role(2) == "history" and s.role(19) == "test"
    with pytest.raises(SplitError, match="8 days leave 4 target days"):
        split_days(8, m=4)


def _growing(days: int = 14, slots: int = 6, size: int = 4, seed: int = 0) -> np.ndarray:
    """Maps that grow 8% a day (history lags) with a slot pattern, noise and blanks."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(60, 120, (1, 1, 8, size, size))
    slot = 1 + 0.5 * np.sin(np.arange(slots) / slots * np.pi)[None, :, None, None, None]
    day = (1.08 ** np.arange(days))[:, None, None, None, None]
    ttm = base * slot * day * rng.lognormal(0, 0.03, (days, slots, 8, size, size))
    ttm[rng.random(ttm.shape) < 0.1] = np.nan
    return ttm.astype(np.float32)


def test_baselines() -> None:
    ttm = _growing()
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    days = list(s.test)
    for name, expect in (
        ("last", lambda d: ttm[d, :-1]),
        ("yesterday", lambda d: ttm[d - 1]),
        ("ha", lambda d: np.nanmean(ttm[d - 4 : d], axis=0)),
    ):
        pred = Baseline(name).fit(ttm, list(s.fit), list(s.val)).predict(ttm, days)
        for i, d in enumerate(days):
            got = pred[i, 1:] if name == "last" else pred[i]
            want = expect(d)
            ok = np.isfinite(want)
            np.testing.assert_allclose(got[ok], want[ok], rtol=1e-5)
            assert np.isfinite(pred).all()  # blanks fall back to the climatology


def test_scores_are_masked_and_pooled() -> None:
    real = np.array([[100.0, np.nan, 50.0], [200.0, 10.0, np.nan]])
    pred = np.array([[110.0, 5.0, np.nan], [180.0, 20.0, 7.0]])
    s = scores(pred, real)
    assert s["n"] == 3
    assert s["rel_error"] == pytest.approx((0.1 + 0.1 + 1.0) / 3)
    assert s["mae"] == pytest.approx((10 + 20 + 10) / 3)
    assert s["rmse"] == pytest.approx(np.sqrt((100 + 400 + 100) / 3))
    loss = masked_rmse(
        torch.tensor([1.0, 5.0, 3.0]),
        torch.tensor([0.0, 0.0, 3.0]),
        torch.tensor([True, False, True]),
    )
    assert float(loss) == pytest.approx(np.sqrt(0.5))


@pytest.mark.parametrize("name", ["ha", "gp", "lstm"])
def test_test_days_never_leak_into_fitting(name: str) -> None:
    ttm = _growing()
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    scrambled = ttm.copy()
    scrambled[list(s.test)] = 9999.0  # anything at all on the test days
    preds = []
    for data in (ttm, scrambled):
        if name == "gp":
            model = GPForecaster(n_train=200)
        elif name == "lstm":
            model = NeuralForecaster("lstm", replace(PRESETS["fast"], epochs=3))
        else:
            model = Baseline("ha")
        model.fit(data, list(s.fit), list(s.val))
        preds.append(model.predict(data, list(s.val)))
    np.testing.assert_array_equal(preds[0], preds[1])
    sc = Scaler.fit(ttm, list(s.fit))
    sc2 = Scaler.fit(scrambled, list(s.fit))
    assert sc.mean_ == sc2.mean_ and np.array_equal(sc.climatology_, sc2.climatology_)


def _ring(n: int) -> np.ndarray:
    """Links of n road segments in a one-way ring (segment i feeds i + 1)."""
    return np.stack([np.arange(n), (np.arange(n) + 1) % n])


@pytest.mark.parametrize(
    ("name", "edges"), [("lstm", False), ("convlstm", False), ("lstm", True), ("dcrnn", True)]
)
def test_neural_models_learn_what_history_misses(name: str, edges: bool) -> None:
    ttm = _growing(days=16, size=2 if edges else 4)
    if edges:  # such series as [day, slot, edge]: a road network's maps (32 segments)
        ttm = ttm.reshape(*ttm.shape[:2], -1)
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    adjacency = _ring(ttm.shape[2]) if name == "dcrnn" else None
    model = NeuralForecaster(name, PRESETS["fast"], adjacency=adjacency)
    net = model.fit(ttm, list(s.fit), list(s.val))
    test = list(s.test)
    ha = Baseline("ha").fit(ttm, list(s.fit), list(s.val)).predict(ttm, test)
    e_net = scores(net.predict(ttm, test), ttm[test])["rel_error"]
    e_ha = scores(ha, ttm[test])["rel_error"]
    assert e_ha > 0.15  # the mean of 4 prior days lags a growth of 8% a day
    assert e_net < 0.8 * e_ha  # an untrained residual net would score about e_ha


def test_resume_continues_from_the_checkpoint(tmp_path: Path) -> None:
    ttm = _growing()
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    ck = tmp_path / "ck.pt"
    p4, p8 = (
        replace(PRESETS["fast"], epochs=4, patience=99),
        replace(PRESETS["fast"], epochs=8, patience=99),
    )
    first = NeuralForecaster("lstm", p4, checkpoint=ck).fit(ttm, list(s.fit), list(s.val))
    resumed = NeuralForecaster("lstm", p8, checkpoint=ck, resume=True).fit(
        ttm, list(s.fit), list(s.val)
    )
    straight = NeuralForecaster("lstm", p8).fit(ttm, list(s.fit), list(s.val))
    assert len(resumed.log_) == 8 and resumed.log_[:4] == first.log_
    assert [e["epoch"] for e in resumed.log_] == list(range(8))
    # The checkpoint restores the shuffling RNG too: resumed == uninterrupted, bit for bit.
    assert _losses(resumed) == _losses(straight)
    assert all(torch.equal(a, b) for a, b in zip(*_weights(resumed, straight), strict=True))


def _losses(f: NeuralForecaster) -> list[tuple[float, float]]:
    return [(e["train_rmse"], e["val_rmse"]) for e in f.log_]


def _weights(*fs: NeuralForecaster) -> list[list[torch.Tensor]]:
    return [list(f.net_.state_dict().values()) for f in fs if f.net_ is not None]


@pytest.fixture(scope="module")
def city_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fc")
    simulate_city(CityConfig(days=10, trips_per_day=600, grid_size=(12, 12)), out, report=False)
    return out


def test_forecast_job_writes_out_of_sample_forecasts(city_run: Path) -> None:
    m = run_forecast(city_run, "ha", folds=3)
    z = np.load(city_run / "forecast" / "ha" / "forecast.npz")
    roles = z["role"].tolist()
    assert roles[:4] == ["history"] * 4 and roles[-3:] == ["test"] * 3
    assert np.isnan(z["pred"][:4]).all() and np.isfinite(z["pred"][4:]).all()
    fold = z["fold"]
    train = [i for i, r in enumerate(roles) if r in ("fit", "val")]
    assert set(fold[train]) == {0, 1, 2} and (fold[-3:] == 3).all()
    assert m["vs_gps"]["all"]["n"] > 0 and m["vs_truth"]["all"]["n"] > m["vs_gps"]["all"]["n"]
    assert (city_run / "forecast" / "ha" / "fig6.png").exists()
    assert "| ha | gps |" in (city_run / "forecast" / "table.md").read_text()


def test_routers_read_forecasts_floored_at_a_positive_time(city_run: Path) -> None:
    """A forecaster may extrapolate below 0 (the demo's LSTM and GP did on one entry each); a
    planner's Dijkstra on a negative cost is wrong, so what routers read is floored."""
    run_forecast(city_run, "ha", folds=3)
    path = city_run / "forecast" / "ha" / "forecast.npz"
    original = path.read_bytes()
    z = dict(np.load(path))
    fit = np.flatnonzero(z["role"] == "fit")
    z["pred"][fit[0], 0, 0, 0, 0], z["pred"][fit[0], 0, 1, 0, 0] = -5.0, 0.25
    np.savez(path, **z)
    try:
        pred = forecast_maps(Run(city_run), "ha", fit)
    finally:
        path.write_bytes(original)
    assert pred[fit[0], 0, 0, 0, 0] == pred[fit[0], 0, 1, 0, 0] == FORECAST_FLOOR_S
    assert np.isnan(pred[0]).all()  # history days have no forecast, floored or not
    finite = np.isfinite(z["pred"]) & (z["pred"] >= FORECAST_FLOOR_S)
    assert np.array_equal(pred[finite], z["pred"][finite])


def test_folds_0_forecasts_the_test_days_only_and_feeds_no_vin(city_run: Path) -> None:
    m = run_forecast(city_run, "lstm", preset="fast", epochs=2, folds=0)
    z = np.load(city_run / "forecast" / "lstm" / "forecast.npz")
    roles = np.array(z["role"].tolist())
    test = roles == "test"
    assert np.isfinite(z["pred"][test]).all() and np.isnan(z["pred"][~test]).all()
    assert (z["fold"][test] == 0).all() and (z["fold"][~test] == -1).all()
    assert m["vs_gps"]["all"]["n"] > 0 and m["model"]["epochs_run"] == 2
    # the finished stage leaves no checkpoints behind (the paper's are 2.2 GB each)
    assert not list((city_run / "forecast" / "lstm").glob("checkpoint*.pt"))
    with pytest.raises(RunError, match=r"test days only \(--folds 0\).*--folds 3"):
        forecast_maps(Run(city_run), "lstm", np.flatnonzero(roles == "fit"))


def test_forecast_cli(city_run: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(
        app,
        [
            "forecast",
            "--run",
            str(city_run),
            "--model",
            "last,lstm",
            "--preset",
            "fast",
            "--epochs",
            "3",
            "--folds",
            "2",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "Table II" in res.output and "lstm" in res.output
    assert (city_run / "forecast" / "lstm" / "model.pt").exists()
    assert (city_run / "forecast" / "lstm" / "log.csv").read_text().count("\n") == 4
    res = runner.invoke(app, ["forecast", "--run", str(city_run), "--model", "prophet"])
    assert res.exit_code == 2 and "prophet" in res.output


# ---------------------------------------------------------------- one interface, one registry


def test_the_registry_names_every_forecaster_and_refuses_others() -> None:
    assert list(FORECASTERS) == ["last", "yesterday", "ha", "gp", "lstm", "convlstm", "dcrnn"]
    assert parse_models("all") == [n for n in FORECASTERS if n != "dcrnn"]
    assert parse_models("all", "roads") == [n for n in FORECASTERS if n != "convlstm"]
    assert parse_models(" ha, lstm ") == ["ha", "lstm"]
    with pytest.raises(CabbieError, match=r"'prophet': choose from last, yesterday, ha, gp"):
        parse_models("ha,prophet")
    res = CliRunner().invoke(app, ["forecast", "--help"])
    assert res.exit_code == 0
    assert all(name in res.output for name in FORECASTERS)
    assert all(name in res.output for name in PRESETS)


@pytest.mark.parametrize(
    ("settings", "bad"),
    [
        ({"folds": 1}, "--folds 1"),
        ({"folds": -1}, "--folds -1"),
        ({"m": -1}, "--m -1"),
        ({"epochs": 0}, "--epochs 0"),
    ],
)
def test_settings_out_of_range_are_refused(settings: dict[str, int], bad: str) -> None:
    with pytest.raises(CabbieError, match=bad):
        ForecastSettings(**settings)


def test_unknown_names_are_refused_before_any_path_is_built(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with pytest.raises(CabbieError, match=r"'\.\./\.\./escaped': choose from last, .*convlstm"):
        run_forecast(run, "../../escaped")
    with pytest.raises(CabbieError, match=r"'bogus': choose one of paper, default, fast"):
        run_forecast(run, "lstm", preset="bogus")
    with pytest.raises(CabbieError, match="escaped"):
        ForecastSpec("../../escaped")
    assert list(tmp_path.rglob("*")) == []


@pytest.mark.parametrize("name", list(FORECASTERS))
def test_every_forecaster_saves_and_loads_as_arrays_and_json(name: str, tmp_path: Path) -> None:
    ttm = _growing()
    hooks = Hooks()
    if name == "dcrnn":  # a graph forecaster: edge maps and the links between the edges
        ttm = ttm.reshape(*ttm.shape[:2], -1)
        hooks = Hooks(adjacency=_ring(ttm.shape[2]))
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    settings = ForecastSettings(preset="fast", epochs=2)
    model = make_forecaster(name, settings, hooks).fit(ttm, list(s.fit), list(s.val))
    model.save(tmp_path)
    back = load_forecaster(tmp_path)
    assert type(back) is type(model) and back.config() == model.config()
    np.testing.assert_array_equal(back.predict(ttm, list(s.test)), model.predict(ttm, list(s.test)))
    timing = {"fit_seconds", "predict_seconds"}
    assert {k: v for k, v in back.state().items() if k not in timing} == {
        k: v for k, v in model.state().items() if k not in timing
    }
    allowed = {"model.json", "model.npz", "model.pt", "log.csv"}
    assert {p.name for p in tmp_path.iterdir()} <= allowed  # no pickle, no joblib


def test_neural_progress_is_the_one_progress_type() -> None:
    ttm = _growing()
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    calls: list[tuple[str, int, int]] = []
    hooks = Hooks(progress=lambda task, done, total: calls.append((task, done, total)))
    make_forecaster("lstm", ForecastSettings(preset="fast", epochs=2), hooks).fit(
        ttm, list(s.fit), list(s.val)
    )
    assert calls == [("lstm epochs", 1, 2), ("lstm epochs", 2, 2)]


# ---------------------------------------------------------------- no code runs from a file


class _Payload:
    """Unpickling this creates ``marker``: what a crafted checkpoint does with a shell command."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (open, (str(self.marker), "w"))


def _crafted_checkpoint(path: Path, marker: Path) -> Path:
    """Write a checkpoint with every expected key whose weights run code when unpickled."""
    keys = ("model", "optim", "sched", "epoch", "best", "best_state", "stale", "log")
    torch.save({k: _Payload(marker) for k in keys}, path)
    return path


def test_the_crafted_checkpoint_would_run_code(tmp_path: Path) -> None:
    """The payload of the tests below is live: an unsafe load runs it (as 71cf04a's did)."""
    marker = tmp_path / "ran"
    ck = _crafted_checkpoint(tmp_path / "ck.pt", marker)
    torch.load(ck, weights_only=False)
    assert marker.exists()


def test_a_crafted_checkpoint_is_refused_and_runs_no_code(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    ck = _crafted_checkpoint(tmp_path / "checkpoint.pt", marker)
    ttm = _growing()
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    net = NeuralForecaster("lstm", replace(PRESETS["fast"], epochs=2), checkpoint=ck, resume=True)
    with pytest.raises(CheckpointError, match=re.escape(str(ck))):
        net.fit(ttm, list(s.fit), list(s.val))
    # A saved model whose weights file is crafted, and one whose arrays hold a pickled object.
    folder = tmp_path / "model"
    make_forecaster("lstm", ForecastSettings(preset="fast", epochs=1)).fit(
        ttm, list(s.fit), list(s.val)
    ).save(folder)
    _crafted_checkpoint(folder / "model.pt", marker)
    with pytest.raises(CheckpointError, match=re.escape(str(folder / "model.pt"))):
        load_forecaster(folder)
    ha = tmp_path / "ha"
    Baseline("ha").fit(ttm, list(s.fit), list(s.val)).save(ha)
    arrays = dict(np.load(ha / "model.npz"))
    arrays["scaler_mean"] = np.array([_Payload(marker)], dtype=object)
    np.savez(ha / "model.npz", **arrays)
    with pytest.raises(CheckpointError, match=re.escape(str(ha / "model.npz"))):
        load_forecaster(ha)
    assert not marker.exists()


def test_damaged_checkpoints_give_a_clear_error(tmp_path: Path) -> None:
    ttm = _growing()
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    p2 = replace(PRESETS["fast"], epochs=2)
    ck = tmp_path / "ck.pt"
    NeuralForecaster("lstm", p2, checkpoint=ck).fit(ttm, list(s.fit), list(s.val))
    good = ck.read_bytes()
    other = NeuralForecaster("lstm", replace(p2, hidden=8), checkpoint=ck, resume=True)
    with pytest.raises(CheckpointError, match="another model or settings"):
        other.fit(ttm, list(s.fit), list(s.val))
    for damaged in (good[: len(good) // 2], b"not a checkpoint", pickle.dumps([1, 2], protocol=2)):
        ck.write_bytes(damaged)
        net = NeuralForecaster("lstm", p2, checkpoint=ck, resume=True)
        with pytest.raises(CheckpointError, match=re.escape(str(ck))):
            net.fit(ttm, list(s.fit), list(s.val))


# ---------------------------------------------------------------- the run's split and stages


@pytest.fixture
def fresh_run(city_run: Path, tmp_path: Path) -> Path:
    """A copy of the city's ingest (no forecasts, no split yet)."""
    out = tmp_path / "run"
    shutil.copytree(city_run, out, ignore=shutil.ignore_patterns("forecast", "split.json"))
    return out


def test_the_split_comes_from_the_run_and_stages_are_fingerprinted(fresh_run: Path) -> None:
    run = Run(fresh_run)

    def done(model: str, **settings: Any) -> bool:
        return is_done(ForecastStage.of(run, ForecastSpec(model, ForecastSettings(**settings))))

    assert not done("ha", folds=2)
    run_forecast(fresh_run, "ha", folds=2)
    n_days = len(np.load(run.forecast_npz("ha"))["day"])
    split = read_split(run.split_path)
    assert split == split_days(n_days, m=HISTORY_DAYS)
    assert np.load(run.forecast_npz("ha"))["role"].tolist() == split.roles(n_days)
    assert done("ha", folds=2)
    assert done("ha", folds=2, preset="fast")  # no setting of ha's
    assert not done("ha", folds=3)
    assert not done("yesterday", folds=2)
    assert not done("lstm", folds=2)
    with pytest.raises(RunError, match="another split"):
        run_forecast(fresh_run, "ha", m=3)
    # The stage is done only while its inputs are the ones it was made from.
    z = dict(np.load(run.ttm))
    z["ttm"] = z["ttm"] * np.float32(1.01)
    np.savez_compressed(run.ttm, **z)
    assert not done("ha", folds=2)


def test_cli_refuses_a_crafted_checkpoint_in_one_line(fresh_run: Path) -> None:
    marker = fresh_run.parent / "ran"
    folder = Run(fresh_run).forecast_dir("lstm")
    folder.mkdir(parents=True)
    _crafted_checkpoint(folder / "checkpoint-fold0.pt", marker)
    res = CliRunner().invoke(
        app,
        [
            *("forecast", "--run", str(fresh_run), "--model", "lstm", "--preset", "fast"),
            *("--epochs", "1", "--folds", "2", "--resume"),
        ],
    )
    assert res.exit_code == 2, res.output
    assert "checkpoint-fold0.pt" in res.output and "Traceback" not in res.output
    assert not marker.exists() and not (folder / "stage.json").exists()
    assert json.loads(Run(fresh_run).split_path.read_text())["m"] == HISTORY_DAYS
    assert not any(p.suffix == ".joblib" for p in fresh_run.rglob("*"))
    assert os.listdir(folder) == ["checkpoint-fold0.pt"]


def test_paired_comparison_against_a_baseline() -> None:
    rng = np.random.default_rng(0)
    real = rng.uniform(30, 120, size=(3, 6, 8, 4, 4))
    real[0, 0] = np.nan  # an unobserved map is not scored
    slot_start = 28800 + 1200 * np.arange(6)
    base = real + rng.normal(0, 20, size=real.shape)
    half = real + (base - real) / 2  # half the error everywhere: a quarter of the MSE
    p = paired(half, base, real, slot_start)
    assert p["all"]["mse_ratio"] == pytest.approx(0.25)
    assert p["all"]["lo"] == pytest.approx(0.25) and p["all"]["hi"] == pytest.approx(0.25)
    assert p["all"]["wins"] == 1.0 and p["all"]["maps"] == 3 * 6 - 1
    noisy = real + rng.normal(0, 20, size=real.shape)  # as good as the baseline, not the same
    q = paired(noisy, base, real, slot_start)
    assert q["all"]["lo"] < 1 < q["all"]["hi"] and 0 < q["all"]["wins"] < 1
    assert q["peak"]["maps"] + q["offpeak"]["maps"] == q["all"]["maps"]
    same = paired(base, base, real, slot_start)
    assert same["all"]["mse_ratio"] == 1.0 and same["all"]["wins"] == 0.0
    flat = (3, 6, -1)  # the same maps as road segments [day, slot, edge]: the same comparison
    e = paired(half.reshape(flat), base.reshape(flat), real.reshape(flat), slot_start)
    assert e["all"] == p["all"]


def test_grid_only_and_graph_only_forecasters_are_refused_on_the_other_network() -> None:
    with pytest.raises(CabbieError, match=r"--model convlstm: needs a grid .*choose from .*dcrnn"):
        ForecastSpec("convlstm", network="roads")
    with pytest.raises(CabbieError, match=r"--model dcrnn: needs a road graph"):
        ForecastSpec("dcrnn")
    with pytest.raises(CabbieError, match=r"--network 'rails': choose one of grid, roads"):
        ForecastSpec("ha", network="rails")
    res = CliRunner().invoke(
        app, ["forecast", "--run", "x", "--network", "roads", "--model", "convlstm"]
    )
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1
    assert "needs a grid" in res.output
