"""The shape every training stage shares (forecast, VIN, MaxEnt IRL): a spec bound to a run.

A stage writes one folder of the run, ``out``, from the run's files ``inputs()``; its
``fingerprint()`` hashes its ``settings()`` (derived from its spec) and those files, and the
folder's stage.json records it when the stage has finished. So whether a stage is done is one
rule (:func:`is_done`), the same for all: its inputs exist, its product exists and stage.json
holds today's fingerprint. ``pipeline`` runs a list of stages and skips the done ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from cabbie.progress import Progress
from cabbie.run import Run


class Stage(Protocol):
    """A stage of the main job: what it makes, from what, with which settings, and how."""

    @property
    def run(self) -> Run: ...  # the run it reads and writes

    @property
    def label(self) -> str: ...  # its name in the pipeline's lines: "train lstm-vin-soft"

    @property
    def out(self) -> Path: ...  # the folder it writes

    @property
    def product(self) -> str: ...  # the file in ``out`` that holds what it made

    def settings(self) -> dict[str, Any]: ...  # every setting its output depends on

    def inputs(self) -> list[Path]: ...  # the run's files its output is made from

    def fingerprint(self) -> str: ...  # of settings and inputs (``run.fingerprint``)

    def resumable(self) -> bool: ...  # whether a checkpoint of this stage is there to resume

    def execute(self, *, resume: bool, progress: Progress | None) -> dict[str, Any]: ...


def is_done(stage: Stage) -> bool:
    """Return whether ``stage`` finished with exactly its settings on the run's current inputs
    (a stage to skip)."""
    if not all(p.exists() for p in stage.inputs()):
        return False
    out = stage.out
    return (out / stage.product).exists() and stage.run.stage_done(out, stage.fingerprint())


def run_stage(stage: Stage, progress: Progress | None = None) -> dict[str, Any]:
    """Run ``stage``, resuming from its checkpoints where they were made by this stage."""
    return stage.execute(resume=stage.resumable(), progress=progress)
