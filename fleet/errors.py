"""The one exception type the CLI turns into a clear message instead of a traceback."""


class FleetError(Exception):
    """A user-facing error: bad input, bad configuration, a refused command. The message says why."""
