"""User-facing errors: raised for bad input, printed by the CLI as one line without a traceback."""


class AonetError(ValueError):
    """A problem with the user's input (a file, a flag, a tensor); the message says what and where."""
