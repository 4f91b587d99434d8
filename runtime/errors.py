"""One exception type for everything a user can get wrong, so the CLI can print it without a traceback."""


class CookstateError(Exception):
    """Bad input or a model folder that cannot be trusted; the message names the file, frame or argument."""
