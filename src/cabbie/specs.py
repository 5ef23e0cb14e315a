"""Training specs: what a learned router is, one frozen dataclass each, light enough for the
command line (no torch).

A spec is the one place a training setting is spelled: ``cabbie train`` and ``cabbie maxent``
take their options' defaults from it (a test checks that every field has an option and every
option a field), the stages (``vin.train.VINStage``, ``maxent.train.MaxEntStage``) derive their
fingerprints from it, the pipeline runs a list of them, and a model's folder name is
``spec.name``. The spec is saved in the model's config.json and read back from there
(:meth:`VINSpec.from_config`), never parsed from a folder name.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from cabbie.errors import CabbieError

#: The networks a command routes on: the grid (the paper's cells and moves, the default: Table
#: IV stays as it was) or the run's road network (RUN/roads).
NETWORKS = ("grid", "roads")
#: How trips are split into fitting, validation and test trips (``known.run_roles``).
SPLITS = ("days", "vehicles")
#: The networks routers plan on (``--network``): the paper's grid of cells (the default, so
#: Table IV stays what it was) or the run's road network (RUN/roads, ``cabbie roads``/``match``).
NETWORKS = ("grid", "roads")
#: What a VIN is given as its current map: the last complete slot's GPS map (deployable), or an
#: information ceiling: the departure slot's own GPS map, the last slot's true map, the
#: departure slot's true map (what the drivers see).
CURRENT_MAPS = ("last", "own", "true", "own-true")
#: The current maps read from the built-in city's truth (``known.current_maps``).
TRUE_CURRENT_MAPS = ("true", "own-true")
#: The planners a VIN can be built on (``vin.model.VINConfig.planner``).
PLANNERS = ("learned", "cost", "soft")
#: The planners on learned move costs (``vin.model.CostVIN``): their inputs are times, not rewards.
COST_PLANNERS = ("cost", "soft")
#: The VIN training presets (``vin.train.PRESETS`` holds their settings and checks the names).
VIN_PRESETS = ("paper", "fast", "demo")
VIN_KINDS = ("simple", "double")
#: MaxEnt IRL's method name (its folder: RUN/maxent/<name>).
MAXENT = "maxent-irl"
SEED_LIMIT = 2**32  # what numpy's and torch's generators accept


def _check_seed(seed: int) -> None:
    if not 0 <= seed < SEED_LIMIT:
        raise CabbieError(f"--seed {seed}: need 0 .. {SEED_LIMIT - 1}")


def _seeded(base: str, seed: int) -> str:
    """Return a model's folder name: its method, '-s<seed>' past seed 0."""
    return base if seed == 0 else f"{base}-s{seed}"


@dataclass(frozen=True)
class VINSpec:
    """A VIN to train (``cabbie train``'s options), checked on creation (CabbieError naming the
    option). A simple VIN has no forecast (``forecast`` is None whatever was given)."""

    kind: str = "double"  # "simple" or "double" (the CLI's --model)
    forecast: str | None = "ha"  # the predicted map's forecast, RUN/forecast/<name> (double)
    planner: str = "learned"  # the paper's VIN, or value iteration on learned costs
    current: str = "last"  # the current map it is given (CURRENT_MAPS)
    preset: str = "fast"  # VIN_PRESETS
    epochs: int | None = None  # None: the preset's; 0: the start, untrained
    seed: int = 0
    split: str = "days"  # SPLITS
    score_routes: bool = True  # the quick route check of metrics.json (not in the pipeline)

    def __post_init__(self) -> None:
        checks = (
            ("--preset", self.preset, VIN_PRESETS),
            ("--model", self.kind, VIN_KINDS),
            ("--planner", self.planner, PLANNERS),
            ("--current", self.current, CURRENT_MAPS),
            ("--split", self.split, SPLITS),
        )
        for option, value, allowed in checks:
            if value not in allowed:
                raise CabbieError(f"{option} {value!r}: choose one of {', '.join(allowed)}")
        if self.epochs is not None and self.epochs < 0:
            raise CabbieError(f"--epochs {self.epochs}: need 0 (the start, untrained) or more")
        if self.current != "last" and self.split != "days":
            raise CabbieError(f"--current {self.current}: only with --split days")
        _check_seed(self.seed)
        if self.kind == "simple":
            object.__setattr__(self, "forecast", None)  # it reads none
        elif self.forecast is None:
            raise CabbieError("--forecast: a double VIN needs a forecast")

    @property
    def method(self) -> str:
        """Return the method's name (every seed's): simple-vin or <forecast>-vin, '-cost' /
        '-soft' for the planners on learned costs, '-now-<current>' for an information ceiling."""
        base = "simple-vin" if self.forecast is None else f"{self.forecast}-vin"
        base = base if self.planner == "learned" else f"{base}-{self.planner}"
        return base if self.current == "last" else f"{base}-now-{self.current}"

    @property
    def name(self) -> str:
        """Return the model's folder name, RUN/vin/<name>: the method, '-s<seed>' past seed 0."""
        return _seeded(self.method, self.seed)

    def to_dict(self) -> dict[str, Any]:
        """Return the spec as JSON (saved in the model's config.json)."""
        return asdict(self)

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> VINSpec:
        """Return the spec of a model's config.json: its "spec", or for a model trained before
        the spec was saved, the settings it recorded (kind, forecast, split, seed, epochs and
        the VIN's planner and current map; the preset left at its default)."""
        if "spec" in config:
            known = {f.name for f in fields(cls)}
            return cls(**{k: v for k, v in dict(config["spec"]).items() if k in known})
        vin = dict(config.get("vin", {}))
        return cls(
            kind=str(config["kind"]),
            forecast=config.get("forecast"),
            planner=str(vin.get("planner", "learned")),
            current=str(vin.get("current", "last")),
            epochs=config.get("epochs"),
            seed=int(config.get("seed", 0)),
            split=str(config.get("split", "days")),
        )


@dataclass(frozen=True)
class MaxEntSpec:
    """A MaxEnt IRL baseline to train (``cabbie maxent``'s options), checked on creation."""

    epochs: int | None = None  # None: MaxEntConfig's
    seed: int = 0
    split: str = "days"

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise CabbieError(f"--split {self.split!r}: choose one of {', '.join(SPLITS)}")
        if self.epochs is not None and self.epochs < 1:
            raise CabbieError(f"--epochs {self.epochs}: need at least 1")
        _check_seed(self.seed)

    @property
    def method(self) -> str:
        """Return the method's name: maxent-irl."""
        return MAXENT

    @property
    def name(self) -> str:
        """Return the model's folder name, RUN/maxent/<name>: '-s<seed>' past seed 0."""
        return _seeded(MAXENT, self.seed)


RouterSpec = VINSpec | MaxEntSpec
