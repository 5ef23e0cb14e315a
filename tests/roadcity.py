"""A small SUMO spider city for the road tests (``tiny_sumo``; needs the ``sumo`` extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def tiny_sumo(**kw: object) -> Any:
    """Return the settings of a small SUMO spider (2 days of one hour unless ``kw`` says)."""
    from cabbie.simulate.sumo.config import SumoConfig

    settings: dict[str, object] = {
        "days": 2,
        "spider_arms": 6,
        "spider_rings": 3,
        "spider_spacing_m": 500.0,
        "bbox": "116.36,39.895,116.40,39.925",
        "grid_size": (8, 8),
        "hours": (8.0, 9.0),
        "warmup_s": 600.0,
        "background_per_day": 1500,
        "fares_per_day": 150,
        "incidents_per_day": 1.0,
    }
    return SumoConfig(**{**settings, **kw})


def matched_city(run: Path, **kw: object) -> Path:
    """Simulate ``tiny_sumo(**kw)`` into ``run``, write its split of days and match it onto its
    own road network (RUN/roads: edge maps, edge demonstrations); return ``run``."""
    from cabbie.roads.job import run_match
    from cabbie.roads.matching import MatchConfig
    from cabbie.run import Run
    from cabbie.simulate.sumo import scenario

    cfg = tiny_sumo(**kw)
    scenario.simulate_sumo(cfg, run, say=lambda m: None)
    Run(run).split(cfg.days)
    run_match(run, MatchConfig())
    return run
