"""No router that reads the truth (or the very trips it is scored on) is ever a default, served
unflagged, or driven in the loop; and every router that does not say so really does not.

The list below is written independently of the routers' own declarations (``uses_truth``), so
a router that forgot to declare it fails here, not in production.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cabbie.errors import CabbieError
from cabbie.known import build_known
from cabbie.maps import TrafficMaps
from cabbie.routing.routers import Queries, Setting, make_routers, scoring_maps, truth_maps
from cabbie.run import Run
from cabbie.serve.service import load_service
from cabbie.simulate.sumo.loop_planners import loop_context, loop_routers
from cabbie.vin.train import train
from test_serve import build_served_run

pytestmark = pytest.mark.slow

#: What reads the truth or the scored trips, by method: the oracle, the true-map Dijkstras and
#: the information ceilings (a VIN given the departure slot's own GPS or true map).
HINDSIGHT = {
    "td-oracle",
    "dijkstra-true-map",
    "dijkstra-true-last",
    "simple-vin-now-own",
    "simple-vin-now-own-true",
}


@pytest.fixture(scope="module")
def ceiling_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("hindsight") / "run"
    shutil.copytree(build_served_run(tmp_path_factory.getbasetemp()), run)
    for current in ("own", "own-true"):
        train(run, "simple", preset="demo", epochs=0, score_routes=False, current=current)
    return run


def _plans(run: Path) -> dict[str, list[list[int]]]:
    r = Run(run)
    maps = TrafficMaps.load(r.ttm)
    known = build_known(r, "days", maps=maps)
    truth = truth_maps(r, maps)
    score, _ = scoring_maps(known.filled(maps.ttm), maps.ttm, truth)
    routers = make_routers(Setting(r, known, score, truth is not None, recorded=[]))
    rng = np.random.default_rng(0)
    cells = np.flatnonzero(known.allowed.any(axis=0).ravel())
    n = 40
    q = Queries(
        rng.choice(cells, n),
        rng.choice(cells, n),
        rng.integers(0, len(maps.day), n),
        np.zeros(n, dtype=np.int64),
        np.full(n, float(maps.slot_start[0]) + 60.0),
    )
    return {x.name: [p.tolist() for p in x.plan(q, known)] for x in routers}


def test_the_routers_that_read_the_truth_are_exactly_those_that_say_so(
    ceiling_run: Path, tmp_path: Path
) -> None:
    r = Run(ceiling_run)
    maps = TrafficMaps.load(r.ttm)
    known = build_known(r, "days", maps=maps)
    score, _ = scoring_maps(known.filled(maps.ttm), maps.ttm, truth_maps(r, maps))
    routers = make_routers(Setting(r, known, score, True, recorded=[]))
    assert {x.method for x in routers if x.uses_truth} == HINDSIGHT
    # Behaviour, not only the flag: a different truth moves none of the others' routes.
    other = tmp_path / "other-truth"
    shutil.copytree(ceiling_run, other)
    truth = TrafficMaps.load(Run(other).truth_ttm)
    rng = np.random.default_rng(1)
    truth.ttm = (truth.ttm * rng.uniform(0.3, 3.0, truth.ttm.shape)).astype(np.float32)
    truth.save(Run(other).truth_ttm)
    before, after = _plans(ceiling_run), _plans(other)
    honest = {x.name for x in routers if not x.uses_truth}
    assert {m for m in honest if before[m] != after[m]} == set()
    assert before["td-oracle"] != after["td-oracle"]  # the perturbation is felt where it should


def test_no_hindsight_method_is_the_default_or_served_unflagged(ceiling_run: Path) -> None:
    # A report in which every hindsight method is perfect and every other one poor: the
    # default must still be a method a trip can use.
    results = json.loads(Run(ceiling_run).results.read_text())
    methods = results["methods"]
    for name in (*HINDSIGHT, "simple-vin-now-own"):
        methods.setdefault(name, json.loads(json.dumps(methods["simple-vin"])))
    for name, m in methods.items():
        good = name in HINDSIGHT
        m["all"]["success"]["mean"] = 1.0 if good else 0.5
        m["all"]["regret"]["mean"] = 0.0 if good else 0.3
    Run(ceiling_run).results.write_text(json.dumps(results))
    served = load_service(ceiling_run, warm=False)
    flags = {m: served.methods[m].hindsight for m in served.methods}
    assert {m for m, f in flags.items() if f} == HINDSIGHT
    assert served.default not in HINDSIGHT
    assert served.default in {"dijkstra", "dijkstra-predicted", "maxent-irl", "simple-vin"}


def test_the_loop_drives_no_router_that_reads_the_truth(ceiling_run: Path, tmp_path: Path) -> None:
    ctx = loop_context(Run(ceiling_run))
    driven = loop_routers(ctx.setting, ["vin", "dijkstra", "maxent-irl"])
    assert set(driven) == {"simple-vin", "dijkstra", "maxent-irl"}
    assert not any(r.uses_truth for r in driven.values())
    for name in ("td-oracle", "dijkstra-true-map", "dijkstra-true-last"):
        with pytest.raises(CabbieError, match="reads the truth"):
            loop_routers(ctx.setting, [name])
    only_ceilings = tmp_path / "ceilings"
    shutil.copytree(ceiling_run, only_ceilings)
    shutil.rmtree(only_ceilings / "vin" / "simple-vin")
    with pytest.raises(CabbieError, match="reads the truth"):
        loop_routers(loop_context(Run(only_ceilings)).setting, ["vin"])
