"""Process-wide settings for a ``cabbie ingest`` process, which ends with the ingest.

- pandas is kept out (:func:`keep_pandas_out`). pyarrow imports pandas, when it is installed,
  on its first ``pa.array`` of numpy data (to check whether the data are pandas objects): about
  a third of a second of CPU at start-up, for a library the ingest never calls. pyarrow then
  takes pandas for not installed; it remembers that answer, so nothing later in the process
  could convert to pandas.
- freed memory is kept for reuse (:func:`keep_freed_memory`). glibc returns large freed blocks
  to the system and maps fresh, zeroed pages for the next ones; the ingest allocates and frees
  arrays of a batch's size over and over, so it spent a sixth of its CPU time in the kernel
  faulting such pages in. The peak memory is about the same (2% more: blocks are reused).

Code that runs the ingest inside a process of its own (tests, the pipeline) changes neither.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib.abc
import sys
from collections.abc import Sequence
from importlib.machinery import ModuleSpec
from types import ModuleType

#: glibc's mallopt parameters (malloc.h) and the values set: blocks up to 1 GiB come from the
#: heap (not fresh mappings), freed memory is returned to the system only past 4 GiB free, and
#: the heap grows by 256 MiB at a time (address space; pages are faulted in as they are used).
#: The padding is what counts (measured on 8 M fixes: kernel time 1.2-1.5 s -> 0.8-1.0 s).
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
MMAP_THRESHOLD, TRIM_THRESHOLD, TOP_PAD = 1 << 30, 1 << 32, 1 << 28


def lean_process() -> None:
    """Apply both settings (for a process that ends with the ingest)."""
    keep_pandas_out()
    keep_freed_memory()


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
                f"{fullname} is kept out of this process (cabbie.ingest.lean)", name=fullname
            )
        return None


def keep_pandas_out() -> bool:
    """Make ``import pandas`` fail from now on in this process; return whether it did (False:
    pandas is loaded already, or kept out before)."""
    if "pandas" in sys.modules or any(isinstance(f, _Refused) for f in sys.meta_path):
        return False
    sys.meta_path.insert(0, _Refused())
    return True


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed memory for reuse; return whether it could (False: not
    glibc, e.g. macOS or musl)."""
    name = ctypes.util.find_library("c")
    if sys.platform != "linux" or name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    settings = ((M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return all([bool(mallopt(p, v)) for p, v in (*settings, (M_TOP_PAD, TOP_PAD))])
