"""Training specs: one spelling of each setting (the CLI's options are the spec's fields), names
made by one function and read back from config.json, and the named routers."""

from __future__ import annotations

from dataclasses import asdict, fields
from typing import Any

import pytest
import typer

from cabbie.cli import app
from cabbie.errors import CabbieError
from cabbie.forecast.settings import ForecastSettings, ForecastSpec
from cabbie.presets import PIPELINES, ROUTER_SPECS, PipelineConfig
from cabbie.specs import MAXENT, MaxEntSpec, VINSpec

#: The options that are not a training setting: where, and whether to resume.
RUN_OPTIONS = {"run", "resume"}


def _options(command: str) -> dict[str, Any]:
    """Return the options of ``cabbie COMMAND`` by parameter name, with their defaults."""
    group: Any = typer.main.get_command(app)  # a click group (typer's own click)
    return {p.name: p.default for p in group.commands[command].params if p.name}


def _check_options(
    command: str,
    spec: Any,
    alias: dict[str, str] | None = None,
    other: frozenset[str] = frozenset(),
) -> None:
    """Every field of ``spec`` is an option of ``command`` with the field's default, and every
    option (but RUN_OPTIONS and ``other``) is a field (``alias``: an option's field)."""
    alias, skip = alias or {}, RUN_OPTIONS | other
    options = {alias.get(k, k): v for k, v in _options(command).items() if k not in skip}
    defaults = asdict(spec)
    assert set(options) == set(defaults), command
    for name, default in defaults.items():
        assert options[name] == default, f"cabbie {command} --{name}"


#: The options that pick the road planners (``vin.edgetrain.EdgeSpec``) instead of the grid's.
ROAD_OPTIONS = frozenset({"network", "demos", "clock"})


def test_cabbie_train_has_one_option_per_vin_spec_field_with_its_default() -> None:
    _check_options("train", VINSpec(), alias={"model": "kind"}, other=ROAD_OPTIONS)


def test_cabbie_maxent_has_one_option_per_maxent_spec_field_with_its_default() -> None:
    _check_options("maxent", MaxEntSpec(), other=ROAD_OPTIONS | {"forecast"})


def test_the_road_options_are_edge_spec_fields_with_their_defaults() -> None:
    from cabbie.vin.edgetrain import EdgeSpec

    spec = asdict(EdgeSpec())
    for command in ("train", "maxent"):
        opts = _options(command)
        assert opts["network"] == "grid" and opts["demos"] == spec["demos"]
        assert opts["clock"] == spec["clock"]
        assert set(ROAD_OPTIONS - {"network"}) <= set(spec)


def test_cabbie_forecast_has_one_option_per_forecast_setting_with_its_default() -> None:
    assert _options("forecast")["model"] == "ha"  # one forecaster or several: ForecastSpec.model
    assert _options("forecast")["network"] == ForecastSpec("ha").network  # ForecastSpec.network
    _check_options("forecast", ForecastSettings(), other=frozenset({"model", "network"}))
    assert {f.name for f in fields(ForecastSpec)} == {"model", "settings", "network"}


def test_the_check_sees_a_missing_option() -> None:
    with pytest.raises(AssertionError):
        _check_options("maxent", VINSpec())


@pytest.mark.parametrize(
    ("spec", "name", "method"),
    [
        (VINSpec(kind="simple"), "simple-vin", "simple-vin"),
        (VINSpec(kind="simple", forecast="lstm", seed=1), "simple-vin-s1", "simple-vin"),
        (VINSpec(forecast="lstm"), "lstm-vin", "lstm-vin"),
        (VINSpec(forecast="gp", seed=2), "gp-vin-s2", "gp-vin"),
        (VINSpec(forecast="ha", planner="cost"), "ha-vin-cost", "ha-vin-cost"),
        (VINSpec(forecast="lstm", planner="soft", current="own-true", seed=2),
         "lstm-vin-soft-now-own-true-s2", "lstm-vin-soft-now-own-true"),
        (VINSpec(kind="simple", current="own"), "simple-vin-now-own", "simple-vin-now-own"),
        (MaxEntSpec(), "maxent-irl", "maxent-irl"),
        (MaxEntSpec(seed=3), "maxent-irl-s3", "maxent-irl"),
    ],
)  # fmt: skip
def test_names_are_the_folders_of_trained_models(
    spec: VINSpec | MaxEntSpec, name: str, method: str
) -> None:
    assert (spec.name, spec.method) == (name, method)


def test_a_simple_vin_reads_no_forecast() -> None:
    assert VINSpec(kind="simple", forecast="lstm") == VINSpec(kind="simple")
    assert VINSpec(kind="simple").forecast is None


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"epochs": -1}, "--epochs -1"),
        ({"preset": "slow"}, "--preset 'slow'"),
        ({"kind": "triple"}, "--model 'triple'"),
        ({"planner": "greedy"}, "--planner 'greedy'"),
        ({"current": "tomorrow"}, "--current 'tomorrow'"),
        ({"current": "own", "split": "vehicles"}, "only with --split days"),
        ({"seed": -1}, "--seed -1"),
        ({"forecast": None}, "needs a forecast"),
    ],
)
def test_a_bad_vin_spec_is_refused_naming_the_option(bad: dict[str, Any], message: str) -> None:
    with pytest.raises(CabbieError, match=message):
        VINSpec(**bad)


def test_the_spec_is_read_back_from_config_json_old_and_new() -> None:
    spec = VINSpec(forecast="lstm", planner="soft", current="own", preset="demo", seed=2)
    assert VINSpec.from_config({"spec": spec.to_dict(), "kind": "double"}) == spec
    # A config.json of a model trained before the spec was saved: what train wrote then.
    old = {
        "kind": "double",
        "forecast": "lstm",
        "split": "days",
        "vin": {"k": 20, "planner": "soft", "current": "own"},
        "epochs": 5,
        "seed": 2,
    }
    assert VINSpec.from_config(old).name == "lstm-vin-soft-now-own-s2"
    older = {"kind": "simple", "forecast": None, "vin": {"k": 20}, "seed": 0}  # no planner yet
    assert VINSpec.from_config(older).name == "simple-vin"


def test_named_routers_are_their_specs() -> None:
    assert ROUTER_SPECS["lstm-vin-soft"] == VINSpec(kind="double", forecast="lstm", planner="soft")
    assert ROUTER_SPECS["simple-vin"] == VINSpec(kind="simple")
    assert ROUTER_SPECS["gp-vin"] == VINSpec(forecast="gp")
    assert ROUTER_SPECS[MAXENT] == MaxEntSpec()
    assert all(spec.name == name for name, spec in ROUTER_SPECS.items())


def test_a_pipeline_names_its_vins_once() -> None:
    demo = PIPELINES["demo"].vin_specs()
    assert [s.name for s in demo] == ["simple-vin", "lstm-vin", "gp-vin", "lstm-vin-soft"]
    assert {s.preset for s in demo} == {"demo"} and not any(s.score_routes for s in demo)
    paper = PIPELINES["paper"].vin_specs()
    assert [s.name for s in paper if s.forecast == "gp"] == ["gp-vin", "gp-vin-s1", "gp-vin-s2"]
    with pytest.raises(CabbieError, match="'lstm-vn'"):
        PipelineConfig(vins=("lstm-vn",))
    with pytest.raises(CabbieError, match="not a VIN"):
        PipelineConfig(vins=(MAXENT,))
