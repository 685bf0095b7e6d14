"""Errors shared across riftd. ``UserError`` lives here, not in the CLI, so that library code can raise
it without importing the command line (which imports every command)."""


class UserError(Exception):
    """An error caused by the user's input (bad file, bad flag): printed without a traceback."""
