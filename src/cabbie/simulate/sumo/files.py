"""Where a SUMO scenario's own artifacts live in a run, beyond the built-in city's layout.

RUN/input/fixes.parquet and RUN/truth/{ttm.npz, trips.parquet, scenario.json} are those of
:class:`cabbie.simulate.files.CityRun`; SUMO's working files are under RUN/sumo/.
"""

from __future__ import annotations

from pathlib import Path

from cabbie.simulate.files import CityRun


class SumoRun(CityRun):
    """A run directory made by ``cabbie simulate sumo``."""

    @property
    def sumo_dir(self) -> Path:
        """Return RUN/sumo (the net, the equilibrium, one folder per simulated day)."""
        return self.root / "sumo"

    @property
    def net_dir(self) -> Path:
        """Return RUN/sumo/net (net.net.xml and what it was made from)."""
        return self.sumo_dir / "net"

    @property
    def equilibrium_dir(self) -> Path:
        """Return RUN/sumo/equilibrium (marouter's template day, routes and edge loads)."""
        return self.sumo_dir / "equilibrium"

    def day_dir(self, day: int) -> Path:
        """Return RUN/sumo/days/<day> (its routes, edgeData, day.npz, stage.json)."""
        return self.sumo_dir / "days" / f"{day:03d}"

    def day_npz(self, day: int) -> Path:
        """Return the path of a simulated day's results (see ``day.DayResult``)."""
        return self.day_dir(day) / "day.npz"
