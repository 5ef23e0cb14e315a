"""Property: whatever malformed file of any format comes in, ingest exits 0 or 2 (one line),
never with a traceback, and every row written ends kept or rejected with a reason."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from hypothesis import given

from cabbie.cli import app
from cabbie.ingest.readers import READERS
from fuzz.check import ingest
from fuzz.formats import FORMATS, FUZZ, Written


def test_every_reader_has_a_generator() -> None:
    """A new reader joins READERS and gets a strategy here, or this fails."""
    assert set(READERS) <= set(FORMATS), f"no fuzz strategy for {set(READERS) - set(FORMATS)}"


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_a_malformed_file_is_accounted_for_row_by_row(fmt: str) -> None:
    @FUZZ
    @given(FORMATS[fmt])
    def check(w: Written) -> None:
        with tempfile.TemporaryDirectory(prefix="cabbie-fuzz-") as tmp:
            v = ingest(app, w, Path(tmp))
        assert v.outcome in {"ok", "clear"}, f"{v.outcome}: {v.why}"
        assert v.rows_lost == 0, v.why

    check()
