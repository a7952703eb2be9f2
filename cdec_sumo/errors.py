"""The one exception type for bad user input, and the nearest-name suggestion of its messages.

Every problem a user can fix (a scenario file, a network, a zone file, a demand table, a
checkpoint, a CLI flag, an output path) is raised as :class:`InputError` with a message that
names the file and the field; the CLI prints it as one line and exits with code 2. Imports
the standard library only.
"""

from __future__ import annotations

import difflib
from typing import Iterable


class InputError(Exception):
    """Bad user input. ``str(err)`` is a single line: ``file: field: reason``."""

    def __init__(self, source: object, field: str | None, reason: str):
        self.source = str(source)
        self.field = field
        self.reason = reason
        where = self.source if field is None else f"{self.source}: {field}"
        super().__init__(f"{where}: {reason}".replace("\n", " "))

    def __reduce__(self):  # pickles with its three parts (a SUMO worker process sends it back)
        return (InputError, (self.source, self.field, self.reason))


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """``"; did you mean 'weight'?"`` for the known name nearest ``name``, or ``""``."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def unknown_key(source: object, key: str, known: Iterable[str], where: str) -> InputError:
    """``unknown key 'weigth' in [qos]; did you mean 'weight'?`` (``where``: ``"in [qos]"``, ...)."""
    known = list(known)
    hint = did_you_mean(key, known) or f" (known: {', '.join(known)})"
    return InputError(source, None, f"unknown key {key!r} {where}{hint}")
