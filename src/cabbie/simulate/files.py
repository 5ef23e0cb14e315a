"""Where the built-in city's own artifacts live in a run, beyond what every run has.

:class:`cabbie.run.Run` owns the layout shared by all stages (ingest artifacts, ``truth/ttm.npz``,
``truth/trips.parquet``, ``report/``); :class:`CityRun` adds the files only the simulator writes
and reads, so no module of this package spells a file name.
"""

from __future__ import annotations

from pathlib import Path

from cabbie.run import Run


class CityRun(Run):
    """A run directory made by ``cabbie simulate city``."""

    @property
    def input_dir(self) -> Path:
        """Return RUN/input (the generated GPS, as a user's data would look)."""
        return self.root / "input"

    @property
    def input_fixes(self) -> Path:
        """Return the path of the generated GPS fixes (generic Parquet format)."""
        return self.input_dir / "fixes.parquet"

    @property
    def truth_city(self) -> Path:
        """Return the path of the layout: passable, arterials, free-flow and pattern maps."""
        return self.truth_dir / "city.npz"

    @property
    def truth_summary(self) -> Path:
        """Return the path of the generation summary (config, counts, ingest stages, report)."""
        return self.truth_dir / "scenario.json"

    @property
    def scenario_md(self) -> Path:
        """Return the path of the scenario report."""
        return self.report_dir / "scenario.md"

    @property
    def scenario_json(self) -> Path:
        """Return the path of the scenario report's numbers."""
        return self.report_dir / "scenario.json"
