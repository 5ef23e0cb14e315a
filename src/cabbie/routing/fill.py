"""Maps every router and every score sees: blank entries filled one way (``maps.fill_blanks``,
which lives in the base layer because the time-reward VIN's inputs are filled the same way)."""

from __future__ import annotations

from cabbie.maps import fill_blanks

__all__ = ["fill_blanks"]
