"""Issue 29, `cabbie loop` and `cabbie simulate sumo`: damaged scenario files and caches, bad
options, a SUMO city over another command's run. SUMO parts skip without the ``sumo`` extra."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cabbie.errors import CabbieError
from cabbie.run import ArtifactError
from fuzz.cases29 import SMALL_SUMO, out_is_file, over_run

pytest.importorskip("libsumo")

from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.simulate.sumo.loop_job import cached, parse_days, scenario_file
from cabbie.simulate.sumo.network import read_network
from fuzz.cases29 import cli
from fuzz.check import judge


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "city"
    simulate_city(CityConfig(days=11, trips_per_day=40, grid_size=(6, 6)), run, report=False)
    return run


@pytest.mark.parametrize("text", ["²", "٣", "1²", "-1", "x", "9999999"])
def test_days_must_be_ascii_digits(text: str) -> None:
    with pytest.raises(CabbieError, match="--days"):
        parse_days(text)
    assert parse_days("2") == 2 and parse_days("test") is None


def test_a_sumo_city_over_a_city_run_is_refused_before_simulating(
    city: Path, tmp_path: Path
) -> None:
    v = over_run(city, tmp_path, ["simulate", "sumo", *SMALL_SUMO])
    assert v.outcome == "clear" and not v.lost, v.why
    assert "cabbie simulate city" in v.why and not (tmp_path / "run" / "sumo").exists()


def test_sumo_out_a_file_and_a_huge_grid_are_one_line(tmp_path: Path) -> None:
    v = out_is_file(tmp_path, ["simulate", "sumo", *SMALL_SUMO])
    assert v.outcome == "clear" and not v.lost, v.why
    res = cli("simulate", "sumo", "--out", str(tmp_path / "g"), "--grid", "100000x100000")
    v2 = judge(res)
    assert v2.outcome == "clear" and "--grid" in v2.why and not (tmp_path / "g").exists()


def test_the_loop_on_a_city_run_does_not_advise_overwriting_it(city: Path) -> None:
    v = judge(cli("loop", "--run", str(city)))
    assert v.outcome == "clear" and "new directory" in v.why
    assert f"--out {city}`" not in v.why


def _scenario_run(tmp: Path, config: dict[str, object]) -> Path:
    """The files `_scenario` looks for, with ``config`` as the scenario's settings."""
    for rel in ("sumo/net/net.net.xml", "sumo/equilibrium/load.xml"):
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / rel).write_text("<x/>")
    (tmp / "truth").mkdir()
    (tmp / "truth" / "scenario.json").write_text(json.dumps({"config": config, "days": []}))
    (tmp / "split.json").write_text(json.dumps({"n_days": 0, "fit": [], "val": [], "test": []
                                                , "m": 4}))  # fmt: skip
    return tmp


@pytest.mark.parametrize(
    "config", [{"days": 3, "colour": "red"}, {"days": "many"}, {"grid_size": 5}, [1, 2]]
)
def test_a_scenario_json_this_cabbie_cannot_read_is_one_line(
    tmp_path: Path, config: object
) -> None:
    run = _scenario_run(tmp_path, config)  # type: ignore[arg-type]
    v = judge(cli("loop", "--run", str(run)))
    assert v.outcome == "clear" and "scenario.json" in v.why, v.why


def test_a_truncated_net_is_named(tmp_path: Path) -> None:
    net = tmp_path / "net.net.xml"
    net.write_text('<?xml version="1.0"?>\n<net version="1.20"><location netOffset="0,0"')
    with pytest.raises(ArtifactError, match=r"net\.net\.xml: damaged"):
        scenario_file(net, "cabbie simulate sumo", read_network, net)


def test_a_damaged_cached_simulation_is_simply_redone(tmp_path: Path) -> None:
    p = tmp_path / "sim.json"
    good = {"fingerprint": "f", "vehicles": ["a"], "depart": [0.0], "arrive": [9.0],
            "candidates": 3}  # fmt: skip
    p.write_text(json.dumps(good))
    assert cached(p, "f") == good
    assert cached(p, "other") is None  # stale
    p.write_text(json.dumps(good)[:20])
    assert cached(p, "f") is None  # truncated
    p.write_text(json.dumps({k: v for k, v in good.items() if k != "arrive"}))
    assert cached(p, "f") is None  # a field missing
    p.write_text(json.dumps(good | {"arrive": [1.0, 2.0]}))
    assert cached(p, "f") is None  # lists that do not fit together
    p.write_bytes(b"\xff\xfe")
    assert cached(p, "f") is None
