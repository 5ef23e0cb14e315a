"""The input formats by name, with the city each implies (its time zone and grid box), light
enough for the command line to import: ``readers.READERS`` holds their readers and takes each
one's city from here."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Format:
    """A format's city: the zone of its local times and its --bbox preset (None: it implies no
    city, so the user gives --tz and the grid covers the data's own extent)."""

    tz: str | None
    bbox: str | None


#: Every input format, in the order the CLI lists them.
FORMATS: dict[str, Format] = {
    "tdrive": Format("Asia/Shanghai", "beijing-4th-ring"),
    "geolife": Format("Asia/Shanghai", "beijing-4th-ring"),
    "porto": Format("Europe/Lisbon", "porto"),
    "cabspotting": Format("America/Los_Angeles", "sf"),
    "csv": Format(None, None),
    "parquet": Format(None, None),
}
