"""The one base class of user errors: what the CLI shows as a single line with exit code 2.

Anything else that escapes a command is a bug and keeps its traceback.
"""

from __future__ import annotations


class CabbieError(ValueError):
    """A user error: bad input, a missing stage, a bad setting (the message names the value)."""


#: Characters of a user's value that an error message quotes.
MAX_ECHO = 80


def shorten(text: str, limit: int = MAX_ECHO) -> str:
    """Return ``text`` cut to ``limit`` characters (its length said), so that no error message
    echoes a huge input in full."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text):,} characters)"
