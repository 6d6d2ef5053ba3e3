"""Exception types of the contract, kept apart so callers can catch them without importing the models."""


class UnknownApiError(KeyError):
    """An API name that the graph does not define.

    A KeyError (it is a failed lookup), but with a readable ``str()``: plain KeyError quotes its message.
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown API"


class GraphFormatError(ValueError):
    """A graph file that cannot be read, parsed or understood; the message names the file."""


class GraphNotFoundError(GraphFormatError):
    """A shipped graph name with no file behind it; the message lists the names that exist."""


class EnvelopeError(ValueError):
    """A stream entry that must not be acted on: malformed, oversized, of another version or kind."""
