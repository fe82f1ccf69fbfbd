"""The one error a spec can raise: :class:`SpecError`, a one-line message naming the file and the key."""

from __future__ import annotations

from unigbp_bench.io import printable


class SpecError(ValueError):
    """A spec is malformed. ``str(err)`` is the one-line message shown to the user."""

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key, self.message = source, key, message
        where = f"{source}: {key}: " if key else f"{source}: "
        # one line, whatever a document's keys or values contain, and nothing a terminal acts on
        super().__init__(printable(f"error: {where}{message}"))
