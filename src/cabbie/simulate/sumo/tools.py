"""Where SUMO's programs are, and the one clear error when the ``sumo`` extra is missing.

Nothing here imports SUMO, so the CLI can call :func:`require_sumo` before importing the
modules that do.
"""

from __future__ import annotations

import subprocess
from importlib.util import find_spec
from pathlib import Path

from cabbie.errors import CabbieError

INSTALL_HINT = (
    "SUMO is not installed: `cabbie simulate sumo` needs the optional extra "
    "(pip install -c constraints.txt -e '.[sumo]': eclipse-sumo, libsumo, sumolib)"
)


class SumoMissingError(CabbieError):
    """SUMO (the ``sumo`` extra) is not installed."""


class SumoToolError(CabbieError):
    """A SUMO program ended with an error (the message holds its last lines)."""


def sumo_home() -> Path:
    """Return SUMO_HOME of the installed ``eclipse-sumo`` package; SumoMissingError if
    it, libsumo or sumolib is not installed."""
    specs = {name: find_spec(name) for name in ("sumo", "libsumo", "sumolib")}
    sumo = specs["sumo"]
    if (
        any(s is None for s in specs.values())
        or sumo is None
        or not sumo.submodule_search_locations
    ):
        missing = ", ".join(n for n, s in specs.items() if s is None) or "sumo"
        raise SumoMissingError(f"{INSTALL_HINT}; missing: {missing}")
    return Path(next(iter(sumo.submodule_search_locations)))


def require_sumo() -> None:
    """Raise SumoMissingError (one line, no traceback in the CLI) unless SUMO can be used."""
    binary("sumo")


def binary(name: str) -> str:
    """Return the path of SUMO's program ``name`` (netgenerate, netconvert, marouter, sumo)."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise SumoMissingError(f"{INSTALL_HINT}; {path} is missing")
    return str(path)


def run_tool(name: str, *args: str) -> None:
    """Run SUMO's program ``name`` with ``args``; SumoToolError with its last output if it fails."""
    done = subprocess.run([binary(name), *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-5:]
        raise SumoToolError(f"{name} failed (exit {done.returncode}): " + " | ".join(tail))
