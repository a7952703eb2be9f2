"""The one exception type for bad user input.

Every problem a user can fix (a scenario file, a network, a zone file, a demand table, a
checkpoint, a CLI flag) is raised as :class:`InputError` with a message that names the file
and the field; the CLI prints it as one line and exits with code 2. Imports nothing.
"""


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
