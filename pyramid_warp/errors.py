"""The one exception type for bad input: its message names the file, prim, frame, vertex or flag."""

from __future__ import annotations


class InputError(ValueError):
    """Bad input (file, prim, frame, vertex or flag value); the message names the culprit."""
