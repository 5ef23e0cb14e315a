"""The README's headline, rendered from a run's results.json, so no number in it is typed.

``make demo`` runs ``python -m cabbie.evaluation.headline runs/demo/report/results.json``: it
rewrites the block between the README's two ``headline`` markers and writes the few numbers
it used to ``tests/data/demo-headline.json``; ``tests/test_headline.py`` fails when the README's
block differs from what that file renders (a number edited by hand, or a demo whose README was
not regenerated).
"""

from __future__ import annotations

import argparse
import json
import re
import textwrap
from pathlib import Path
from typing import Any

from cabbie.evaluation.kinds import recommended
from cabbie.evaluation.report import pct
from cabbie.run import RunError, write_json

BEGIN = "<!-- headline: `make demo` writes this block from runs/demo/report/results.json -->"
END = "<!-- /headline -->"
#: Beside the recommended router, in these words: the paper's LSTM-VIN, the strongest classical
#: baseline and Dijkstra on the current map, each where the run scored it.
OTHERS = {
    "lstm-vin": "the paper's LSTM-VIN",
    "maxent-irl": "MaxEnt IRL",
    "dijkstra": "Dijkstra on the current GPS map",
}
_KEYS = ("success", "regret", "regret_p90")


def trim(results: dict[str, Any]) -> dict[str, Any]:
    """Return the part of results.json the headline reads (the fixture of its test)."""
    methods = {
        m: {
            "label": r["label"],
            "hindsight": r.get("hindsight"),  # kinds.method_kind reads it
            "all": {k: r["all"][k] for k in _KEYS},
        }
        for m, r in results["methods"].items()
    }
    return {"cases": results["cases"], "truth": results["truth"], "methods": methods}


def render(results: dict[str, Any]) -> str:
    """Return the headline block (markers included) of a results.json (or its ``trim``)."""
    best = recommended(results)
    if best is None:
        raise RunError("results.json: no deployable router was scored; no headline to write")
    ms = results["methods"]

    def says(method: str) -> str:
        a = ms[method]["all"]
        return (
            f"{pct(a['regret'])} (p90 {pct(a['regret_p90'], std=False)}, "
            f"{pct(a['success'])} of routes succeed)"
        )

    others = [f"{words} {says(m)}" for m, words in OTHERS.items() if m in ms and m != best]
    where = "true maps" if results["truth"] else "GPS-built maps"
    text = (
        f"On the built-in city ({results['cases']:,} test trips, each route timed on the {where} "
        f"of the slots it meets), the recommended router, **{ms[best]['label']}**, is "
        f"{says(best)} slower than the time-dependent optimum on average; "
        + "; ".join(others)
        + "."
    )
    return "\n".join([BEGIN, textwrap.fill(text, width=100, break_on_hyphens=False), END])


def readme_block(text: str) -> str:
    """Return the headline block of a README's text, or raise RunError if it has none."""
    m = re.search(re.escape(BEGIN) + r".*?" + re.escape(END), text, flags=re.S)
    if m is None:
        raise RunError(f"README: no headline block ({BEGIN} ... {END})")
    return m.group(0)


def write_readme(readme: Path, block: str) -> None:
    """Replace the README's headline block with ``block``."""
    text = readme.read_text()
    readme.write_text(text.replace(readme_block(text), block))


def main(argv: list[str] | None = None) -> None:
    """Regenerate the README's headline and its test fixture from a results.json."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path, help="a run's report/results.json")
    p.add_argument("--readme", type=Path, default=Path("README.md"))
    p.add_argument("--fixture", type=Path, default=Path("tests/data/demo-headline.json"))
    args = p.parse_args(argv)
    results = trim(json.loads(args.results.read_text()))
    write_readme(args.readme, render(results))
    args.fixture.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.fixture, results)
    print(f"{args.readme}: headline from {args.results} (fixture {args.fixture})")


if __name__ == "__main__":
    main()
