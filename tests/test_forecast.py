from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cabbie.cli import app
from cabbie.forecast.data import Scaler
from cabbie.forecast.job import run_forecast
from cabbie.forecast.metrics import scores
from cabbie.forecast.models import PRESETS, Baseline, GPForecaster
from cabbie.forecast.neural import NeuralForecaster, masked_rmse
from cabbie.run import SplitError, split_days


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
    import torch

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
            from dataclasses import replace

            model = NeuralForecaster("lstm", replace(PRESETS["fast"], epochs=3))
        else:
            model = Baseline("ha")
        model.fit(data, list(s.fit), list(s.val))
        preds.append(model.predict(data, list(s.val)))
    np.testing.assert_array_equal(preds[0], preds[1])
    sc = Scaler.fit(ttm, list(s.fit))
    sc2 = Scaler.fit(scrambled, list(s.fit))
    assert sc.mean_ == sc2.mean_ and np.array_equal(sc.climatology_, sc2.climatology_)


@pytest.mark.parametrize("name", ["lstm", "convlstm"])
def test_neural_models_learn_what_history_misses(name: str) -> None:
    ttm = _growing(days=16)
    s = split_days(len(ttm), m=4, n_test=2, n_val=2)
    net = NeuralForecaster(name, PRESETS["fast"]).fit(ttm, list(s.fit), list(s.val))
    test = list(s.test)
    ha = Baseline("ha").fit(ttm, list(s.fit), list(s.val)).predict(ttm, test)
    e_net = scores(net.predict(ttm, test), ttm[test])["rel_error"]
    e_ha = scores(ha, ttm[test])["rel_error"]
    assert e_ha > 0.15  # the mean of 4 prior days lags a growth of 8% a day
    assert e_net < 0.8 * e_ha  # an untrained residual net would score about e_ha


def test_resume_continues_from_the_checkpoint(tmp_path: Path) -> None:
    from dataclasses import replace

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
    assert len(straight.log_) == 8


@pytest.fixture(scope="module")
def city_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cabbie.simulate.city import CityConfig
    from cabbie.simulate.scenario import simulate_city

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
