"""The one base class of user errors: what the CLI shows as a single line with exit code 2.

Anything else that escapes a command is a bug and keeps its traceback.
"""

from __future__ import annotations


class CabbieError(ValueError):
    """A user error: bad input, a missing stage, a bad setting (the message names the value)."""
