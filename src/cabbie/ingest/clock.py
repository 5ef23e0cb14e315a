"""Wall-clock seconds per named step of a stage (recorded in the manifest as ``timings_s``)."""

from __future__ import annotations

import time


class Clock:
    """Wall-clock seconds spent per named step; one step is open at a time.

    ``with clock("sort"): ...`` times a block; ``clock.start(name)`` opens a step that the next
    ``start`` or ``stop`` closes.
    """

    def __init__(self) -> None:
        self._totals: dict[str, float] = {}
        self._open: tuple[str, float] | None = None

    def start(self, name: str) -> None:
        """Close the open step (if any) and open ``name``."""
        self.stop()
        self._open = (name, time.perf_counter())

    def stop(self) -> None:
        """Close the open step, adding its seconds to its total."""
        if self._open is not None:
            name, t = self._open
            self._totals[name] = self._totals.get(name, 0.0) + time.perf_counter() - t
            self._open = None

    def __call__(self, name: str) -> Clock:
        self.start(name)
        return self

    def __enter__(self) -> Clock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def totals(self) -> dict[str, float]:
        """Return the seconds per step, rounded to milliseconds."""
        return {k: round(v, 3) for k, v in self._totals.items()}
