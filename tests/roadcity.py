"""Small road cities for the tests: a hand-made OSM street grid, a tiny SUMO spider's
settings and that city matched onto its own roads (``tests/`` is on the path)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

LON0, LAT0, STEP = 116.30, 39.90, 0.004  # a street grid of ~340 m x 445 m blocks


def osm_grid(path: Path, n: int = 4, extra: str = "") -> None:
    """Write an OSM file of an n x n grid of two-way residential streets, plus ``extra`` XML."""
    nodes, ways = [], []
    for i in range(n):
        for j in range(n):
            lat, lon = LAT0 + i * STEP, LON0 + j * STEP
            nodes.append(f'<node id="{i * n + j + 1}" lat="{lat:.7f}" lon="{lon:.7f}"/>')
    way = 1000
    for i in range(n):
        for refs in ([i * n + j + 1 for j in range(n)], [j * n + i + 1 for j in range(n)]):
            way += 1
            nd = "".join(f'<nd ref="{r}"/>' for r in refs)
            ways.append(f'<way id="{way}">{nd}<tag k="highway" v="residential"/></way>')
    path.write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<osm version="0.6">\n'
        + "\n".join(nodes + ways)
        + extra
        + "\n</osm>\n"
    )


def tiny_sumo(**kw: object) -> Any:
    """Return the settings of the tiny SUMO spider (``config.TINY_SPIDER``) the road tests
    share: 2 days, an incident a day, ``kw`` overriding; sumo is an extra, so its config is
    imported only when asked for."""
    from cabbie.simulate.sumo.config import tiny_spider

    return tiny_spider(**{"days": 2, "incidents_per_day": 1.0, **kw})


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
