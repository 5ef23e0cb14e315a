"""The one progress-callback type every long stage accepts (the CLI draws it with Rich)."""

from __future__ import annotations

from collections.abc import Callable

#: ``progress(task, done, total)``: ``task`` names what is counted (e.g. "rows", "epoch",
#: "gp"); ``done`` of ``total`` units are finished (``total`` 0 when unknown).
Progress = Callable[[str, int, int], None]


def renamed(progress: Progress, task: str) -> Progress:
    """Return ``progress`` reporting every task under the name ``task`` (one bar per stage)."""

    def tick(_task: str, done: int, total: int) -> None:
        progress(task, done, total)

    return tick
