"""The README's headline is the demo run's, and the report's recommendation is never hindsight."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from cabbie.evaluation.headline import BEGIN, END, main, readme_block, render, trim
from cabbie.evaluation.kinds import by_kind, method_kind, recommended
from cabbie.run import RunError

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "tests" / "data" / "demo-headline.json"


def test_the_readme_headline_is_what_the_demo_run_renders() -> None:
    """`make demo` rewrites the README's block and this fixture from runs/demo; a number typed
    into the README by hand, or a fixture from another run, fails here."""
    fixture = json.loads(FIXTURE.read_text())
    assert readme_block((REPO / "README.md").read_text()) == render(fixture)


def _row(
    success: float, regret: float, label: str = "", *, hindsight: bool = False
) -> dict[str, Any]:
    stat = {"success": success, "regret": regret, "regret_p90": 2 * regret}
    return {
        "label": label,
        "hindsight": hindsight,  # what the evaluation writes from the router's uses_truth
        "all": {k: {"mean": v, "std": 0.0, "n": 1} for k, v in stat.items()},
    }


def _results(**rows: dict[str, Any]) -> dict[str, Any]:
    for name, row in rows.items():
        row["label"] = row["label"] or name
    return {"cases": 100, "truth": True, "methods": rows}


def test_hindsight_and_records_are_never_recommended() -> None:
    r = _results(
        **{
            "td-oracle": _row(1.0, 0.0, hindsight=True),
            "dijkstra-true-map": _row(1.0, 0.01, hindsight=True),
            "dijkstra-true-last": _row(1.0, 0.02, hindsight=True),
            "lstm-vin-soft-now-own-true": _row(1.0, 0.03, hindsight=True),
            "lstm-vin-soft-now-own": _row(1.0, 0.03, hindsight=True),
            "driver": _row(1.0, 0.02, hindsight=True),
            "driver-true": _row(1.0, 0.01, hindsight=True),
            "maxent-irl": _row(0.99, 0.06),
            "lstm-vin-soft": _row(0.995, 0.055),
            "dijkstra": _row(0.5, 0.27),
        }
    )
    kinds = {m: method_kind(m, row) for m, row in r["methods"].items()}
    assert {m for m, k in kinds.items() if k == "hindsight"} == {
        "td-oracle",
        "dijkstra-true-map",
        "dijkstra-true-last",
        "lstm-vin-soft-now-own-true",
        "lstm-vin-soft-now-own",
    }
    assert {m for m, k in kinds.items() if k == "record"} == {"driver", "driver-true"}
    assert recommended(r) == "lstm-vin-soft"
    assert [m for m, _ in by_kind(r)][:3] == ["maxent-irl", "lstm-vin-soft", "dijkstra"]
    # The flag decides, never the name: a router that declares it reads the truth is
    # hindsight whatever it is called, and a row without the flag is refused.
    r["methods"]["lstm-vin-soft"]["hindsight"] = True
    assert method_kind("lstm-vin-soft", r["methods"]["lstm-vin-soft"]) == "hindsight"
    assert recommended(r) == "maxent-irl"
    del r["methods"]["maxent-irl"]["hindsight"]
    with pytest.raises(RunError, match="no 'hindsight' flag"):
        recommended(r)


def test_the_recommendation_weighs_success_before_regret() -> None:
    # Dijkstra fails half its routes: its regret over the rest cannot make it the answer.
    r = _results(dijkstra=_row(0.5, 0.01), vin=_row(0.995, 0.06), maxent=_row(0.99, 0.05))
    assert recommended(r) == "maxent"  # within 1 point of the best success, lower regret
    r["methods"]["maxent"] = _row(0.98, 0.05, "maxent")
    assert recommended(r) == "vin"
    assert recommended(_results(**{"td-oracle": _row(1.0, 0.0, hindsight=True)})) is None


def test_the_headline_reads_only_what_trim_keeps_and_replaces_only_its_block(
    tmp_path: Path,
) -> None:
    r = _results(
        **{
            "lstm-vin-soft": _row(0.995, 0.056, "LSTM-VIN (soft planner)"),
            "td-oracle": _row(1, 0, hindsight=True),
        }
    )
    r["methods"]["lstm-vin-soft"]["all"]["top1"] = {"mean": 0.8, "std": 0, "n": 1}  # not read
    r["bootstrap"] = {}
    block = render(r)
    assert block == render(trim(r)) and block.startswith(BEGIN) and block.endswith(END)
    assert "**LSTM-VIN (soft planner)**, is 5.6% (p90 11.2%, 99.5% of routes succeed)" in block
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{BEGIN}\nold 1.0%\n{END}\n\nrest\n")
    results = tmp_path / "results.json"
    results.write_text(json.dumps(r))
    main([str(results), "--readme", str(readme), "--fixture", str(tmp_path / "f.json")])
    assert readme.read_text() == f"# x\n\n{block}\n\nrest\n"
    assert render(json.loads((tmp_path / "f.json").read_text())) == block
    with pytest.raises(RunError, match="no headline block"):
        readme_block("# a README without one")
