"""What kind each evaluated method is, and which one the report recommends.

Deployable: a router planning on what is known at departure. Hindsight: it reads the truth,
or the very trips it is scored on (an upper bound, never recommended). Record: what the drivers
drove. The one test of "is this hindsight?" is :func:`method_kind`, on a method's row of
results.json; the report, its figures and the CLI's table take it from here.
"""

from __future__ import annotations

import math
from typing import Any

from cabbie.evaluation.harness import DRIVER_TRUE
from cabbie.routing.routers import DRIVER
from cabbie.run import RunError

#: The kinds of method, in the report's order, with their words.
KINDS = {
    "deployable": "deployable",
    "hindsight": "hindsight",
    "record": "drivers' record",
}
_RECORDS = frozenset({DRIVER, DRIVER_TRUE})
#: How far below the best deployable success a router may be and still be recommended.
SUCCESS_SLACK = 0.01


def method_kind(method: str, row: dict[str, Any]) -> str:
    """Return the kind (a key of ``KINDS``) of one method of results.json from its row: its
    ``hindsight`` flag, which the evaluation writes from the routers' own declaration
    (``Router.uses_truth``), never from its name."""
    if method in _RECORDS:
        return "record"
    if "hindsight" not in row:
        raise RunError(
            f"results.json: method {method!r} has no 'hindsight' flag (an evaluation of an "
            "older cabbie); run `cabbie evaluate` again"
        )
    return "hindsight" if row["hindsight"] else "deployable"


def by_kind(results: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """Return (method, row) of every method, deployable first, then hindsight, then records
    (each group in the evaluation's order)."""
    order = list(KINDS)
    methods = results["methods"].items()
    return sorted(methods, key=lambda mr: order.index(method_kind(*mr)))


def _mean(row: dict[str, Any], key: str) -> float:
    v = row["all"][key]["mean"]
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else math.nan


def recommended(results: dict[str, Any]) -> str | None:
    """Return the method the report recommends: of the deployable ones whose success is within
    ``SUCCESS_SLACK`` of the best deployable success, the lowest mean TD regret (regret is over
    the routes that succeed, so it alone would favour a router that fails the hard trips)."""
    rows = [(m, r) for m, r in results["methods"].items() if method_kind(m, r) == "deployable"]
    rows = [(m, r) for m, r in rows if math.isfinite(_mean(r, "success"))]
    if not rows:
        return None
    best = max(_mean(r, "success") for _, r in rows)
    fair = [(m, r) for m, r in rows if _mean(r, "success") >= best - SUCCESS_SLACK - 1e-12]
    regret = {m: _mean(r, "regret") for m, r in fair}
    return min(regret, key=lambda m: (regret[m] if math.isfinite(regret[m]) else math.inf, m))
