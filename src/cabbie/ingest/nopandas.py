"""Keep pandas out of a ``cabbie ingest`` process, which never uses it.

pyarrow imports pandas, when it is installed, on its first ``pa.array`` of numpy data (to check
whether the data are pandas objects): about a third of a second of CPU and a tenth of the
ingest command's memory at start-up, for a library the ingest never calls. :func:`keep_out`
makes ``import pandas`` fail in this process, so pyarrow takes pandas for not installed.

Only for a process that ends with the ingest (the ``cabbie ingest`` command with the DuckDB
engine): pyarrow remembers its first answer, so nothing later in the process could convert to
pandas. Code that runs the ingest in a process of its own (tests, the pipeline) leaves pandas
alone.
"""

from __future__ import annotations

import importlib.abc
import sys
from collections.abc import Sequence
from importlib.machinery import ModuleSpec
from types import ModuleType


class _Refused(importlib.abc.MetaPathFinder):
    """A finder that refuses pandas and its submodules (ModuleNotFoundError)."""

    def find_spec(
        self,
        fullname: str,
        path: Sequence[str] | None,
        target: ModuleType | None = None,
    ) -> ModuleSpec | None:
        if fullname == "pandas" or fullname.startswith("pandas."):
            raise ModuleNotFoundError(
                f"{fullname} is kept out of this process (cabbie.ingest.nopandas)", name=fullname
            )
        return None


def keep_out() -> bool:
    """Make ``import pandas`` fail from now on in this process; return whether it did (False:
    pandas is loaded already, or kept out before)."""
    if "pandas" in sys.modules or any(isinstance(f, _Refused) for f in sys.meta_path):
        return False
    sys.meta_path.insert(0, _Refused())
    return True
